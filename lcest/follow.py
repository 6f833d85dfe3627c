"""Online estimation: follow a growing joint log and keep linear contact estimates current.

``lcest estimate --follow`` reads a CSV file that is being appended to, CSV rows on standard input,
or an mcap file that is still being written, and updates the closed-form (linear) estimates of
`lcest.linear` from their running sums.  Nothing per sample is kept: memory is the sums, the
per-joint motion ranges, a bounded reservoir of `lcest.eiv.RESERVOIR_SIZE` configurations per
environment-point contact (for the bias correction below), at most `PENDING_SAMPLES`
configurations waiting to be summed and the unparsed tail of the input (at most one partial line
or record), so memory and work per sample are constant however long the robot keeps sensing.

What arrives is handled like this:

* Only complete lines (CSV) and complete records (mcap) are parsed; a partially written last
  line or record waits for the rest.  On standard input the last line may lack its newline: EOF
  completes it.  A file source that times out with a partial last line ignores it, with a warning.
* Samples must come in time order.  Batch reading sorts and de-duplicates the whole log; a stream
  cannot sort what it has already summed, so a sample whose stamp is not newer than the newest
  sample accepted so far (out of order, or a duplicate stamp) is dropped and counted.  On clean
  in-order data the final answer therefore equals batch ``lcest estimate`` on the same samples.
  Rows with NaN/inf positions are dropped and counted, as in batch reading.
* Time source (rostopic-echo CSV, mcap): ``--time-source header`` or ``log`` as asked; ``auto``
  takes header stamps unless the first sample's header stamp is zero, then log time for all
  samples.  Later samples whose header stamp is zero while header time is in use are dropped and
  counted (batch reading would switch the whole log to log time; a stream cannot).
* The writer truncating the file (it shrinks, or its first bytes change) or replacing it (another
  file at the path: log rotation) is an error: the sums cannot be un-added.
* Every selected contact must have a closed-form solution (`lcest.linear.is_linear`).
* Ctrl-C while waiting for data ends the follow like a timeout, with the final update.

Updates are emitted every ``every_n`` samples or every ``every_s`` seconds of log time (a chunk is
split exactly at the update point, so an update reports the same samples whatever the read sizes
were), plus one final update.  ``until_std`` is checked at every update: the follow stops at the
first update where every contact is identifiable and its largest std is at most ``until_std``
(the same test as ``lcest estimate --require-std``, on the corrected std, see below).

Poses reach the running sums through `lcest.estimate.feed_accumulator` and every update is
finished by `lcest.estimate.finish_accumulator`, as batch ``lcest estimate`` does (correction,
misfit test over the reservoir, the robot-at-rest test on each joint's range): one way for both.

Errors-in-variables correction (`lcest.eiv`), as batch ``lcest estimate``: every sample's
configuration is offered to the accumulator's index-hashed reservoir (cheap, the same subset batch
keeps), but computing the bias from it costs 7 x 4096 link poses (~10-15 ms per contact), too much
for every update. So an update *recomputes* a contact's bias only when the samples have doubled
since it was last computed or grown by `BIAS_REFRESH_SAMPLES`, and at the final update; in between
it *carries over* the last one. The bias is ``-S^-1 sum_i E[g_i]``: what is carried is the
per-sample mean of ``E[g_i]`` (and of its covariance), divided by the current normal matrix S at
each update. Early in a sweep S changes fast (a carried bias *vector* was 3-4 std off at 1.5x the
samples on the test sweep), the per-sample mean does not (0.01 std). The schedule depends on sample
counts only, so the lines do not depend on read sizes or machine speed. ``until_std`` is tested on
the corrected std; when a carried-over correction meets the target, the bias is recomputed and the
test repeated, so the follow stops on a recomputed correction.  The misfit test (`lcest.fit`,
part of the ``until_std`` test as of ``--require-std``) is run with every recomputation and
skipped on carried-over updates. The final answer equals the batch
estimate with the correction. Each JSON line says per contact whether it is corrected
(``bias_corrected``), the sample count its bias was computed at (``bias_samples``) and
``bias_note``.

Positions are world frame, metres; stds per world axis for environment points, per parameter for
planes and lines (see `lcest.results.ContactEstimate`).
"""

from __future__ import annotations

import io
import logging
import math
import os
import select
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO, Literal

import numpy as np
from numpy.typing import NDArray

from lcest.common import directional_std
from lcest.errors import LogReadError, Setting, SolverError, spell
from lcest.formats.base import IncrementalReader, ReadOptions, describe_topics
from lcest.formats.incremental import CsvIncremental, StreamNormaliser, open_incremental
from lcest.jointlog import JointBatch, JointLog, LogSource, NormalisationCounts, TimeSource
from lcest.linear import LinearAccumulator, is_linear
from lcest.pairs import pair_names
from lcest.results import ContactEstimate, LogEstimate

if TYPE_CHECKING:
    from lcest.geometry import Geometry
    from lcest.robot import RobotModel
    from lcest.shapes import ContactSpec

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Bytes read per poll.  About 12k CSV rows of six joints: large enough for numpy to amortise its
#: per-call cost, small enough that an update is never far behind the writer.
READ_BYTES = 1 << 20
#: Samples gathered before they are added to the sums (an update adds them at once): bounds the
#: buffer (pinocchio configurations, ~0.8 MB for a 6-joint arm) while amortising per-call costs.
PENDING_SAMPLES = 16384
#: Updates every this many samples when neither ``every_n`` nor ``every_s`` is given.
DEFAULT_EVERY_N = 1000
#: Seconds between polls of a file that has no new data.
DEFAULT_POLL_S = 0.1
#: Bytes at the start of a followed file and before the read offset that must stay unchanged.
_CHECK_BYTES = 64
#: Name of standard input in messages.
STDIN_NAME = "<stdin>"
#: An update recomputes a contact's errors-in-variables bias once the samples have grown by this
#: many (or doubled) since it was last computed; in between it carries the last one over.  A
#: recomputation costs about as much as 2000-3000 samples of a CSV pipe (10-15 ms), so at this
#: spacing it adds a few per cent at most, while at a 1 kHz log it is still every 100 s of log time
#: (the bias of one sensing motion drifts far slower than that).
BIAS_REFRESH_SAMPLES = 100_000
#: ``bias_note`` of an update that carries a bias over (``{samples}``: when it was computed).
BIAS_CARRIED = (
    "errors-in-variables bias carried over from {samples} samples (recomputed when the samples "
    "double or grow by {refresh}, and at the final update)"
)

StopReason = Literal["target", "eof", "timeout", "end", "interrupted"]


@dataclass(frozen=True)
class FollowOptions:
    """How to follow: which contacts, update cadence, stop rule, waiting, and how to read.

    ``every_n`` (samples) and ``every_s`` (seconds of log time) are exclusive; with neither,
    updates come every `DEFAULT_EVERY_N` samples.  ``until_std`` (m, or rad for plane/line tilt
    parameters, as ``--require-std``) stops at the first update that meets it.  ``timeout_s`` ends
    the follow after that many seconds of wall time without new data (None: wait for EOF or the
    end of the mcap data section).  ``sigma`` (m) overrides the geometry file's sigma.
    """

    contact: str | None = None
    every_n: int | None = None
    every_s: float | None = None
    until_std: float | None = None
    timeout_s: float | None = None
    poll_s: float = DEFAULT_POLL_S
    sigma: float | None = None
    topic: str | None = None
    time_source: TimeSource = "auto"
    angle_unit: Literal["rad", "deg"] | None = None  # None: the geometry's angle_unit:, or rad
    linear_joints: frozenset[str] = frozenset()  # log names of prismatic joints (never converted)

    def __post_init__(self) -> None:
        if self.every_n is not None and self.every_s is not None:
            raise ValueError("every_n and every_s are exclusive")
        if self.every_n is not None and self.every_n < 1:
            raise ValueError(f"every_n must be at least 1, got {self.every_n}")
        for name in ("every_s", "until_std", "timeout_s", "poll_s", "sigma"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")


@dataclass(frozen=True)
class ContactUpdate:
    """One contact at one update: its estimate, or why there is none yet (too few samples).

    ``bias_samples``: the sample count the errors-in-variables bias in ``estimate`` was computed
    at (the update's own count when recomputed, fewer when carried over), None when uncorrected.
    """

    name: str
    estimate: ContactEstimate | None
    note: str = ""
    bias_samples: int | None = None

    def to_json(self) -> dict[str, Any]:
        """``{"name", "position" | "plane" | "line", "std", "crlb_std", "identifiable", "bias",
        "bias_corrected", "bias_samples", "bias_note"}`` (plus ``note`` without an estimate)."""
        if self.estimate is None:
            return {"name": self.name, "std": None, "crlb_std": None, "identifiable": False,
                    "bias": None,
                    "bias_corrected": False, "bias_samples": None,
                    "bias_note": "no estimate yet", "note": self.note}
        full = self.estimate.to_json()
        out: dict[str, Any] = {"name": self.name}
        for key in ("position", "plane", "line"):
            if key in full:
                out[key] = full[key]
        out["std"] = full["std"]
        out["crlb_std"] = full.get("crlb_std")  # the efficient closed form's bound (lcest.weights)
        out["identifiable"] = full["identifiable"]
        out["bias"] = full["bias"]
        out["bias_corrected"] = full["bias_corrected"]
        out["bias_samples"] = self.bias_samples
        out["bias_note"] = self.estimate.bias_note or None
        return out


@dataclass(frozen=True)
class FollowUpdate:
    """The estimates after ``samples`` accepted samples; ``time_s`` is the last one's stamp (s)."""

    time_s: float | None
    samples: int
    contacts: tuple[ContactUpdate, ...]
    final: bool = False
    stopped: StopReason | None = None
    # what the stream dropped (`lcest.formats.incremental.StreamNormaliser`): ``stale_across_chunks``
    # (not newer than the newest sample accepted), ``non_finite``, ``zero_stamps``
    dropped: NormalisationCounts = field(default_factory=NormalisationCounts)

    @property
    def bias_carried(self) -> bool:
        """Some contact's correction was carried over from fewer samples, not recomputed."""
        return any(
            c.bias_samples is not None and c.bias_samples != self.samples for c in self.contacts
        )

    def to_json(self) -> dict[str, Any]:
        """The JSON line ``lcest estimate --follow`` prints."""
        out: dict[str, Any] = {
            "time": self.time_s,
            "samples": self.samples,
            "contacts": [c.to_json() for c in self.contacts],
            "final": self.final,
        }
        if self.final:
            out["stopped"] = self.stopped
            out["dropped"] = {"stale": self.dropped.stale_across_chunks,
                              "non_finite": self.dropped.non_finite,
                              "zero_stamps": self.dropped.zero_stamps}
        return out


@dataclass(frozen=True)
class FollowResult:
    """How a follow ended: the final update, why it stopped, and the estimate as a `LogEstimate`."""

    final: FollowUpdate
    stopped: StopReason
    estimate: LogEstimate

    @property
    def reached_target(self) -> bool:
        return self.stopped == "target"


# ----------------------------------------------------------------------------------------------
# The running estimate


class OnlineEstimator:
    """Running linear estimates of some contacts from joint samples fed in time order.

    ``add`` takes joint samples (log joint names, rad or m); `estimates` solves from the sums.
    Per-joint minima and maxima are kept so that a robot at rest is called unidentifiable exactly
    as batch `lcest.estimate.estimate_joint_log` does.  Environment points are corrected for the
    errors-in-variables bias, recomputed or carried over as the module docstring says.
    """

    def __init__(
        self,
        geometry: Geometry,
        contacts: Sequence[ContactSpec],
        *,
        sigma: float | None = None,
        source: LogSource | None = None,
    ) -> None:
        unsupported = [c for c in contacts if not is_linear(c)]
        if unsupported:
            pairs = ", ".join(pair_names("closed form"))
            listed = ", ".join(
                f"{c.name} ({c.shape.type} against {c.environment})" for c in unsupported
            )
            raise SolverError(
                geometry.path,
                [Setting("follow"), f" needs contacts with a closed-form solution ({pairs}); "
                 f"{listed} needs the iterative solver: pick a linear contact with ",
                 Setting("contact"), ", or run lcest estimate on the finished log"],
            )
        self.geometry = geometry
        self.contacts = tuple(contacts)
        self.sigma = sigma
        self.source = source or LogSource(path=STDIN_NAME, format="csv")
        self._robot: RobotModel = geometry.require_robot()
        self._accumulators = {c.name: LinearAccumulator(c) for c in self.contacts}
        self._links = tuple(dict.fromkeys(c.link for c in self.contacts))
        self._carried: dict[str, _CarriedBias] = {}
        self._weighed_at: dict[str, int] = {}  # samples when each first epoch was last weighed
        # configurations not yet in the sums: a pipe delivers a few hundred rows per read, and
        # the poses, the sums and the reservoir cost less per sample in larger blocks
        self._pending: list[FloatArray] = []
        self._pending_samples = 0
        self._names: tuple[str, ...] | None = None
        self._low: FloatArray | None = None
        self._high: FloatArray | None = None
        self.samples = 0
        self.last_ns: int | None = None

    @property
    def joint_names(self) -> tuple[str, ...] | None:
        return self._names

    def add(self, joint_names: tuple[str, ...], stamps_ns: IntArray, position: FloatArray) -> None:
        """Add samples (in time order, finite) of the log joints ``joint_names``."""
        n = int(stamps_ns.shape[0])
        if n == 0:
            return
        if self._names is None:
            self._names = joint_names
        elif joint_names != self._names:
            raise LogReadError(
                self.source.path,
                [f"the joint names changed from {', '.join(self._names)} to "
                 f"{', '.join(joint_names)}; ", Setting("follow"),
                 " needs every sample to carry the same joints"],
            )
        chunk = JointLog(
            stamps_ns=stamps_ns,
            joint_names=joint_names,
            position=position,
            velocity=None,
            effort=None,
            source=self.source,
        )
        self._pending.append(self._robot.configurations(
            chunk, self.geometry.joint_names, fixed=self.geometry.fixed_joint_values(),
            frames=self._links,
        ))
        self._pending_samples += n
        if self._pending_samples >= PENDING_SAMPLES:
            self._flush()
        low, high = position.min(axis=0), position.max(axis=0)
        self._low = low if self._low is None else np.minimum(self._low, low)
        self._high = high if self._high is None else np.maximum(self._high, high)
        self.samples += n
        self.last_ns = int(stamps_ns[-1])

    def _flush(self) -> None:
        """Add the pending configurations' link poses to the sums (and the bias reservoirs),
        through `lcest.estimate.feed_accumulator` as batch estimation does."""
        from lcest.estimate import feed_accumulator

        if not self._pending:
            return
        q = self._pending[0] if len(self._pending) == 1 else np.concatenate(self._pending)
        self._pending, self._pending_samples = [], 0
        for contact in self.contacts:
            try:
                feed_accumulator(self._accumulators[contact.name], q, self.geometry, contact,
                                 with_configurations=True)
            except SolverError as exc:
                raise SolverError(
                    self.source.path, f"contact {contact.name}: {exc.message}"
                ) from None

    def _ranges(self) -> dict[str, float]:
        """Each logged joint's range (max - min) so far, for `lcest.estimate.finish_accumulator`'s
        test of a robot at rest: exactly what it would compute from the whole log."""
        assert self._names is not None and self._low is not None and self._high is not None
        return {name: float(self._high[i] - self._low[i]) for i, name in enumerate(self._names)}

    def estimates(self, *, strict: bool, fresh: bool = False) -> tuple[ContactUpdate, ...]:
        """Solve every contact from the sums.

        With ``strict`` a contact that cannot be solved yet (too few samples) raises
        `SolverError` naming the source, as batch estimation does; otherwise it is reported
        with a note.  ``fresh`` recomputes every errors-in-variables bias (the final update,
        ``until_std`` decisions); otherwise a bias is recomputed only when `_refresh_due`.
        """
        self._flush()
        out = []
        for contact in self.contacts:
            sigma = self.sigma if self.sigma is not None else contact.sigma
            carried = self._carried.get(contact.name)
            recompute = fresh or carried is None or self._refresh_due(carried.samples)
            # the pending first weighting epoch is weighted afresh on the bias's schedule
            weighed = self._weighed_at.get(contact.name)
            reweigh = fresh or weighed is None or self._refresh_due(weighed)
            if reweigh:
                self._weighed_at[contact.name] = self.samples
            try:
                estimate, bias_samples = self._estimate(contact, sigma, recompute, carried,
                                                        reweigh)
            except SolverError as exc:
                if strict:
                    raise SolverError(
                        self.source.path, f"contact {contact.name}: {exc.message}"
                    ) from None
                out.append(ContactUpdate(contact.name, None, exc.message))
                continue
            out.append(ContactUpdate(contact.name, estimate, bias_samples=bias_samples))
        return tuple(out)

    def _refresh_due(self, computed_at: int) -> bool:
        """Whether a bias computed at ``computed_at`` samples is due for recomputation."""
        return self.samples >= 2 * computed_at or self.samples - computed_at >= BIAS_REFRESH_SAMPLES

    def _estimate(
        self,
        contact: ContactSpec,
        sigma: float | None,
        recompute: bool,
        carried: _CarriedBias | None,
        reweigh: bool = True,
    ) -> tuple[ContactEstimate, int | None]:
        """The contact's estimate and the sample count its bias was computed at (None: none),
        finished by `lcest.estimate.finish_accumulator` as batch estimation finishes it."""
        from lcest.estimate import EstimateOptions, finish_accumulator

        accumulator = self._accumulators[contact.name]
        options = EstimateOptions(sigma=sigma)
        if not recompute and carried is not None:
            estimate = finish_accumulator(
                accumulator, self.geometry, contact, sigma, options, ranges=self._ranges(),
                carried_bias=lambda uncorrected: self._carry(accumulator, uncorrected, carried),
                misfit_test=False,  # as the bias: recomputed with it, at the final update too
                reweigh=reweigh,
            )
            return estimate, carried.samples if estimate.bias_corrected else None
        estimate = finish_accumulator(accumulator, self.geometry, contact, sigma, options,
                                      ranges=self._ranges(), reweigh=reweigh)
        if not estimate.bias_corrected:
            return estimate, None
        assert estimate.bias is not None
        uncorrected = accumulator.estimate(sigma=sigma, reweigh=False)  # as just weighed
        normal_inverse = _normal_inverse(uncorrected)
        if normal_inverse is None:
            return estimate, self.samples  # no residual scatter: nothing to carry
        # The bias's own covariance is what the correction added to the uncorrected one.  Both
        # are kept as per-sample means before the division by the normal matrix S (the bias is
        # -S^-1 sum_i E[g_i]): while the motion is still widening S changes fast, the mean of
        # E[g_i] over the samples does not.
        per_sample = np.linalg.inv(normal_inverse) / self.samples
        self._carried[contact.name] = _CarriedBias(
            gradient=per_sample @ estimate.bias,
            covariance=per_sample @ (estimate.covariance - uncorrected.covariance) @ per_sample,
            joint_noise=estimate.joint_noise,
            samples=self.samples,
        )
        return estimate, self.samples

    def _carry(
        self, accumulator: LinearAccumulator, estimate: ContactEstimate, carried: _CarriedBias
    ) -> ContactEstimate:
        """``estimate`` (uncorrected) corrected with a bias computed at fewer samples.

        As `lcest.linear.LinearAccumulator` corrects: the position moves by minus the bias, the
        bias's covariance joins both covariances, and the link point follows the position.  Left
        uncorrected when the estimate cannot be (a weak direction, or no environment point).
        """
        normal_inverse = _normal_inverse(estimate)
        if (
            estimate.position is None
            or normal_inverse is None
            or not np.all(np.isfinite(estimate.std))
        ):
            return estimate
        # back from per-sample means to this update: bias = -S^-1 sum_i E[g_i]
        divide = self.samples * normal_inverse
        bias = divide @ carried.gradient
        bias_covariance = divide @ carried.covariance @ divide.T
        bias_covariance = 0.5 * (bias_covariance + bias_covariance.T)
        covariance = estimate.covariance + bias_covariance
        isotropic = estimate.covariance_isotropic
        return replace(
            estimate,
            position=estimate.position - bias,
            covariance=covariance,
            std=np.sqrt(np.clip(np.diag(covariance), 0.0, None)),
            weak_std=directional_std(covariance, estimate.weak_direction),
            covariance_isotropic=None if isotropic is None else isotropic + bias_covariance,
            link_point=accumulator.link_point_at(estimate.position - bias),
            bias=bias,
            bias_corrected=True,
            bias_std=np.sqrt(np.clip(np.diag(bias_covariance), 0.0, None)),
            joint_noise=carried.joint_noise,
            bias_note=BIAS_CARRIED.format(samples=carried.samples, refresh=BIAS_REFRESH_SAMPLES),
        )


@dataclass(frozen=True)
class _CarriedBias:
    """A contact's last computed errors-in-variables bias, computed at ``samples`` samples, as
    per-sample means before the normal matrix divides them: ``gradient`` = ``S bias / n`` (m) and
    ``covariance`` = ``S C_bias S / n^2`` (m^2), S the normal matrix (dimensionless, world frame);
    ``joint_noise`` rad."""

    gradient: FloatArray
    covariance: FloatArray
    joint_noise: float | None
    samples: int


def _normal_inverse(estimate: ContactEstimate) -> FloatArray | None:
    """``S^-1``, S the normal matrix of an uncorrected environment-point estimate, from its
    isotropic covariance ``sigma^2 S^-1``; None without residual scatter (sigma 0)."""
    isotropic = estimate.covariance_isotropic
    if isotropic is None or not (estimate.sigma > 0.0) or not np.all(np.isfinite(isotropic)):
        return None
    return np.asarray(isotropic / estimate.sigma**2, dtype=np.float64)


# ----------------------------------------------------------------------------------------------
# Where the bytes come from


class _FileFeed:
    """New bytes of a file being appended to; truncation and replacement are errors."""

    is_file = True

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            self._fd = os.open(path, os.O_RDONLY)
            st = os.fstat(self._fd)
        except OSError as exc:
            raise LogReadError(path, f"cannot open: {exc.strerror or exc}") from None
        self._identity = (st.st_dev, st.st_ino)
        self._offset = 0
        # The first bytes and the last bytes read, re-checked on every poll: a writer that
        # truncates and rewrites (logrotate's copytruncate, a restarted logger) is caught even
        # when the new content has the same header and has already grown past our offset.
        self._head = b""
        self._last = b""

    def close(self) -> None:
        os.close(self._fd)

    def read(self, wait_s: float) -> bytes | None:
        """Bytes appended since the last call (b'' if none yet); never None (files do not end)."""
        del wait_s  # files are polled by the caller; reading never blocks
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            raise LogReadError(
                self.path, "the file was removed or renamed while being followed (log rotation?)"
            ) from None
        except OSError as exc:
            raise LogReadError(self.path, f"cannot stat: {exc.strerror or exc}") from None
        if (st.st_dev, st.st_ino) != self._identity:
            raise LogReadError(
                self.path,
                "the file was replaced by another one while being followed (log rotation?); the "
                "estimate so far cannot continue into a new file: follow the new file afresh",
            )
        if st.st_size < self._offset:
            raise LogReadError(
                self.path,
                f"the file shrank from {self._offset} to {st.st_size} bytes while being followed "
                "(truncated by its writer?); the samples already summed cannot be taken back: "
                "follow it afresh",
            )
        try:
            same = (not self._head or os.pread(self._fd, len(self._head), 0) == self._head) and (
                not self._last
                or os.pread(self._fd, len(self._last), self._offset - len(self._last))
                == self._last
            )
            if not same:
                raise LogReadError(
                    self.path,
                    "the file was rewritten while being followed (truncated and written again?); "
                    "the samples already summed cannot be taken back: follow it afresh",
                )
            data = os.pread(self._fd, READ_BYTES, self._offset) if st.st_size > self._offset else b""
        except OSError as exc:
            raise LogReadError(self.path, f"cannot read: {exc.strerror or exc}") from None
        if data:
            if len(self._head) < _CHECK_BYTES:
                self._head = (self._head + data)[:_CHECK_BYTES]
            self._last = (self._last + data)[-_CHECK_BYTES:]
        self._offset += len(data)
        return data


class _StreamFeed:
    """Bytes from a pipe (standard input); None at EOF."""

    is_file = False

    def __init__(self, stream: BinaryIO, name: str = STDIN_NAME) -> None:
        self.path = name
        self._stream = stream
        self._fd: int | None
        try:
            self._fd = stream.fileno()
        except (OSError, AttributeError, io.UnsupportedOperation, ValueError):
            self._fd = None  # an in-memory stream (tests): plain blocking reads

    def close(self) -> None:
        """Standard input belongs to the process; it is not closed here."""

    def read(self, wait_s: float) -> bytes | None:
        """Up to `READ_BYTES` available bytes, b'' if none arrived within ``wait_s``, None at EOF."""
        try:
            if self._fd is None:
                reader = getattr(self._stream, "read1", self._stream.read)
                data = reader(READ_BYTES)
            else:
                ready, _, _ = select.select([self._fd], [], [], wait_s)
                if not ready:
                    return b""
                data = os.read(self._fd, READ_BYTES)
        except OSError as exc:
            raise LogReadError(self.path, f"cannot read: {exc.strerror or exc}") from None
        return data or None


# ----------------------------------------------------------------------------------------------
# From batches to accepted samples


class _Cadence:
    """Where updates fall: after every N samples, or at the first sample T seconds on."""

    def __init__(self, every_n: int | None, every_s: float | None) -> None:
        self._every_n = every_n if every_n is not None or every_s is not None else DEFAULT_EVERY_N
        self._every_ns = None if every_s is None else max(round(every_s * 1e9), 1)
        self._grid_start: int | None = None
        self._next_ns: int | None = None

    def cuts(self, stamps: IntArray, samples_before: int) -> list[int]:
        """Indices ``i`` such that an update falls right after sample ``stamps[i]``."""
        n = int(stamps.size)
        if self._every_ns is None:
            assert self._every_n is not None
            step = self._every_n
            first = step - samples_before % step - 1
            return list(range(first, n, step))
        if self._grid_start is None:
            self._grid_start = int(stamps[0])
            self._next_ns = self._grid_start + self._every_ns
        assert self._next_ns is not None
        out: list[int] = []
        lo = 0
        while lo < n:
            index = int(np.searchsorted(stamps[lo:], self._next_ns, side="left")) + lo
            if index >= n:
                break
            out.append(index)
            elapsed = int(stamps[index]) - self._grid_start
            self._next_ns = self._grid_start + (elapsed // self._every_ns + 1) * self._every_ns
            lo = index + 1
        return out


# ----------------------------------------------------------------------------------------------
# The loop


def _open(
    source: str | os.PathLike[str], options: FollowOptions, stdin: BinaryIO | None
) -> tuple[_FileFeed | _StreamFeed, IncrementalReader]:
    text = os.fspath(source)
    if text == "-":
        stream = stdin if stdin is not None else sys.stdin.buffer
        return _StreamFeed(stream), CsvIncremental(STDIN_NAME)
    path = Path(text)
    if not path.exists():
        raise LogReadError(path, "no such file (start the writer first, or follow - for a pipe)")
    if path.is_dir():
        raise LogReadError(
            path,
            ["is a folder; ", Setting("follow"),
             " reads a growing CSV or mcap file, or CSV on standard input (-)"],
        )
    return _FileFeed(path), open_incremental(path, options.topic)


def follow(
    source: str | os.PathLike[str],
    geometry: Geometry,
    options: FollowOptions | None = None,
    emit: Callable[[FollowUpdate], None] | None = None,
    *,
    stdin: BinaryIO | None = None,
) -> FollowResult:
    """Follow ``source`` (a growing CSV or mcap file, or ``-`` for CSV on ``stdin``).

    ``emit`` receives every update, the final one included (``final=True``).  Returns when the
    target std is met, at EOF of a stream, at the end of an mcap data section, or after
    ``timeout_s`` seconds without new data.  Raises `LcestError` subclasses naming the source for
    bad input, truncation or replacement of the file, and for too few samples at the end.
    """
    from lcest.estimate import selected_contacts
    options = options or FollowOptions()
    read = geometry.read_options(
        ReadOptions(topic=options.topic, time_source=options.time_source,
                    angle_unit=options.angle_unit),
        options.contact,
    )
    options = replace(options, angle_unit=read.angle_unit, linear_joints=read.linear_joints)
    contacts = selected_contacts(geometry, options.contact)
    feed, parser = _open(source, options, stdin)
    name = feed.path if isinstance(feed.path, str) else str(feed.path)
    if options.topic is not None and isinstance(parser, CsvIncremental):
        log.warning("%s: CSV has no topics: %s was ignored", name,
                    spell(Setting("topic", options.topic)))
    try:
        return _run(feed, parser, name, geometry, contacts, options, read,
                    emit or (lambda _u: None))
    finally:
        feed.close()


def _run(
    feed: _FileFeed | _StreamFeed,
    parser: IncrementalReader,
    name: str,
    geometry: Geometry,
    contacts: tuple[ContactSpec, ...],
    options: FollowOptions,
    read: ReadOptions,
    emit: Callable[[FollowUpdate], None],
) -> FollowResult:
    estimator = OnlineEstimator(
        geometry, contacts, sigma=options.sigma, source=LogSource(path=name, format="csv")
    )
    intake = StreamNormaliser(read, name)
    cadence = _Cadence(options.every_n, options.every_s)
    stopped: StopReason | None = None
    last_update: FollowUpdate | None = None

    def update(final: bool, reason: StopReason | None, fresh: bool = False) -> FollowUpdate:
        return FollowUpdate(
            time_s=_seconds(estimator.last_ns),
            samples=estimator.samples,
            contacts=estimator.estimates(strict=final, fresh=final or fresh),
            final=final,
            stopped=reason,
            dropped=intake.counts,
        )

    def take(batches: list[JointBatch]) -> bool:
        """Add batches; True when an update met the target (the follow stops there)."""
        nonlocal last_update
        for names, stamps, position in intake.accept(batches, parser.file_time):
            start = 0
            for cut in cadence.cuts(stamps, estimator.samples):
                estimator.add(names, stamps[start : cut + 1], position[start : cut + 1])
                start = cut + 1
                last_update = update(False, None)
                if last_update.bias_carried and _meets(last_update, options.until_std, name):
                    # decide on a recomputed correction, not a carried-over one
                    last_update = update(False, None, fresh=True)
                if _meets(last_update, options.until_std, name):
                    last_update = FollowUpdate(
                        last_update.time_s, last_update.samples, last_update.contacts,
                        final=True, stopped="target", dropped=intake.counts,
                    )
                    return True
                emit(last_update)
            estimator.add(names, stamps[start:], position[start:])
        return False

    last_data = time.monotonic()
    while stopped is None:
        try:
            data = feed.read(options.poll_s)
        except KeyboardInterrupt:
            # Ctrl-C while waiting for data ends the follow like a timeout (as ``tail -f`` users
            # expect), with the final line; during a sum update it stays an interruption.
            stopped = "interrupted"
            break
        if data is None:
            stopped = "target" if take(parser.finish()) else "eof"
            break
        if data:
            last_data = time.monotonic()
            if take(parser.feed(data)):
                stopped = "target"
            elif parser.finished:
                stopped = "end"
            continue
        if options.timeout_s is not None and time.monotonic() - last_data >= options.timeout_s:
            stopped = "timeout"
            break
        if feed.is_file:
            try:
                time.sleep(options.poll_s)
            except KeyboardInterrupt:
                stopped = "interrupted"

    if stopped in ("timeout", "interrupted") and parser.pending_bytes:
        log.warning(
            "%s: ignored %d bytes of an incomplete last line or record at the %s",
            name,
            parser.pending_bytes,
            "timeout" if stopped == "timeout" else "interruption",
        )
    if estimator.samples == 0:
        where = _topics_note(parser)
        raise LogReadError(
            name, f"no joint samples arrived before {_ended_words(stopped, options)}{where}"
        )
    counts = intake.counts
    for what, count in (
        ("out-of-order or duplicate samples", counts.stale_across_chunks),
        ("samples with NaN/inf positions", counts.non_finite),
        ("samples with a zero header stamp", counts.zero_stamps),
    ):
        if count:
            log.warning("%s: dropped %d %s", name, count, what)
    reached = stopped == "target" and last_update is not None
    final = last_update if reached and last_update is not None else update(True, stopped)
    emit(final)
    return FollowResult(final=final, stopped=stopped, estimate=_log_estimate(final, name, parser))


def _seconds(stamp_ns: int | None) -> float | None:
    """Stamp in seconds, via its decimal text so that JSON shows ``...49.99``, not ``...49.9900002``."""
    if stamp_ns is None:
        return None
    seconds, nanos = divmod(stamp_ns, 1_000_000_000)
    return float(f"{seconds}.{nanos:09d}")


def _meets(update: FollowUpdate, until_std: float | None, name: str) -> bool:
    if until_std is None or any(c.estimate is None for c in update.contacts):
        return False
    from lcest.estimate import quality_failures

    return not quality_failures([_as_log_estimate(update, name, None)], until_std)


def _as_log_estimate(update: FollowUpdate, name: str, topic: str | None) -> LogEstimate:
    return LogEstimate(
        log=name,
        topic=topic,
        samples_used=update.samples,
        contacts=tuple(c.estimate for c in update.contacts if c.estimate is not None),
    )


def _log_estimate(update: FollowUpdate, name: str, parser: IncrementalReader) -> LogEstimate:
    return _as_log_estimate(update, name, parser.topic)


def _ended_words(stopped: StopReason, options: FollowOptions) -> str:
    if stopped == "interrupted":
        return "the interruption (Ctrl-C)"
    if stopped == "timeout":
        return f"the timeout ({options.timeout_s:g} s without new data)"
    if stopped == "end":
        return "the end of the mcap data section"
    return "the end of the input"


def _topics_note(parser: IncrementalReader) -> str:
    topics = parser.topics
    if topics is not None and parser.topic is None:
        return f" (no sensor_msgs/JointState messages; topics: {describe_topics(topics)})"
    return ""
