"""Estimate contacts from one log with known geometry: reader -> poses -> solver -> result.

`estimate_log` is the whole per-log job as a plain importable function, so users can map it over
many logs with any engine (multiprocessing, Dask, Ray, Spark).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import NDArray

from lcest.errors import LcestError, SolverError
from lcest.formats import ReadOptions, read_log
from lcest.jointlog import JointLog
from lcest.results import ContactEstimate, LogEstimate

if TYPE_CHECKING:
    from lcest.geometry import Geometry
    from lcest.shapes import ContactSpec

log = logging.getLogger(__name__)

Loss = Literal["linear", "huber", "cauchy"]

#: Samples per chunk when link poses are streamed into the running sums: large enough for numpy
#: to amortise its per-call cost, small enough to stay in cache-sized working sets.
POSE_CHUNK = 65536

#: A joint counts as having moved when its range in the log exceeds this (rad or m).  Joint noise
#: in real logs is around 1e-4 rad; sensing motions sweep tenths of a radian.
MOTION_RANGE_FLOOR = 1e-3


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
    q = robot.configurations(joint_log, geometry.joint_names)
    return robot.frame_poses(contact.link, q)


def link_pose_chunks(
    q: NDArray[np.float64], geometry: Geometry, contact: ContactSpec, chunk: int = POSE_CHUNK
) -> Iterator[tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """`link_poses` of consecutive blocks of configurations ``q`` (n, nq), for streaming."""
    robot = geometry.require_robot()
    for start in range(0, len(q), chunk):
        yield robot.frame_poses(contact.link, q[start:start + chunk])


def load_window(path: str | os.PathLike[str], options: EstimateOptions) -> JointLog:
    """Read a log and cut it to the requested window; refuse an empty window."""
    joint_log = read_log(path, options.read)
    windowed = joint_log.window(options.start_s, options.end_s)
    if len(windowed) == 0:
        raise LcestError(
            path,
            f"no samples between --start {options.start_s} and --end {options.end_s} s "
            f"(the log spans 0 to {joint_log.duration_s:.3f} s)",
        )
    return windowed


def motion_note(joint_log: JointLog, geometry: Geometry, contact: ContactSpec) -> str | None:
    """Words for the case where no joint that moves the contact link moved in this log."""
    robot = geometry.require_robot()
    moving = robot.joints_moving(contact.link)
    reverse = {model: logged for logged, model in geometry.joint_names.items()}
    ranges = {}
    for joint in moving:
        name = reverse.get(joint, joint)
        if name in joint_log.joint_names:
            column = joint_log.column(name)
            ranges[joint] = float(np.ptp(column)) if column.size else 0.0
    if not moving:
        return f"no joint moves {contact.link}: its contact cannot be found from joint motion"
    if ranges and max(ranges.values()) < MOTION_RANGE_FLOOR:
        return (
            f"the joints that move {contact.link} ({', '.join(moving)}) did not move in this log "
            f"(largest range {max(ranges.values()):.2g}); the robot was at rest"
        )
    return None


def estimate_joint_log(
    joint_log: JointLog,
    geometry: Geometry,
    options: EstimateOptions | None = None,
) -> LogEstimate:
    """Estimate every selected contact from an already read (and windowed) joint log."""
    from lcest.linear import is_linear
    from lcest.solve import solve_contact, solve_contact_streaming

    options = options or EstimateOptions()
    results: list[ContactEstimate] = []
    warnings = list(joint_log.warnings)
    robot = geometry.require_robot()
    q = robot.configurations(joint_log, geometry.joint_names)
    for contact in selected_contacts(geometry, options.contact):
        sigma = options.sigma if options.sigma is not None else contact.sigma
        try:
            if is_linear(contact) and options.loss == "linear" and not options.keep_residuals:
                # The closed forms need only running sums: stream the poses through them.
                estimate = solve_contact_streaming(
                    contact, link_pose_chunks(q, geometry, contact), sigma=sigma
                )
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
        except SolverError as exc:
            raise SolverError(joint_log.source.path, f"contact {contact.name}: {exc.message}") from None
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
    from dataclasses import replace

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
) -> LogEstimate:
    """Read ``path`` and estimate its contacts with ``geometry`` (a `Geometry` or a YAML path).

    The whole per-log job; picklable arguments, so it can be mapped over logs in other processes.
    """
    from lcest.geometry import Geometry, load_geometry

    geo = geometry if isinstance(geometry, Geometry) else load_geometry(geometry)
    options = options or EstimateOptions()
    joint_log = load_window(path, options)
    result = estimate_joint_log(joint_log, geo, options)
    return LogEstimate(
        log=os.fspath(path),
        topic=result.topic,
        samples_used=result.samples_used,
        contacts=result.contacts,
        warnings=result.warnings,
    )


def quality_failures(
    results: Sequence[LogEstimate], require_std: float | None = None
) -> list[str]:
    """Reasons the quality gate fails (empty when it passes): unidentifiable, unconverged, std."""
    reasons = []
    for result in results:
        for contact in result.contacts:
            where = f"{result.log}: {contact.name}"
            if not contact.identifiable:
                reasons.append(f"{where}: {contact.identifiability}")
            elif not contact.converged:
                reasons.append(f"{where}: the solver did not converge ({contact.message})")
            elif require_std is not None:
                worst = float(np.max(contact.std)) if contact.std.size else float("inf")
                if not worst <= require_std:
                    reasons.append(
                        f"{where}: largest std {worst * 1000:.3g} mm exceeds --require-std "
                        f"{require_std * 1000:.3g} mm"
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


def failed_estimate(path: str, exc: LcestError) -> LogEstimate:
    """The error record that stands for a log that could not be estimated."""
    return LogEstimate(log=path, topic=None, samples_used=0, contacts=(), error=str(exc))


def estimate_many(
    paths: Sequence[str],
    geometry: Geometry,
    options: EstimateOptions | None = None,
    *,
    jobs: int = 1,
) -> Iterator[LogEstimate]:
    """Estimate each log, yielding results in input order as soon as each is ready.

    A log that fails yields an error record (``LogEstimate.error``) instead of stopping the
    others.  ``jobs > 1`` uses a process pool; results are identical to ``jobs == 1``.
    """
    options = options or EstimateOptions()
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
    with ProcessPoolExecutor(max_workers=min(jobs, len(paths)), mp_context=context) as pool:
        yield from pool.map(_worker_estimate, tasks)
