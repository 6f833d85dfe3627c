"""Estimate contacts from one log with known geometry: reader -> poses -> solver -> result.

`estimate_log` is the whole per-log job as a plain importable function, so users can map it over
many logs with any engine (multiprocessing, Dask, Ray, Spark).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from lcest.errors import LcestError, MessagePart, Setting, SolverError
from lcest.formats import CHUNK_SAMPLES, ReadOptions, WholeReadRequired, read_log
from lcest.jointlog import JointLog, column_extremes
from lcest.losses import Loss
from lcest.progress import advance
from lcest.results import ContactEstimate, LogEstimate

if TYPE_CHECKING:
    from lcest.fit import JointNoiseStd
    from lcest.geometry import Geometry
    from lcest.impact import ImpactRequest
    from lcest.linear import LinearAccumulator
    from lcest.shapes import ContactSpec

log = logging.getLogger(__name__)


#: A joint counts as having moved when its range in the log exceeds this (rad or m): 1 deg.
#: Joint noise of 0.02 deg spans about 0.2 deg over a million samples; sensing motions sweep
#: tens of degrees.
MOTION_RANGE_FLOOR = 0.0175


@dataclass(frozen=True)
class EstimateOptions:
    """How to estimate: window, noise, loss, which contacts."""

    read: ReadOptions = ReadOptions()
    contact: str | None = None
    start_s: float | None = None
    end_s: float | None = None
    sigma: float | None = None  # metres; overrides the geometry file's sigma
    loss: Loss = "linear"
    f_scale: float | None = None
    keep_residuals: bool = False
    # correct the errors-in-variables bias of environment points (lcest.eiv); the plain-loss
    # closed forms only
    correct_bias: bool = True
    # joint-noise std the user states (--joint-noise: deg for revolute joints, mm for prismatic):
    # the misfit test then checks the residuals' size against it too (lcest.fit.rms_check)
    joint_noise: float | None = None

    @property
    def stated_joint_noise(self) -> JointNoiseStd | None:
        """`joint_noise` in rad and m, None when not stated."""
        from lcest.fit import JointNoiseStd

        return None if self.joint_noise is None else JointNoiseStd.from_deg_mm(self.joint_noise)
    # estimate --force: the joint torques and force error per contact (lcest.impact)
    impact: ImpactRequest | None = None
    # the efficient closed form (lcest.weights): environment points and planes weighted by each
    # sample's residual covariance from joint noise, with the Cramer-Rao bound (crlb_std);
    # False: the paper's unweighted closed form (as before; the benchmark's baseline)
    weighted: bool = True


#: ``ContactEstimate.bias_note`` when `EstimateOptions.correct_bias` is off.
BIAS_CORRECTION_OFF = "errors-in-variables correction switched off (correct_bias=False)"


def selected_contacts(geometry: Geometry, name: str | None) -> tuple[ContactSpec, ...]:
    """All contacts of the geometry file, or the one named (GeometryError listing the names)."""
    if name is None:
        return geometry.contacts
    return (geometry.contact(name),)


def link_poses(
    joint_log: JointLog, geometry: Geometry, contact: ContactSpec
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """World-frame rotation (n, 3, 3) and translation (n, 3) of the contact's link per sample."""
    robot = geometry.require_robot()
    q = geometry.configurations(joint_log, contact.name)
    return robot.frame_poses(contact.link, q)


def feed_accumulator(
    accumulator: LinearAccumulator,
    q: NDArray[np.float64],
    geometry: Geometry,
    contact: ContactSpec,
    *,
    with_configurations: bool,
    chunk: int = CHUNK_SAMPLES,
) -> None:
    """Add the contact link's poses at configurations ``q`` (n, nq) to ``accumulator`` in
    blocks of ``chunk`` samples, with the configurations when the bias correction wants them.

    The one way poses reach the running sums, for the whole-log and the streamed estimate
    alike: with the default ``chunk`` (= the reading chunk) both sum the same blocks."""
    robot = geometry.require_robot()
    weighted = accumulator.weighted
    columns = robot.moving_columns(contact.link)  # the other joints' Jacobian columns are zero
    kinds = tuple(robot.joint_kinds[c] for c in columns)
    for start in range(0, len(q), chunk):
        block = q[start:start + chunk]
        if weighted:  # the efficient closed form weighs each sample by its residual covariance
            rows = accumulator.jacobian_rows(len(block))
            if len(rows) == len(block):
                rotations, translations, jacobians = robot.frame_jacobians(contact.link, block,
                                                                           columns)
            else:  # after the first epoch: Jacobians at the stride samples only
                rotations, translations = robot.frame_poses(contact.link, block)
                jacobians = robot.frame_jacobians(contact.link, block[rows], columns)[2]
            accumulator.update(
                rotations, translations, configurations=block if with_configurations else None,
                jacobians=jacobians, joint_kinds=kinds,
            )
            continue
        rotations, translations = robot.frame_poses(contact.link, block)
        accumulator.update(
            rotations, translations, configurations=block if with_configurations else None
        )


def finish_accumulator(
    accumulator: LinearAccumulator,
    geometry: Geometry,
    contact: ContactSpec,
    sigma: float | None,
    options: EstimateOptions,
    *,
    ranges: Mapping[str, float] | None = None,
    carried_bias: Callable[[ContactEstimate], ContactEstimate] | None = None,
    misfit_test: bool = True,
    reweigh: bool = True,
) -> ContactEstimate:
    """The estimate of an accumulator fed by `feed_accumulator`: ``sigma`` (m, None to estimate
    it) checked, bias-corrected unless ``options`` switch it off, NaN refused as `SolverError`,
    with its misfit test over the accumulator's reservoir.

    The one way running sums are finished, for the whole-log, the streamed and the followed
    estimate (`lcest.follow`).  ``ranges`` (each logged joint's max - min, rad or m): the
    estimate is marked not identifiable when the link did not move (`motion_note_from_ranges`).
    ``carried_bias`` corrects the uncorrected estimate with a bias computed earlier instead of
    recomputing it from the reservoir (a follow between recomputations); such a follow passes
    ``misfit_test=False`` too (``fit`` None): the test costs about as much as 2000 samples and
    is run when the bias is recomputed.  ``reweigh=False`` (a follow between its re-weighings)
    does not weigh the pending first weighting epoch afresh (`LinearAccumulator.estimate`)."""
    from lcest.motion import LinkMotion
    from lcest.solve import check_finite, check_sigma

    check_sigma(sigma)
    if carried_bias is not None:
        estimate = carried_bias(accumulator.estimate(sigma=sigma, reweigh=reweigh))
    elif not options.correct_bias:
        estimate = replace(accumulator.estimate(sigma=sigma, reweigh=reweigh),
                           bias_note=BIAS_CORRECTION_OFF)
    else:
        motion = LinkMotion(geometry.require_robot(), contact.link)
        estimate = accumulator.estimate(sigma=sigma, motion=motion, reweigh=reweigh)
    check_finite(estimate)
    if misfit_test:
        estimate = with_fit_from_reservoir(estimate, accumulator, geometry, contact,
                                           options.stated_joint_noise)
    if ranges is not None:
        note = motion_note_from_ranges(ranges, geometry, contact)
        if note is not None and estimate.identifiable:
            estimate = mark_not_identifiable(estimate, note)
    return estimate


def with_fit_from_reservoir(
    estimate: ContactEstimate,
    accumulator: LinearAccumulator,
    geometry: Geometry,
    contact: ContactSpec,
    joint_noise: JointNoiseStd | None = None,
) -> ContactEstimate:
    """``estimate`` with its misfit test (`lcest.fit`) over the accumulator's reservoir of
    consecutive sample pairs (none when it kept no configurations), against ``joint_noise``
    too when given."""
    from lcest.fit import check_reservoir
    from lcest.motion import LinkMotion

    reservoir = accumulator.reservoir
    if reservoir is None:
        return estimate
    motion = LinkMotion(geometry.require_robot(), contact.link)
    check = check_reservoir(contact, estimate, reservoir, motion, joint_noise=joint_noise)
    return replace(estimate, fit=check)


def load_window(path: str | os.PathLike[str], options: EstimateOptions) -> JointLog:
    """Read a log and cut it to the requested window; refuse an empty window."""
    joint_log = read_log(path, options.read)
    windowed = joint_log.window(options.start_s, options.end_s)
    if len(windowed) == 0:
        raise LcestError(
            path,
            ["no samples between ", *window_words(options),
             f" (the log spans 0 to {joint_log.duration_s:.3f} s)"],
        )
    return windowed


def motion_note(joint_log: JointLog, geometry: Geometry, contact: ContactSpec) -> str | None:
    """Words for the case where no joint that moves the contact link moved in this log."""
    ranges = {
        name: float(np.ptp(joint_log.position[:, column])) if len(joint_log) else 0.0
        for column, name in enumerate(joint_log.joint_names)
    }
    return motion_note_from_ranges(ranges, geometry, contact)


def motion_note_from_ranges(
    ranges: Mapping[str, float], geometry: Geometry, contact: ContactSpec
) -> str | None:
    """`motion_note` from each logged joint's range (max - min over the samples used; rad or m),
    keyed by its name in the log, so streamed logs need only running minima and maxima."""
    robot = geometry.require_robot()
    moving = robot.joints_moving(contact.link)
    reverse = {model: logged for logged, model in geometry.joint_names.items()}
    found = {}
    for joint in moving:
        name = reverse.get(joint, joint)
        if name in ranges:
            found[joint] = ranges[name]
    if not moving:
        return f"no joint moves {contact.link}: its contact cannot be found from joint motion"
    if found and max(found.values()) < MOTION_RANGE_FLOOR:
        return (
            f"the joints that move {contact.link} ({', '.join(moving)}) did not move in this log "
            f"(largest range {max(found.values()):.2g}); the robot was at rest"
        )
    return None


def estimate_joint_log(
    joint_log: JointLog,
    geometry: Geometry,
    options: EstimateOptions | None = None,
) -> LogEstimate:
    """Estimate every selected contact from an already read (and windowed) joint log."""
    from lcest.fit import check_estimate
    from lcest.linear import LinearAccumulator, is_linear
    from lcest.motion import LinkMotion
    from lcest.solve import solve_contact

    options = options or EstimateOptions()
    results: list[ContactEstimate] = []
    warnings = list(joint_log.warnings)
    robot = geometry.require_robot()
    q = geometry.configurations(joint_log, options.contact)
    for contact in selected_contacts(geometry, options.contact):
        sigma = options.sigma if options.sigma is not None else contact.sigma
        try:
            if is_linear(contact) and options.loss == "linear" and not options.keep_residuals:
                # The closed forms need only running sums: stream the poses through them.
                accumulator = LinearAccumulator(contact, joint_noise=options.stated_joint_noise,
                                                weighted=options.weighted)
                feed_accumulator(
                    accumulator, q, geometry, contact, with_configurations=True
                )
                estimate = finish_accumulator(accumulator, geometry, contact, sigma, options)
            else:
                rotations, translations = robot.frame_poses(contact.link, q)
                estimate = solve_contact(
                    contact,
                    rotations,
                    translations,
                    sigma=sigma,
                    loss=options.loss,
                    f_scale=options.f_scale,
                    keep_residuals=options.keep_residuals,
                )
                fit = check_estimate(contact, estimate, q, LinkMotion(robot, contact.link),
                                     joint_noise=options.stated_joint_noise)
                estimate = replace(estimate, fit=fit)
        except SolverError as exc:
            raise _contact_error(joint_log.source.path, contact, exc) from None
        note = motion_note(joint_log, geometry, contact)
        if note is not None and estimate.identifiable:
            estimate = mark_not_identifiable(estimate, note)
        results.append(estimate)
    return LogEstimate(
        log=joint_log.source.path,
        topic=joint_log.source.topic,
        samples_used=len(joint_log),
        contacts=tuple(results),
        warnings=tuple(warnings),
    )


def mark_not_identifiable(estimate: ContactEstimate, reason: str) -> ContactEstimate:
    """The estimate with its verdict set to not identifiable for ``reason``, every std infinite."""
    infinite = np.full_like(estimate.std, np.inf)
    return replace(
        estimate,
        identifiable=False,
        identifiability=f"not identifiable: {reason}",
        std=infinite,
        weak_std=float("inf"),
    )


def estimate_log(
    path: str | os.PathLike[str],
    geometry: Geometry | str | os.PathLike[str],
    options: EstimateOptions | None = None,
    *,
    chunk_messages: int = CHUNK_SAMPLES,
) -> LogEstimate:
    """Read ``path`` and estimate its contacts with ``geometry``.

    The whole per-log job; picklable arguments, so it can be mapped over logs in other processes.
    When every selected contact has a closed form and the plain loss is asked for without
    residuals, the log is streamed: read ``chunk_messages`` messages at a time
    (`lcest.formats.iter_log_chunks`), each chunk's link poses added to running sums, so memory
    stays bounded however long the log.  The result equals the whole-log estimate (identical
    for a log of one chunk, to rounding otherwise).  Other estimates read the whole log.

    Args:
        path: The joint log (CSV, ROS 1 bag, ROS 2 bag, mcap).
        geometry: A loaded `Geometry`, or the path of a geometry YAML file to load.
        options: Window, contact, solver and reading options; None: the defaults.
        chunk_messages: Messages read at a time when the log is streamed.

    Returns:
        The log's estimate: one `ContactEstimate` per selected contact, with its warnings.
        Non-convergence is a result (``ContactEstimate.converged``), not an exception.

    Raises:
        LogReadError: The log cannot be read or holds no usable joint data.
        GeometryError: The geometry file is malformed.
        ModelError: The robot model cannot be loaded or does not match the log.
        SolverError: The problem is malformed (too few samples, degenerate data).
        LcestError: Any other problem with a named input, e.g. an empty time window.
    """
    from lcest.geometry import Geometry, load_geometry

    geo = geometry if isinstance(geometry, Geometry) else load_geometry(geometry)
    options = options or EstimateOptions()
    options = replace(options, read=geo.read_options(options.read, options.contact))
    if options.impact is not None:
        from lcest.impact import estimate_with_impact

        return estimate_with_impact(path, geo, options, chunk_messages)
    contacts = _streamable_contacts(geo, options)
    if contacts:
        try:
            return _estimate_streaming(path, geo, contacts, options, chunk_messages)
        except WholeReadRequired as exc:
            log.debug("%s; estimating from the whole log instead", exc)
    joint_log = load_window(path, options)
    result = estimate_joint_log(joint_log, geo, options)
    return LogEstimate(
        log=os.fspath(path),
        topic=result.topic,
        samples_used=result.samples_used,
        contacts=result.contacts,
        warnings=result.warnings,
    )


def _streamable_contacts(geometry: Geometry, options: EstimateOptions) -> tuple[ContactSpec, ...]:
    """The selected contacts if all can be solved from running sums, else () (whole-log path,
    which also reports an unknown contact name in its usual place, after reading the log)."""
    from lcest.linear import is_linear

    if options.loss != "linear" or options.keep_residuals:
        return ()
    if options.contact is not None and options.contact not in {
        c.name for c in geometry.contacts
    }:
        return ()
    contacts = selected_contacts(geometry, options.contact)
    return contacts if contacts and all(is_linear(c) for c in contacts) else ()


def _estimate_streaming(
    path: str | os.PathLike[str],
    geometry: Geometry,
    contacts: tuple[ContactSpec, ...],
    options: EstimateOptions,
    chunk_messages: int,
) -> LogEstimate:
    """`estimate_joint_log` of the windowed log, fed chunk by chunk into `LinearAccumulator`s.

    The window (``start_s``/``end_s``) is measured from the first sample of the first chunk,
    which is the first sample of the log.  Per joint only the running minimum and maximum are
    kept, for `motion_note_from_ranges`.
    """
    from lcest.formats import iter_log_chunks
    from lcest.linear import LinearAccumulator

    geometry.require_robot()  # load the model before the first chunk
    accumulators = [LinearAccumulator(contact, joint_noise=options.stated_joint_noise,
                                      weighted=options.weighted) for contact in contacts]
    first_ns: int | None = None
    last: JointLog | None = None
    low: NDArray[np.float64] | None = None
    high: NDArray[np.float64] | None = None
    samples = 0
    read = 0
    for chunk in iter_log_chunks(path, options.read, chunk_messages=chunk_messages):
        last = chunk
        read += len(chunk)
        advance("samples read", read)
        if first_ns is None:
            first_ns = int(chunk.stamps_ns[0])
        used = chunk.window(options.start_s, options.end_s, origin_ns=first_ns)
        if len(used) == 0:
            continue
        q = geometry.configurations(used, options.contact)
        for contact, accumulator in zip(contacts, accumulators):
            try:
                feed_accumulator(
                    accumulator, q, geometry, contact, with_configurations=True
                )
            except SolverError as exc:
                raise _contact_error(used.source.path, contact, exc) from None
        chunk_low, chunk_high = column_extremes(used.position)
        low = chunk_low if low is None else np.minimum(low, chunk_low)
        high = chunk_high if high is None else np.maximum(high, chunk_high)
        samples += len(used)
    assert last is not None and first_ns is not None  # iter_log_chunks yields or raises
    if low is None or high is None:
        # The message `load_window` gives, with the span of the whole log.
        span = float(int(last.stamps_ns[-1]) - first_ns) * 1e-9
        raise LcestError(
            path,
            ["no samples between ", *window_words(options), f" (the log spans 0 to {span:.3f} s)"],
        )
    ranges = {name: float(high[i] - low[i]) for i, name in enumerate(last.joint_names)}
    results = []
    for contact, accumulator in zip(contacts, accumulators):
        sigma = options.sigma if options.sigma is not None else contact.sigma
        try:
            estimate = finish_accumulator(accumulator, geometry, contact, sigma, options,
                                          ranges=ranges)
        except SolverError as exc:
            raise _contact_error(last.source.path, contact, exc) from None
        results.append(estimate)
    return LogEstimate(
        log=os.fspath(path),
        topic=last.source.topic,
        samples_used=samples,
        contacts=tuple(results),
        warnings=last.warnings,
    )


def _contact_error(path: str, contact: ContactSpec, exc: SolverError) -> SolverError:
    """``exc`` naming the log and the contact (once), as `estimate_joint_log` reports it."""
    prefix = f"contact {contact.name}: "
    message = exc.message if exc.message.startswith(prefix) else prefix + exc.message
    return SolverError(path, message)


def quality_failures(
    results: Sequence[LogEstimate],
    require_std: float | None = None,
    *,
    allow_misfit: bool = False,
    show: Callable[[Setting], str] = str,
) -> list[str]:
    """Reasons the quality gate fails (empty when it passes): unidentifiable, unconverged, the
    residuals do not fit the noise model (`lcest.fit`; not with ``allow_misfit``), std.

    ``show`` spells the parameters the reasons name (``require_std``), e.g. as a CLI's flags."""
    reasons = []
    for result in results:
        for contact in result.contacts:
            where = f"{result.log}: {contact.name}"
            misfit = contact.fit is not None and not contact.fit.consistent
            if misfit and not allow_misfit and contact.identifiable and contact.fit is not None:
                reasons.append(f"{where}: {contact.fit.verdict()}")
            if not contact.identifiable:
                reasons.append(f"{where}: {contact.identifiability}")
            elif not contact.converged:
                reasons.append(f"{where}: the solver did not converge ({contact.message})")
            elif require_std is not None:
                worst = float(np.max(contact.std)) if contact.std.size else float("inf")
                if not worst <= require_std:
                    reasons.append(
                        f"{where}: largest std {worst * 1000:.3g} mm exceeds "
                        f"{show(Setting('require_std'))} {require_std * 1000:.3g} mm"
                    )
    return reasons


# --- many logs -----------------------------------------------------------------------------------

_WORKER_GEOMETRY: dict[str, Geometry] = {}


def _worker_estimate(job: tuple[str, str, EstimateOptions]) -> LogEstimate:
    """Process-pool task: load the geometry once per worker, estimate one log, never raise."""
    from lcest.geometry import load_geometry

    path, geometry_path, options = job
    try:
        geometry = _WORKER_GEOMETRY.get(geometry_path)
        if geometry is None:
            geometry = _WORKER_GEOMETRY[geometry_path] = load_geometry(geometry_path)
        return estimate_log(path, geometry, options)
    except LcestError as exc:
        return failed_estimate(path, exc)


def _cluster_estimate(path: str, geometry: Geometry, options: EstimateOptions) -> LogEstimate:
    """Dask task: `_worker_estimate` with the geometry the client loaded (sent once per worker)."""
    try:
        return estimate_log(path, geometry, options)
    except LcestError as exc:
        return failed_estimate(path, exc)


def failed_estimate(path: str, exc: LcestError) -> LogEstimate:
    """The error record that stands for a log that could not be estimated."""
    return LogEstimate(log=path, topic=None, samples_used=0, contacts=(), error=str(exc),
                       failure=exc)


def estimate_many(
    paths: Sequence[str],
    geometry: Geometry,
    options: EstimateOptions | None = None,
    *,
    jobs: int = 1,
    dask: str | None = None,
) -> Iterator[LogEstimate]:
    """Estimate each log, yielding results in input order as soon as each is ready.

    A log that fails yields an error record (``LogEstimate.error``, ``LogEstimate.failure``)
    instead of stopping the others.  Results are identical whichever way they are computed.

    Args:
        paths: The joint logs, in the order their results are yielded.
        geometry: The loaded geometry every log is estimated with.
        options: As for `estimate_log`; None: the defaults.
        jobs: Worker processes; 1 estimates in this process.
        dask: The address of a ``dask.distributed`` scheduler whose workers estimate the logs
            (`lcest.cluster`); None: no cluster.

    Yields:
        One `LogEstimate` per path, in input order.

    Raises:
        LcestError: The dask scheduler cannot be reached, or dask is not installed.
    """
    options = options or EstimateOptions()
    if dask is not None:
        from lcest.cluster import dask_map

        # the geometry travels once per worker (its robot reloads there from the same file)
        yield from dask_map(_cluster_estimate, [os.fspath(p) for p in paths], dask,
                            geometry=geometry, options=options)
        return
    if jobs <= 1 or len(paths) <= 1:
        for path in paths:
            try:
                yield estimate_log(path, geometry, options)
            except LcestError as exc:
                yield failed_estimate(path, exc)
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    context = multiprocessing.get_context("spawn" if os.name == "nt" else "forkserver")
    tasks = [(os.fspath(p), os.fspath(geometry.path), options) for p in paths]
    from lcest.errors import current_spelling, use_spelling

    # the workers' warnings name settings as this process does (a CLI: its flags)
    with ProcessPoolExecutor(max_workers=min(jobs, len(paths)), mp_context=context,
                             initializer=use_spelling, initargs=(current_spelling(),)) as pool:
        yield from pool.map(_worker_estimate, tasks)


def window_words(options: EstimateOptions) -> list[MessagePart]:
    """``start_s=50 s and the end of the log`` for messages about an empty window."""
    start: list[MessagePart] = (["the start of the log"] if options.start_s is None
                                else [Setting("start_s", options.start_s), " s"])
    end: list[MessagePart] = (["the end of the log"] if options.end_s is None
                              else [Setting("end_s", options.end_s), " s"])
    return [*start, " and ", *end]
