"""Synthetic active-sensing logs: the robot keeps a contact while it sweeps its free joints.

Given a geometry file (the robot and its contact specs) and a *truth file* (the true shape, the
true environment feature and the motion), `simulate` solves the contact constraint for every
sample, so the simulated log is what a force-controlled robot sliding or rolling a link over an
object would record, then adds joint noise, an optional approach phase and optional outliers.

Truth file (YAML)
-----------------
::

    lcest: 1                       # format version (required)
    rate_hz: 100                   # optional, samples per second (default 100)
    start_time: 1700000000.0       # optional, UNIX seconds of the first sample
    sessions:                      # one entry per log you may want to simulate
      - name: armrest_a            # optional (default session1, session2, ...)
        contact: forearm_edge      # a contact of the geometry file (optional if it has one)
        shape: {type: edge, point: [0.06, -0.045, 0.0], direction: [0, 0, 1]}
                                   # optional: the TRUE shape, link frame, metres (same keys as the
                                   # geometry file); default: the geometry file's shape
        environment:               # the TRUE environment feature, world frame, metres; one of
          point: [0.61, -0.19, 0.55]            # environment: point
          # plane: {normal: [0, 0, 1], offset: 0.7}   # environment: plane, n.x = offset
          # line: {point: [..], direction: [..]}      # environment: line
          # touch: {along: 0.25}                # derive it from the start configuration: the
          #                                     # robot-side point touching at the start (see below)
        motion:
          start: {joint1: 0.3, joint2: -0.6, joint3: 2.9}   # rad or m; joints not listed are 0
          sweep: {joint2: [-0.25, 0.25]}        # offsets from the start value, low <= 0 <= high
          solve: [joint3]                       # optional: joints that keep the contact
                                                # (default: the joints moving the link, not swept)
          cycles: 1                             # optional: back-and-forth sweeps per log
        extra_joints: {gripper: 0.0}           # optional: constant log joints the model lacks
        logs: [armrest_a.csv]                  # optional: the logs simulated from this session

Joint names may be model names or the log names of the geometry file's ``joint_names:`` map.

``touch`` places the environment feature where the robot shape is at the start configuration:
``along: s`` is the point ``s`` metres along an edge from its ``point``; ``link_point: [x, y, z]``
is a point in the link frame projected onto the shape's surface (edge, face, sphere, capsule, box);
without either the shape's own point (edge, face, point) is used.  For a ``plane`` environment add
``normal: [..]`` (the offset follows); for a ``line`` add ``direction: [..]``.  When the feature
is given explicitly instead, the start configuration only needs to be near the contact: it is first
moved onto it along the ``solve`` joints.

Long logs
---------
A session may give ``episodes:`` instead of ``environment:`` and ``motion:``: a long log with
several contact episodes (``lcest segment``'s test data).  Each episode has ``start`` and ``end``
(seconds from the log start: its first sample in contact and the first after it), an
``environment`` and a ``motion`` as a session has (the sweep runs over the episode), and
optionally ``slip: {at: S, shift: [dx, dy, dz]}``: at S seconds the environment point jumps by
the shift (world, metres) and the contact goes on there (the solve joints move onto it; point
environments only).  The session may add ``approach`` (seconds of approach before and of release
after each episode, default 0.5) and ``duration`` (seconds of log, default 1 s after the last
release).  So the truth file records every boundary; `SimulatedLog.episodes` gives them in
samples.  Before the first approach the robot rests where it starts, after the last release
where it ends; between episodes it moves freely, smoothly through a detour (`_free_leg`).
Approaches and releases move every joint of the contact link along the minimum-norm direction
off the contact (`_away_path`).  ``--samples`` and ``--approach`` do not apply to such sessions.

How the motion is made
----------------------
The swept joints follow ``offset = high * sin(phi)`` while ``sin(phi) >= 0`` and ``-low * sin(phi)``
otherwise, phi running over ``cycles`` periods (the k-th swept joint at ``1 + k/2`` times that rate,
so two swept joints trace a Lissajous figure).  The ``solve`` joints are found by Gauss-Newton on
the contact residual (the vector from the environment point to the edge, the signed distance of a
point from a plane, ...), minimum-norm steps, continued from the previous sample so the solution
stays on one branch.  The continuation runs on at most `MAX_KNOTS` samples; denser logs are
interpolated between those with a cubic spline and then every sample is polished by vectorised
Gauss-Newton, so without noise every sample's contact distance is below `CONTACT_TOLERANCE`.
Logs longer than `POLISH_LIMIT` samples (benchmark logs) are not polished: the spline error is
measured on an evenly spaced subset, logged and reported in `SimulatedLog.max_contact_error`
(typically ~1e-9 m for 1M samples over a few cycles).

Noise (`SimulationOptions.noise_deg`) is Gaussian, independent per joint and sample, added after
solving: ``noise_deg`` degrees for revolute joints and ``noise_deg`` *millimetres* for prismatic
ones.  The approach phase moves the solve joints from a configuration `APPROACH_DISTANCE` away
(not in contact) to the start.  Outliers add a Gaussian jump of `OUTLIER_JUMP_DEG` degrees (or
millimetres) to every joint that moves the contact link on a random fraction of contact samples.
The same seed gives the same log.
"""

from __future__ import annotations

import dataclasses
import difflib
import logging
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from lcest.errors import GeometryError, Setting, SolverError
from lcest.progress import tracked
from lcest.shapes import (
    Box,
    Capsule,
    ContactSpec,
    Edge,
    Environment,
    Face,
    Mesh,
    Point,
    Shape,
    Sphere,
    unit,
)

if TYPE_CHECKING:
    from lcest.geometry import Geometry
    from lcest.jointlog import JointLog
    from lcest.robot import RobotModel

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: Samples per second when the truth file does not say (a typical joint_states rate).
DEFAULT_RATE_HZ = 100.0
#: UNIX time of the first sample when the truth file does not say (2023-11-14).
DEFAULT_START_TIME_S = 1_700_000_000.0
DEFAULT_START_TIME_NS = round(DEFAULT_START_TIME_S * 1e9)
#: Without noise every polished sample touches to within this distance (m).
CONTACT_TOLERANCE = 1e-10
#: Most samples solved one after another by continuation; denser logs are interpolated.
MAX_KNOTS = 400
#: Fewest continuation steps over a sweep: a 10-sample log is solved on this grid and sampled.
MIN_KNOTS = 100
#: Logs up to this many samples are polished sample by sample (vectorised); longer ones are not.
POLISH_LIMIT = 250_000
#: Distance (m) from the contact at which the approach phase starts.
APPROACH_DISTANCE = 0.03
#: How far (rad, or m for prismatic joints) free motion between episodes detours off the straight
#: line in joint space (`_free_leg`).
FREE_DETOUR = 0.2
#: Standard deviation of an outlier jump: degrees for revolute joints, millimetres for prismatic.
OUTLIER_JUMP_DEG = 5.0

# Gauss-Newton settings: forward-difference step (rad or m), most iterations, largest step (rad).
_FD_STEP = 1e-7
_MAX_ITERATIONS = 40
_MAX_STEP = 0.2
_POLISH_BLOCK = 50_000
# Between neighbouring knots the solve joints move by milliradians; a larger correction from the
# extrapolated guess means Newton left the branch it was following (or passed a singular pose).
_MAX_BRANCH_JUMP = 0.1

_PRISMATIC_MODELS = frozenset(
    {"JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned"}
)


# ------------------------------------------------------------------------------ truth model
@dataclass(frozen=True)
class EnvironmentTruth:
    """The true environment feature, world frame, metres.

    ``kind`` is ``point`` (``point``), ``plane`` (unit ``normal`` and ``offset``: n.x = offset)
    or ``line`` (``point`` and unit ``direction``).
    """

    kind: Environment
    point: FloatArray | None = None
    normal: FloatArray | None = None
    offset: float | None = None
    direction: FloatArray | None = None

    def to_yaml(self) -> dict[str, Any]:
        """The truth-file form of this feature (plain lists and floats)."""
        if self.kind == "point":
            assert self.point is not None
            return {"point": _plain(self.point)}
        if self.kind == "plane":
            assert self.normal is not None and self.offset is not None
            return {"plane": {"normal": _plain(self.normal), "offset": float(self.offset)}}
        assert self.point is not None and self.direction is not None
        return {"line": {"point": _plain(self.point), "direction": _plain(self.direction)}}


@dataclass(frozen=True)
class Touch:
    """Derive the environment feature from the start configuration (see the module docstring)."""

    along: float | None = None
    link_point: FloatArray | None = None
    normal: FloatArray | None = None  # plane environments
    direction: FloatArray | None = None  # line environments


@dataclass(frozen=True)
class Motion:
    """The sensing motion: start values, swept joints (offset ranges) and constraint joints.

    Joint names are model joint names; values in rad (revolute) or m (prismatic).
    """

    start: Mapping[str, float]
    sweep: Mapping[str, tuple[float, float]]
    solve: tuple[str, ...] | None = None
    cycles: float = 1.0


@dataclass(frozen=True)
class Slip:
    """The contact point jumps: at ``at_s`` (s from the log start) the environment point moves
    by ``shift`` (world frame, metres) and the contact continues there."""

    at_s: float
    shift: FloatArray


@dataclass(frozen=True)
class EpisodeTruth:
    """One contact episode of a long log: in contact from ``start_s`` to ``end_s`` (s from the
    log start; the first sample in contact and the first one after it), at ``environment`` (or
    ``touch``), with ``motion``, and an optional ``slip``."""

    start_s: float
    end_s: float
    environment: EnvironmentTruth | None
    touch: Touch | None
    motion: Motion
    slip: Slip | None = None


@dataclass(frozen=True)
class SessionTruth:
    """One simulated log: which contact, its true shape and environment, and the motion.

    A session with ``episodes`` instead describes a long log of several contact episodes with
    approach (``approach_s`` seconds before each), release (as long, after each) and free motion
    between them; its ``environment``, ``touch`` and ``motion`` are then the first episode's.
    """

    name: str
    contact: str | None
    shape: Shape | None
    environment: EnvironmentTruth | None
    touch: Touch | None
    motion: Motion
    extra_joints: Mapping[str, float] = field(default_factory=dict)
    logs: tuple[str, ...] = ()  # file names of the logs made from this session (informative)
    episodes: tuple[EpisodeTruth, ...] | None = None
    approach_s: float = 0.5  # episodes: seconds of approach before and of release after each
    duration_s: float | None = None  # episodes: seconds of the log (default: 1 s after the last)


@dataclass(frozen=True)
class Truth:
    """A truth file: sample rate, start time and the sessions it describes."""

    path: Path | None
    rate_hz: float
    start_time_ns: int
    sessions: tuple[SessionTruth, ...]

    def session(self, name: str | None = None, contact: str | None = None) -> SessionTruth:
        """The session called ``name``, or the one simulating ``contact``, or the only one."""
        chosen = [
            s for s in self.sessions
            if (name is None or s.name == name)
            and (contact is None or s.contact in (contact, None))
        ]
        if len(chosen) == 1:
            return chosen[0]
        listing = ", ".join(f"{s.name} (contact {s.contact or 'default'})" for s in self.sessions)
        if not chosen:
            what = " and ".join(
                w for w in (name and f"session {name!r}", contact and f"contact {contact!r}") if w
            )
            raise GeometryError(self.path, f"no session with {what}; sessions: {listing}")
        raise GeometryError(
            self.path,
            [f"{len(chosen)} sessions match; pick one with ", Setting("session"), " or ",
             Setting("contact"), f"; sessions: {listing}"],
        )


@dataclass(frozen=True)
class SimulationOptions:
    """How many samples, how much noise, approach phase, outliers, seed."""

    samples: int = 1000  # samples in contact (the approach phase adds more)
    noise_deg: float = 0.02  # joint noise std: degrees (revolute), millimetres (prismatic)
    seed: int = 0
    approach_s: float = 0.0  # seconds of approach before the contact phase
    outliers: float = 0.0  # fraction of contact samples with a large jump


@dataclass(frozen=True)
class SimulatedEpisode:
    """Where an episode of a simulated long log lies, in samples of the log.

    ``approach_index``: first sample of its approach; ``start_index``/``stop_index``: its contact
    samples ``[start, stop)``; ``release_index``: first sample after its release.  A slip splits
    the contact at ``slip_index``; ``environments`` are the true features before and after it
    (one without a slip).
    """

    index: int
    approach_index: int
    start_index: int
    stop_index: int
    release_index: int
    slip_index: int | None
    environments: tuple[EnvironmentTruth, ...]


@dataclass(frozen=True)
class SimulatedLog:
    """A simulated joint log and its ground truth.

    ``position`` (n, k) are the logged (noisy) values in rad or m for ``joint_names`` (log names);
    ``clean_position`` the same without noise and outliers.  ``in_contact`` marks the contact
    phase, ``outlier`` the samples with a jump.  ``spec`` is the contact with its TRUE shape and
    ``environment`` the true feature.  ``max_contact_error`` (m) is the largest contact distance
    of the clean contact samples.
    """

    stamps_ns: NDArray[np.int64]
    joint_names: tuple[str, ...]
    position: FloatArray
    clean_position: FloatArray
    in_contact: NDArray[np.bool_]
    outlier: NDArray[np.bool_]
    spec: ContactSpec
    environment: EnvironmentTruth
    session: str
    max_contact_error: float
    episodes: tuple[SimulatedEpisode, ...] = ()

    def model_values(self, robot: RobotModel, joint_map: Mapping[str, str], *,
                     clean: bool = False) -> FloatArray:
        """(n, len(robot.joint_names)) values of the model joints (for kinematics in tests)."""
        source = self.clean_position if clean else self.position
        reverse = {model: logged for logged, model in joint_map.items()}
        columns = [self.joint_names.index(reverse.get(j, j)) for j in robot.joint_names]
        return source[:, columns]


def _plain(vector: FloatArray) -> list[float]:
    return [float(x) for x in vector]


# ------------------------------------------------------------------------- truth file parsing
_TOP_KEYS = ("lcest", "rate_hz", "start_time", "package_dirs", "sessions")
_SESSION_KEYS = ("name", "contact", "shape", "environment", "motion", "extra_joints", "logs",
                 "episodes", "approach", "duration")
_EPISODE_KEYS = ("start", "end", "environment", "motion", "slip")
_SLIP_KEYS = ("at", "shift")
_MOTION_KEYS = ("start", "sweep", "solve", "cycles")
_ENV_KEYS = ("point", "plane", "line", "touch")
_TOUCH_KEYS = ("along", "link_point", "normal", "direction")
# shapes are written with the geometry file's keys (`lcest.geometry.SHAPE_KEYS`)


class _Parser:
    """Validation helpers that name the truth file and the key path in every error."""

    def __init__(self, path: Path | None) -> None:
        self.path = path

    def fail(self, key: str, problem: str) -> GeometryError:
        return GeometryError(self.path, f"{key}: {problem}" if key else problem)

    def mapping(self, value: object, key: str, allowed: Sequence[str],
                required: Sequence[str] = ()) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise self.fail(key, f"expected a mapping, got {_kind(value)}")
        for name in value:
            if name not in allowed:
                where = f"{key}.{name}" if key else str(name)
                close = difflib.get_close_matches(str(name), list(allowed), n=1)
                hint = f" (did you mean {close[0]}?)" if close else ""
                raise self.fail(where, f"unknown key{hint}; expected one of {', '.join(allowed)}")
        for name in required:
            if name not in value:
                raise self.fail(key or "top level", f"missing required key {name!r}")
        return value

    def number(self, value: object, key: str, *, positive: bool = False,
               non_negative: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(key, f"expected a number, got {_kind(value)}")
        number = float(value)
        if not math.isfinite(number):
            raise self.fail(key, "must be finite")
        if positive and number <= 0:
            raise self.fail(key, f"must be positive, got {number:g}")
        if non_negative and number < 0:
            raise self.fail(key, f"must not be negative, got {number:g}")
        return number

    def vector(self, value: object, key: str, *, direction: bool = False) -> FloatArray:
        if not isinstance(value, list) or len(value) != 3:
            raise self.fail(key, f"expected a list of 3 numbers, got {_kind(value)}")
        vector = np.array([self.number(v, f"{key}[{i}]") for i, v in enumerate(value)])
        if direction:
            norm = float(np.linalg.norm(vector))
            if norm < 1e-12:
                raise self.fail(key, "direction has zero length")
            vector = vector / norm
        return vector

    def shape(self, value: object, key: str, base_dir: Path,
              package_dirs: Sequence[Path] = ()) -> Shape:
        """A shape, validated as in a geometry file (`lcest.geometry.parse_shape`)."""
        from lcest.geometry import parse_shape

        return parse_shape(self.path, value, key, base_dir, package_dirs)


def _kind(value: object) -> str:
    if value is None:
        return "nothing"
    if isinstance(value, dict):
        return "a mapping"
    if isinstance(value, list):
        return f"a list of {len(value)}"
    return f"{type(value).__name__} {value!r}"


def load_truth(path: str | os.PathLike[str], package_dirs: Sequence[Path] = ()) -> Truth:
    """Read and validate a truth file (`GeometryError` naming the file and key on any problem).

    ``package_dirs`` (the geometry file's) resolve ``package://`` mesh files after the truth
    file's own ``package_dirs:``.
    """
    from lcest.geometry import load_yaml_file

    data = load_yaml_file(Path(path), "truth")
    return truth_from_dict(data, Path(path), package_dirs=package_dirs)


def truth_from_dict(data: Mapping[str, Any], path: Path | None = None, *,
                    package_dirs: Sequence[Path] = ()) -> Truth:
    """Validate the parsed YAML of a truth file (also used by scripts that build truths in code).

    Joint names are checked against the robot later, in `simulate`, where the model is known.
    Shapes are validated as in a geometry file (`lcest.geometry.parse_shape`).
    """
    from lcest.geometry import parse_package_dirs

    parser = _Parser(path)
    top = parser.mapping(dict(data), "", _TOP_KEYS, ("lcest", "sessions"))
    if top["lcest"] != 1:
        raise parser.fail("lcest", f"unsupported truth file version {top['lcest']!r}; expected 1")
    rate = parser.number(top.get("rate_hz", DEFAULT_RATE_HZ), "rate_hz", positive=True)
    start = parser.number(top.get("start_time", DEFAULT_START_TIME_S), "start_time",
                          non_negative=True)
    sessions_value = top["sessions"]
    if not isinstance(sessions_value, list) or not sessions_value:
        raise parser.fail("sessions", f"expected a non-empty list, got {_kind(sessions_value)}")
    base_dir = path.parent if path is not None else Path()
    dirs = [*parse_package_dirs(path, top.get("package_dirs"), base_dir), *package_dirs]
    sessions = tuple(
        _parse_session(parser, value, f"sessions[{i}]", i, base_dir, dirs)
        for i, value in enumerate(sessions_value)
    )
    names = [s.name for s in sessions]
    duplicate = next((n for n in names if names.count(n) > 1), None)
    if duplicate is not None:
        raise parser.fail("sessions", f"session name {duplicate!r} is used twice")
    return Truth(path, rate, round(start * 1e9), sessions)


def _parse_session(parser: _Parser, value: object, key: str, index: int,
                   base_dir: Path, package_dirs: Sequence[Path] = ()) -> SessionTruth:
    if isinstance(value, dict) and "episodes" in value:
        return _parse_episode_session(parser, value, key, index, base_dir, package_dirs)
    for episode_key in ("approach", "duration"):
        if isinstance(value, dict) and episode_key in value:
            raise parser.fail(f"{key}.{episode_key}", "only for a session with episodes:")
    body = parser.mapping(value, key, _SESSION_KEYS, ("environment", "motion"))
    session = _parse_session_common(parser, body, key, index, base_dir, package_dirs)
    environment, touch = _parse_environment(parser, body["environment"], f"{key}.environment")
    motion = _parse_motion(parser, body["motion"], f"{key}.motion")
    return dataclasses.replace(session, environment=environment, touch=touch, motion=motion)


def _parse_episode_session(parser: _Parser, value: dict[str, Any], key: str, index: int,
                           base_dir: Path, package_dirs: Sequence[Path] = ()) -> SessionTruth:
    """A session of several episodes (see the module docstring, "Long logs")."""
    for single in ("environment", "motion"):
        if single in value:
            raise parser.fail(f"{key}.{single}", "a session with episodes: gives environment and "
                              "motion per episode")
    allowed = tuple(k for k in _SESSION_KEYS if k not in ("environment", "motion"))
    body = parser.mapping(value, key, allowed)
    episodes_value = body["episodes"]
    if not isinstance(episodes_value, list) or not episodes_value:
        raise parser.fail(f"{key}.episodes", f"expected a non-empty list, got "
                          f"{_kind(episodes_value)}")
    approach = parser.number(body.get("approach", 0.5), f"{key}.approach", non_negative=True)
    duration = (parser.number(body["duration"], f"{key}.duration", positive=True)
                if "duration" in body else None)
    episodes = tuple(_parse_episode(parser, item, f"{key}.episodes[{j}]")
                     for j, item in enumerate(episodes_value))
    previous_end = 0.0
    for j, episode in enumerate(episodes):
        where = f"{key}.episodes[{j}]"
        earliest = previous_end + (approach if j else 0.0) + approach
        if episode.start_s < earliest - 1e-9:
            raise parser.fail(f"{where}.start", f"{episode.start_s:g} s leaves no room for the "
                              f"{approach:g} s approach" + (" after the previous release"
                                                            if j else " after the log start")
                              + f"; start at {earliest:g} s or later")
        previous_end = episode.end_s
    if duration is not None and duration < previous_end + approach - 1e-9:
        raise parser.fail(f"{key}.duration", f"{duration:g} s ends before the last release "
                          f"({previous_end + approach:g} s)")
    first = episodes[0]
    session = _parse_session_common(parser, body, key, index, base_dir, package_dirs)
    return dataclasses.replace(session, environment=first.environment, touch=first.touch,
                               motion=first.motion, episodes=episodes, approach_s=approach,
                               duration_s=duration)


def _parse_session_common(parser: _Parser, body: dict[str, Any], key: str, index: int,
                          base_dir: Path, package_dirs: Sequence[Path] = ()) -> SessionTruth:
    """A session's name, contact, shape, extra joints and logs (its environment, touch and
    motion are filled in by the caller)."""
    name = body.get("name", f"session{index + 1}")
    if not isinstance(name, str) or not name:
        raise parser.fail(f"{key}.name", f"expected a non-empty string, got {_kind(name)}")
    contact = body.get("contact")
    if contact is not None and not isinstance(contact, str):
        raise parser.fail(f"{key}.contact", f"expected a contact name, got {_kind(contact)}")
    shape = (parser.shape(body["shape"], f"{key}.shape", base_dir, package_dirs)
             if "shape" in body else None)
    extra = _joint_values(parser, body.get("extra_joints", {}), f"{key}.extra_joints")
    logs = body.get("logs", [])
    if not isinstance(logs, list) or not all(isinstance(n, str) for n in logs):
        raise parser.fail(f"{key}.logs", f"expected a list of file names, got {_kind(logs)}")
    return SessionTruth(name, contact, shape, None, None, Motion({}, {}), extra, tuple(logs))


def _parse_episode(parser: _Parser, value: object, key: str) -> EpisodeTruth:
    body = parser.mapping(value, key, _EPISODE_KEYS, ("start", "end", "environment", "motion"))
    start = parser.number(body["start"], f"{key}.start", non_negative=True)
    end = parser.number(body["end"], f"{key}.end", positive=True)
    if end <= start:
        raise parser.fail(f"{key}.end", f"must be after start ({start:g} s), got {end:g} s")
    environment, touch = _parse_environment(parser, body["environment"], f"{key}.environment")
    motion = _parse_motion(parser, body["motion"], f"{key}.motion")
    slip = None
    if "slip" in body:
        slip_body = parser.mapping(body["slip"], f"{key}.slip", _SLIP_KEYS, _SLIP_KEYS)
        at = parser.number(slip_body["at"], f"{key}.slip.at")
        if not start < at < end:
            raise parser.fail(f"{key}.slip.at", f"must lie inside the episode ({start:g} to "
                              f"{end:g} s), got {at:g} s")
        slip = Slip(at, parser.vector(slip_body["shift"], f"{key}.slip.shift"))
    return EpisodeTruth(start, end, environment, touch, motion, slip)


def _parse_environment(parser: _Parser, value: object,
                       key: str) -> tuple[EnvironmentTruth | None, Touch | None]:
    body = parser.mapping(value, key, _ENV_KEYS)
    if len(body) != 1:
        raise parser.fail(key, "give exactly one of point, plane, line or touch")
    (kind, spec), = body.items()
    where = f"{key}.{kind}"
    if kind == "point":
        return EnvironmentTruth("point", point=parser.vector(spec, where)), None
    if kind == "plane":
        plane = parser.mapping(spec, where, ("normal", "offset"), ("normal", "offset"))
        return EnvironmentTruth(
            "plane",
            normal=parser.vector(plane["normal"], f"{where}.normal", direction=True),
            offset=parser.number(plane["offset"], f"{where}.offset"),
        ), None
    if kind == "line":
        line = parser.mapping(spec, where, ("point", "direction"), ("point", "direction"))
        return EnvironmentTruth(
            "line",
            point=parser.vector(line["point"], f"{where}.point"),
            direction=parser.vector(line["direction"], f"{where}.direction", direction=True),
        ), None
    touch = parser.mapping(spec if spec is not None else {}, where, _TOUCH_KEYS)
    if "along" in touch and "link_point" in touch:
        raise parser.fail(where, "give along or link_point, not both")
    return None, Touch(
        along=parser.number(touch["along"], f"{where}.along") if "along" in touch else None,
        link_point=(parser.vector(touch["link_point"], f"{where}.link_point")
                    if "link_point" in touch else None),
        normal=(parser.vector(touch["normal"], f"{where}.normal", direction=True)
                if "normal" in touch else None),
        direction=(parser.vector(touch["direction"], f"{where}.direction", direction=True)
                   if "direction" in touch else None),
    )


def _joint_values(parser: _Parser, value: object, key: str) -> dict[str, float]:
    if not isinstance(value, dict):
        raise parser.fail(key, f"expected a mapping joint -> value, got {_kind(value)}")
    return {str(name): parser.number(v, f"{key}.{name}") for name, v in value.items()}


def _parse_motion(parser: _Parser, value: object, key: str) -> Motion:
    body = parser.mapping(value, key, _MOTION_KEYS, ("start", "sweep"))
    start = _joint_values(parser, body["start"], f"{key}.start")
    sweep_value = body["sweep"]
    if not isinstance(sweep_value, dict) or not sweep_value:
        raise parser.fail(f"{key}.sweep", "expected a mapping joint -> [low, high] offsets")
    sweep: dict[str, tuple[float, float]] = {}
    for name, limits in sweep_value.items():
        where = f"{key}.sweep.{name}"
        if not isinstance(limits, list) or len(limits) != 2:
            raise parser.fail(where, f"expected [low, high] offsets, got {_kind(limits)}")
        low, high = (parser.number(v, f"{where}[{i}]") for i, v in enumerate(limits))
        if not low <= 0.0 <= high or low == high:
            raise parser.fail(where, f"offsets from the start value need low <= 0 <= high and "
                              f"low < high, got [{low:g}, {high:g}]")
        sweep[str(name)] = (low, high)
    solve = None
    if "solve" in body:
        solve_value = body["solve"]
        if (not isinstance(solve_value, list) or not solve_value
                or not all(isinstance(j, str) for j in solve_value)):
            raise parser.fail(f"{key}.solve", f"expected a list of joint names, got "
                              f"{_kind(solve_value)}")
        solve = tuple(solve_value)
    cycles = parser.number(body.get("cycles", 1.0), f"{key}.cycles", positive=True)
    return Motion(start, sweep, solve, cycles)


# ------------------------------------------------------------------------ contact residuals
def _transform(rotations: FloatArray, translations: FloatArray, point: FloatArray) -> FloatArray:
    return rotations @ point + translations


def contact_residuals(shape: Shape, environment: EnvironmentTruth, rotations: FloatArray,
                      translations: FloatArray) -> FloatArray:
    """A smooth residual (m, c) per sample whose zero set is the contact, world frame, metres.

    Vector residuals (edge or point against a point or line) are the perpendicular vector from the
    environment feature to the robot shape, whose length is the distance: unlike the distance it
    is smooth at the contact, which Gauss-Newton needs.  Scalar residuals are signed distances.
    """
    env = environment
    R, t = rotations, translations
    if isinstance(shape, Edge):
        A = _transform(R, t, shape.point)
        U = R @ shape.direction
        if env.kind == "point":
            assert env.point is not None
            w = env.point - A
            return w - U * np.einsum("ij,ij->i", U, w)[:, None]
        if env.kind == "line":
            assert env.point is not None and env.direction is not None
            normal = np.cross(U, env.direction)
            norm = np.linalg.norm(normal, axis=1)
            if np.any(norm < 1e-9):
                raise SolverError(None, "the edge is parallel to the environment line: their "
                                  "contact is not a point; choose a line across the edge")
            return (np.einsum("ij,ij->i", env.point - A, normal) / norm)[:, None]
    elif isinstance(shape, Face):
        X = _transform(R, t, shape.point)
        N = R @ shape.normal
        if env.kind == "point":
            assert env.point is not None
            return np.einsum("ij,ij->i", N, env.point - X)[:, None]
    elif isinstance(shape, Point):
        X = _transform(R, t, shape.point)
        return _point_residual(X, env, radius=0.0, vector=True)
    elif isinstance(shape, Sphere):
        C = _transform(R, t, shape.center)
        return _point_residual(C, env, radius=shape.radius, vector=False)
    elif isinstance(shape, Capsule):
        a = _transform(R, t, shape.point)
        U = R @ shape.direction
        if env.kind == "point":
            assert env.point is not None
            along = np.clip(np.einsum("ij,ij->i", env.point - a, U), 0.0, shape.length)
            nearest = a + U * along[:, None]
            return (np.linalg.norm(env.point - nearest, axis=1) - shape.radius)[:, None]
        if env.kind == "plane":
            assert env.normal is not None and env.offset is not None
            b = a + shape.length * U
            lowest = np.minimum(a @ env.normal, b @ env.normal)
            return (lowest - env.offset - shape.radius)[:, None]
    elif isinstance(shape, (Box, Mesh)):
        return _generic_residual(shape, env, R, t)
    raise SolverError(None, f"simulate does not support a {shape.type} against an environment "
                      f"{env.kind}: their contact is not a single point or is not generic; "
                      "supported: edge-point, edge-line, face-point, point-point/plane/line, "
                      "sphere-point/plane/line, capsule-point/plane, box and mesh via "
                      "lcest.solve.signed_distances")


def _point_residual(X: FloatArray, env: EnvironmentTruth, *, radius: float,
                    vector: bool) -> FloatArray:
    """Residual of a robot point (radius 0) or sphere centre against a point, plane or line."""
    if env.kind == "plane":
        assert env.normal is not None and env.offset is not None
        return (X @ env.normal - env.offset - radius)[:, None]
    assert env.point is not None
    w = X - env.point
    if env.kind == "line":
        assert env.direction is not None
        w = w - env.direction * (w @ env.direction)[:, None]
    if vector:
        return w
    return (np.linalg.norm(w, axis=1) - radius)[:, None]


def _environment_params(env: EnvironmentTruth) -> Any:
    """The environment in the form `lcest.solve.signed_distances` takes."""
    if env.kind == "point":
        return env.point
    if env.kind == "plane":
        return (env.normal, env.offset)
    return (env.point, env.direction)


def _generic_residual(shape: Shape, env: EnvironmentTruth, rotations: FloatArray,
                      translations: FloatArray) -> FloatArray:
    from lcest.solve import signed_distances

    spec = ContactSpec(name="simulated", link="link", shape=shape, environment=env.kind)
    distances = signed_distances(spec, rotations, translations, _environment_params(env))
    return np.asarray(distances, dtype=np.float64).reshape(-1, 1)


# --------------------------------------------------------------------------- the constraint
class ContactConstraint:
    """The contact residual as a function of joint values, and Gauss-Newton on some joints.

    ``values`` arrays are (m, len(robot.joint_names)) in rad or m; ``solve`` indexes the columns
    the constraint may change.
    """

    def __init__(self, robot: RobotModel, link: str, shape: Shape,
                 environment: EnvironmentTruth, solve: Sequence[int]) -> None:
        self.robot = robot
        self.link = link
        self.shape = shape
        self.environment = environment
        self.solve = np.asarray(solve, dtype=np.intp)

    def poses(self, values: FloatArray) -> tuple[FloatArray, FloatArray]:
        """World rotations (m, 3, 3) and translations (m, 3) of the contact link."""
        return self.robot.frame_poses(self.link, self.robot.q_from_joint_values(values))

    def residual(self, values: FloatArray) -> FloatArray:
        """(m, c) contact residuals, metres."""
        return contact_residuals(self.shape, self.environment, *self.poses(values))

    def distance(self, values: FloatArray) -> FloatArray:
        """(m,) size of the contact residual (the contact distance, m)."""
        return np.linalg.norm(self.residual(values), axis=1)

    def jacobian(self, values: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Residuals (m, c) and their forward-difference Jacobian (m, c, k) in the solve joints."""
        m, k = values.shape[0], self.solve.size
        stacked = np.repeat(values[None], k + 1, axis=0)  # (k + 1, m, nj)
        for j, column in enumerate(self.solve):
            stacked[j + 1, :, column] += _FD_STEP
        residuals = self.residual(stacked.reshape((k + 1) * m, -1)).reshape(k + 1, m, -1)
        jac = (residuals[1:] - residuals[0]) / _FD_STEP  # (k, m, c)
        return residuals[0], np.transpose(jac, (1, 2, 0))

    def project(self, values: FloatArray, tolerance: float = CONTACT_TOLERANCE * 1e-2
                ) -> tuple[FloatArray, FloatArray]:
        """Move ``values`` onto the contact along the solve joints (minimum-norm Gauss-Newton).

        Returns the new values and each sample's remaining contact distance (m).
        """
        values = np.array(values, dtype=np.float64)
        active = np.arange(values.shape[0])
        remaining = np.full(values.shape[0], np.inf)
        for _ in range(_MAX_ITERATIONS):
            residual, jac = self.jacobian(values[active])
            norm = np.linalg.norm(residual, axis=1)
            remaining[active] = norm
            moving = norm > tolerance
            if not moving.any():
                break
            active, residual, jac = active[moving], residual[moving], jac[moving]
            # rcond drops directions the solve joints cannot move (edge residuals are rank 2).
            step = -(np.linalg.pinv(jac, rcond=1e-9) @ residual[:, :, None])[:, :, 0]
            largest = np.abs(step).max(axis=1, keepdims=True)
            step *= np.minimum(1.0, _MAX_STEP / np.maximum(largest, 1e-300))
            values[active[:, None], self.solve[None, :]] += step
        else:
            remaining[active] = np.linalg.norm(self.residual(values[active]), axis=1)
        return values, remaining


# ------------------------------------------------------------------------------ simulation
@dataclass(frozen=True)
class _Plan:
    """A session resolved against the robot: columns, the true contact, the constraint."""

    robot: RobotModel
    spec: ContactSpec
    environment: EnvironmentTruth
    start: FloatArray  # (nj,) model joint values at the start of the contact phase
    sweep: dict[int, tuple[float, float]]  # column -> offsets
    solve: tuple[int, ...]
    cycles: float
    constraint: ContactConstraint


def simulate(
    geometry: Geometry,
    truth: Truth,
    options: SimulationOptions | None = None,
    *,
    session: str | None = None,
    contact: str | None = None,
) -> SimulatedLog:
    """Simulate one session of ``truth`` for ``geometry`` (see the module docstring).

    ``session`` / ``contact`` pick the session (by name, or by the contact it simulates); with
    neither the truth must hold one session.  Raises `GeometryError` for truth files that do not
    fit the geometry, `SolverError` when the motion cannot keep the contact.
    """
    options = options or SimulationOptions()
    _check_options(truth.path, options)
    chosen = truth.session(session, contact)
    if chosen.contact is None and contact is not None:
        chosen = dataclasses.replace(chosen, contact=contact)
    if chosen.episodes is not None:
        return _simulate_episodes(geometry, truth, chosen, options)
    plan = _plan(geometry, truth, chosen)
    clean_contact, max_error = _contact_phase(plan, options.samples, truth.path, chosen.name)
    approach = _approach_phase(plan, round(options.approach_s * truth.rate_hz), truth.path)
    clean = np.concatenate([approach, clean_contact])
    _warn_limits(plan.robot, clean, chosen.name)
    n_approach = approach.shape[0]
    in_contact = np.zeros(clean.shape[0], dtype=bool)
    in_contact[n_approach:] = True

    log.info("simulated %s: %d samples (%d approach), contact error %.2g m", chosen.name,
             clean.shape[0], n_approach, max_error)
    return _noisy_log(geometry, truth, chosen, plan, clean, in_contact, options, max_error)


def _noisy_log(geometry: Geometry, truth: Truth, session: SessionTruth, plan: _Plan,
               clean: FloatArray, in_contact: NDArray[np.bool_], options: SimulationOptions,
               max_error: float, episodes: tuple[SimulatedEpisode, ...] = ()) -> SimulatedLog:
    """The `SimulatedLog` of clean joint values: noise and outliers added, log columns, stamps."""
    noisy, outlier = _add_noise(plan, clean, in_contact, options)
    names, columns_noisy, columns_clean = _log_columns(geometry, session, noisy, clean)
    period_ns = round(1e9 / truth.rate_hz)
    stamps = truth.start_time_ns + period_ns * np.arange(clean.shape[0], dtype=np.int64)
    return SimulatedLog(
        stamps_ns=stamps,
        joint_names=names,
        position=columns_noisy,
        clean_position=columns_clean,
        in_contact=in_contact,
        outlier=outlier,
        spec=plan.spec,
        environment=plan.environment,
        session=session.name,
        max_contact_error=max_error,
        episodes=episodes,
    )


def _add_noise(plan: _Plan, clean: FloatArray, in_contact: NDArray[np.bool_],
               options: SimulationOptions) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Joint noise on every sample and outlier jumps on a fraction of the contact samples."""
    rng = np.random.default_rng(options.seed)
    scale = _noise_scale(plan.robot)
    noisy = clean + rng.normal(size=clean.shape) * (options.noise_deg * scale)
    outlier = np.zeros(clean.shape[0], dtype=bool)
    contact_samples = np.flatnonzero(in_contact)
    n_outliers = round(options.outliers * len(contact_samples))
    if n_outliers:
        picked = contact_samples[rng.choice(len(contact_samples), size=n_outliers,
                                            replace=False)]
        outlier[picked] = True
        moving = [plan.robot.joint_names.index(j) for j in plan.robot.joints_moving(plan.spec.link)]
        jumps = rng.normal(size=(n_outliers, len(moving))) * (OUTLIER_JUMP_DEG * scale[moving])
        noisy[picked[:, None], np.asarray(moving)[None, :]] += jumps
    return noisy, outlier


def _noise_scale(robot: RobotModel) -> FloatArray:
    """Per model joint: radians per degree (revolute) or metres per millimetre (prismatic)."""
    return np.array([1e-3 if _is_prismatic(robot, name) else math.pi / 180.0
                     for name in robot.joint_names])


def free_motion(
    geometry: Geometry,
    waypoints: Sequence[Mapping[str, float]],
    samples_per_leg: int,
    *,
    rate_hz: float = DEFAULT_RATE_HZ,
    noise_deg: float = 0.02,
    seed: int = 0,
) -> JointLog:
    """A log of free motion only (no contact): smoothstep legs between consecutive
    ``waypoints`` (joint name -> value, rad or m; joints not listed are 0), ``samples_per_leg``
    samples each, with the joint noise of `simulate`.  For checks that nothing is found in it."""
    from lcest.jointlog import JointLog, LogSource

    robot = geometry.require_robot()
    joint_map = dict(geometry.joint_names)
    columns = {name: i for i, name in enumerate(robot.joint_names)}
    stops = []
    for k, waypoint in enumerate(waypoints):
        values = np.zeros(len(robot.joint_names))
        for name, value in waypoint.items():
            values[columns[_model_joint(robot, joint_map, name, f"waypoints[{k}].{name}",
                                        None)]] = value
        stops.append(values)
    if len(stops) < 2 or samples_per_leg < 1:
        raise GeometryError(None, "free motion needs at least 2 waypoints and 1 sample per leg")
    legs = [np.concatenate([stops[k][None], smooth_path(stops[k], stops[k + 1],
                                                        samples_per_leg - 1)])
            for k in range(len(stops) - 1)]
    clean = np.concatenate([*legs, stops[-1][None]])
    rng = np.random.default_rng(seed)
    noisy = clean + rng.normal(size=clean.shape) * (noise_deg * _noise_scale(robot))
    reverse = {model: logged for logged, model in joint_map.items()}
    stamps = DEFAULT_START_TIME_NS + round(1e9 / rate_hz) * np.arange(len(clean), dtype=np.int64)
    return JointLog(stamps, tuple(reverse.get(j, j) for j in robot.joint_names), noisy, None,
                    None, LogSource(path="free-motion", format="simulated"))


def _check_options(path: Path | None, options: SimulationOptions) -> None:
    if options.samples < 2:
        raise GeometryError(path, [Setting("samples"), f" must be at least 2, got {options.samples}"])
    if not (math.isfinite(options.noise_deg) and options.noise_deg >= 0):
        raise GeometryError(path, [Setting("noise_deg"), f" must be >= 0, got {options.noise_deg}"])
    if not (math.isfinite(options.approach_s) and options.approach_s >= 0):
        raise GeometryError(path, [Setting("approach_s"),
                                   f" must be >= 0 seconds, got {options.approach_s}"])
    if not 0 <= options.outliers < 1:
        raise GeometryError(path, [Setting("outliers"), " must be a fraction in [0, 1), got "
                                   f"{options.outliers}"])


def _is_prismatic(robot: RobotModel, name: str) -> bool:
    model = robot.model
    return str(model.joints[model.getJointId(name)].shortname()) in _PRISMATIC_MODELS


def _model_joint(robot: RobotModel, joint_map: Mapping[str, str], name: str, key: str,
                 path: Path | None) -> str:
    model_name = joint_map.get(name, name)
    if model_name not in robot.joint_names:
        raise GeometryError(path, f"{key}: {name!r} is not a joint of robot {robot.name}; its "
                            f"joints are {', '.join(robot.joint_names)}")
    return model_name


def _plan(geometry: Geometry, truth: Truth, session: SessionTruth) -> _Plan:
    robot = geometry.require_robot()
    path = truth.path
    index = next(i for i, s in enumerate(truth.sessions) if s.name == session.name)
    key = f"sessions[{index}]"
    try:
        spec = geometry.contact(session.contact) if session.contact else None
    except GeometryError as exc:
        raise GeometryError(path, f"{key}.contact: {exc.message}") from None
    if spec is None:
        if len(geometry.contacts) != 1:
            names = ", ".join(c.name for c in geometry.contacts)
            raise GeometryError(path, f"{key}: the geometry has several contacts ({names}); "
                                "name one with contact:")
        spec = geometry.contacts[0]
    if session.shape is not None:
        spec = dataclasses.replace(spec, shape=session.shape)
    joint_map = dict(geometry.joint_names)
    columns = {name: i for i, name in enumerate(robot.joint_names)}

    start = np.zeros(len(robot.joint_names))
    for name, value in session.motion.start.items():
        model_name = _model_joint(robot, joint_map, name, f"{key}.motion.start.{name}", path)
        start[columns[model_name]] = value
    moving = robot.joints_moving(spec.link)
    sweep: dict[int, tuple[float, float]] = {}
    for name, limits in session.motion.sweep.items():
        model_name = _model_joint(robot, joint_map, name, f"{key}.motion.sweep.{name}", path)
        if model_name not in moving:
            raise GeometryError(path, f"{key}.motion.sweep.{name}: does not move {spec.link} "
                                f"(joints that do: {', '.join(moving)})")
        sweep[columns[model_name]] = limits
    if session.motion.solve is not None:
        solve_names = [
            _model_joint(robot, joint_map, name, f"{key}.motion.solve", path)
            for name in session.motion.solve
        ]
    else:
        solve_names = [j for j in moving if columns[j] not in sweep]
    bad = [j for j in solve_names if j not in moving or columns[j] in sweep]
    if bad:
        raise GeometryError(path, f"{key}.motion.solve: {', '.join(bad)} cannot keep the "
                            f"contact: a solve joint must move {spec.link} and not be swept")
    if not solve_names:
        raise GeometryError(path, f"{key}.motion: no joint is left to keep the contact (all "
                            f"joints moving {spec.link} are swept); sweep fewer joints")
    solve = tuple(columns[j] for j in solve_names)

    if session.environment is not None:
        environment = session.environment
        if environment.kind != spec.environment:
            raise GeometryError(path, f"{key}.environment: a {environment.kind}, but contact "
                                f"{spec.name} is against a {spec.environment} in the geometry "
                                "file")
    else:
        assert session.touch is not None
        environment = _touch_environment(robot, spec, session.touch, start, path,
                                         f"{key}.environment.touch")
    constraint = ContactConstraint(robot, spec.link, spec.shape, environment, solve)
    if session.environment is not None:
        projected, remaining = constraint.project(start[None])
        if remaining[0] > CONTACT_TOLERANCE:
            raise GeometryError(
                path, f"{key}.motion.start: the start configuration cannot be moved onto the "
                f"contact with joints {', '.join(solve_names)} (still {remaining[0]:.3g} m "
                "away); start nearer the contact or use environment: {touch: ...}")
        start = projected[0]
    return _Plan(robot, spec, environment, start, sweep, solve, session.motion.cycles,
                 constraint)


def _touch_environment(robot: RobotModel, spec: ContactSpec, touch: Touch, start: FloatArray,
                       path: Path | None, key: str) -> EnvironmentTruth:
    """The environment feature touching the robot shape at the start configuration."""
    shape = spec.shape
    if touch.along is not None and not isinstance(shape, Edge):
        raise GeometryError(path, f"{key}.along: only for edges; use link_point for a "
                            f"{shape.type}")
    if spec.environment == "plane" and touch.normal is None:
        raise GeometryError(path, f"{key}: a plane environment needs normal: [..]")
    if spec.environment == "line" and touch.direction is None:
        raise GeometryError(path, f"{key}: a line environment needs direction: [..]")
    R, t = robot.frame_poses(spec.link, robot.q_from_joint_values(start[None]))
    if spec.environment == "plane":
        assert touch.normal is not None
        # Signed distance to n.x = h is linear in h with slope -1: its value at h = 0 is h.
        trial = EnvironmentTruth("plane", normal=touch.normal, offset=0.0)
        offset = float(contact_residuals(shape, trial, R, t)[0, 0])
        return EnvironmentTruth("plane", normal=touch.normal, offset=offset)
    link_point = _touch_link_point(shape, touch, path, key)
    world = R[0] @ link_point + t[0]
    if spec.environment == "line":
        return EnvironmentTruth("line", point=world, direction=touch.direction)
    return EnvironmentTruth("point", point=world)


def _touch_link_point(shape: Shape, touch: Touch, path: Path | None, key: str) -> FloatArray:
    """The robot-side touching point in the link frame, on the shape's surface."""
    given = touch.link_point
    if isinstance(shape, Edge):
        if touch.along is not None:
            return shape.point + touch.along * shape.direction
        if given is None:
            return shape.point
        return shape.point + shape.direction * float(shape.direction @ (given - shape.point))
    if isinstance(shape, Face):
        if given is None:
            return shape.point
        return given - shape.normal * float(shape.normal @ (given - shape.point))
    if isinstance(shape, Point):
        if given is not None:
            raise GeometryError(path, f"{key}.link_point: a point shape touches at its point")
        return shape.point
    if given is None:
        raise GeometryError(path, f"{key}: a {shape.type} needs link_point: [..] to say where "
                            "on its surface it touches")
    if isinstance(shape, Sphere):
        return shape.center + shape.radius * _unit_or_fail(given - shape.center, path, key)
    if isinstance(shape, Capsule):
        along = float(np.clip(shape.direction @ (given - shape.point), 0.0, shape.length))
        axis_point = shape.point + along * shape.direction
        return axis_point + shape.radius * _unit_or_fail(given - axis_point, path, key)
    if isinstance(shape, Box):
        local = shape.rotation.T @ (given - shape.translation)
        half = shape.size / 2.0
        clamped = np.clip(local, -half, half)
        # Push the clamped point onto the nearest face (it may lie inside the box).
        axis = int(np.argmin(half - np.abs(clamped)))
        clamped[axis] = math.copysign(half[axis], clamped[axis] if clamped[axis] else 1.0)
        return shape.rotation @ clamped + shape.translation
    raise GeometryError(path, f"{key}: touch is not available for a mesh; give the environment "
                        "point explicitly")


def _unit_or_fail(vector: FloatArray, path: Path | None, key: str) -> FloatArray:
    if float(np.linalg.norm(vector)) < 1e-9:
        raise GeometryError(path, f"{key}.link_point: lies on the shape's centre or axis; it must "
                            "say in which direction the surface point is")
    return unit(vector)


def sweep_offsets(plan_sweep: Mapping[int, tuple[float, float]], cycles: float,
                  tau: FloatArray) -> FloatArray:
    """(m, len(sweep)) offsets of the swept joints at normalised times ``tau`` in [0, 1]."""
    out = np.empty((tau.size, len(plan_sweep)))
    for k, (low, high) in enumerate(plan_sweep.values()):
        s = np.sin(2.0 * math.pi * cycles * (1.0 + 0.5 * k) * tau)
        out[:, k] = np.where(s >= 0.0, high * s, -low * s)
    return out


def _contact_phase(plan: _Plan, samples: int, path: Path | None,
                   session: str) -> tuple[FloatArray, float]:
    """Clean joint values (samples, nj) of the contact phase and their largest contact error."""
    constraint = plan.constraint
    sweep_columns = np.array(list(plan.sweep), dtype=np.intp)
    solve = np.array(plan.solve, dtype=np.intp)

    def configurations(tau: FloatArray) -> FloatArray:
        values = np.repeat(plan.start[None], tau.size, axis=0)
        values[:, sweep_columns] += sweep_offsets(plan.sweep, plan.cycles, tau)
        return values

    # Continuation needs small steps to stay on one branch, however few samples are asked for.
    knots_tau = np.linspace(0.0, 1.0, min(max(samples, MIN_KNOTS), MAX_KNOTS))
    knots = configurations(knots_tau)
    previous = [plan.start[solve], plan.start[solve]]
    for i in tracked(range(knots_tau.size), knots_tau.size, "solving the contact"):
        # Linear extrapolation from the last two solutions keeps Newton on the same branch.
        knots[i, solve] = 2.0 * previous[-1] - previous[-2]
        solved, remaining = constraint.project(knots[i:i + 1])
        if remaining[0] > CONTACT_TOLERANCE:
            raise SolverError(
                path, f"session {session}: the contact cannot be kept at {100 * knots_tau[i]:.1f} "
                f"% of the sweep (still {remaining[0]:.3g} m away): the sweep leaves the reach of "
                "the solve joints; reduce the sweep range or solve more joints")
        jump = float(np.abs(solved[0, solve] - knots[i, solve]).max())
        if jump > _MAX_BRANCH_JUMP:
            raise SolverError(
                path, f"session {session}: at {100 * knots_tau[i]:.1f} % of the sweep the "
                f"contact solution jumps by {jump:.2f} rad from the continued one (a singular "
                "pose or another solution branch); reduce the sweep range or change the start")
        knots[i] = solved[0]
        previous = [previous[-1], solved[0, solve]]
    if knots_tau.size == samples:
        return knots, float(constraint.distance(knots).max())

    from scipy.interpolate import CubicSpline

    tau = np.linspace(0.0, 1.0, samples)
    values = configurations(tau)
    values[:, solve] = CubicSpline(knots_tau, knots[:, solve], axis=0)(tau)
    if samples <= POLISH_LIMIT:
        worst = 0.0
        blocks = range(0, samples, _POLISH_BLOCK)
        for start in tracked(blocks, len(blocks), "polishing samples"):
            block = slice(start, start + _POLISH_BLOCK)
            values[block], remaining = constraint.project(values[block])
            worst = max(worst, float(remaining.max()))
        if worst > CONTACT_TOLERANCE:
            raise SolverError(path, f"session {session}: polishing left a contact error of "
                              f"{worst:.3g} m; reduce the sweep range")
        return values, worst
    subset = np.linspace(0, samples - 1, 20_000).astype(np.intp)
    error = float(constraint.distance(values[subset]).max())
    log.info("session %s: %d samples interpolated between %d solved ones; contact error up to "
             "%.2g m (measured on %d samples)", session, samples, knots_tau.size, error,
             subset.size)
    return values, error


def _approach_phase(plan: _Plan, samples: int, path: Path | None) -> FloatArray:
    """(samples, nj) values moving from `APPROACH_DISTANCE` away onto the start configuration."""
    if samples <= 0:
        return np.empty((0, plan.start.size))
    constraint = plan.constraint
    residual, jac = constraint.jacobian(plan.start[None])
    # Move along the joint direction that changes the contact residual fastest.
    _, singular, vt = np.linalg.svd(jac[0])
    if singular[0] < 1e-9:
        raise GeometryError(path, "the solve joints do not move the contact point; no approach")
    direction = vt[0] / singular[0]
    change = jac[0] @ direction
    if change.size == 1 and change[0] < 0:
        direction = -direction  # scalar signed distances: approach from outside (d > 0)
    delta = np.zeros(plan.start.size)
    delta[np.asarray(plan.solve)] = APPROACH_DISTANCE * direction
    s = np.arange(samples) / samples
    ease = s * s * (3.0 - 2.0 * s)  # smoothstep: starts and stops gently
    values = plan.start[None] + (1.0 - ease)[:, None] * delta[None]
    distance = constraint.distance(values)
    if np.any(distance <= 0.0) or (residual.shape[1] == 1 and np.any(
            constraint.residual(values)[:, 0] < 0)):
        raise GeometryError(path, ["the approach path would cross the contact; shorten ",
                                   Setting("approach_s"), " or check the start configuration"])
    return values


def _warn_limits(robot: RobotModel, values: FloatArray, session: str) -> None:
    low = values.min(axis=0) < robot.lower_limits - 1e-9
    high = values.max(axis=0) > robot.upper_limits + 1e-9
    for index in np.flatnonzero(low | high):
        name = robot.joint_names[index]
        log.warning("session %s: %s moves over [%.3f, %.3f], outside its limits [%.3f, %.3f]",
                    session, name, values[:, index].min(), values[:, index].max(),
                    robot.lower_limits[index], robot.upper_limits[index])


def _log_columns(geometry: Geometry, session: SessionTruth, noisy: FloatArray,
                 clean: FloatArray) -> tuple[tuple[str, ...], FloatArray, FloatArray]:
    """Log joint names (mapped back through ``joint_names:``) and their columns."""
    robot = geometry.require_robot()
    reverse = {model: logged for logged, model in geometry.joint_names.items()}
    names = [reverse.get(j, j) for j in robot.joint_names]
    extra = [n for n in session.extra_joints if n not in names]
    constants = np.array([session.extra_joints[n] for n in extra], dtype=np.float64)
    n = noisy.shape[0]
    pad = np.broadcast_to(constants, (n, len(extra)))
    return (tuple(names + extra), np.hstack([noisy, pad]), np.hstack([clean, pad]))


def write_simulated(
    simulated: SimulatedLog,
    path: str | os.PathLike[str],
    *,
    format: str | None = None,
    topic: str = "/joint_states",
    ros2_storage: str = "mcap",
) -> Path:
    """Write a simulated log (format from ``format`` or the suffix, see `format_for_path`)."""
    from lcest.formats.writers import format_for_path, write_log

    fmt = format_for_path(path, format)
    return write_log(path, simulated.stamps_ns, simulated.joint_names, simulated.position,
                     format=fmt, topic=topic, ros2_storage=ros2_storage)  # type: ignore[arg-type]


# ------------------------------------------------------------------------------ long logs
def smooth_path(start: FloatArray, end: FloatArray, samples: int) -> FloatArray:
    """(samples, nj) joint values moving from ``start`` to ``end`` with a smoothstep in time,
    both ends excluded (free motion between two configurations, rad or m)."""
    s = (np.arange(samples) + 1.0) / (samples + 1.0)
    ease = s * s * (3.0 - 2.0 * s)
    return start[None] + ease[:, None] * (end - start)[None]


def _free_leg(plan: _Plan, start: FloatArray, end: FloatArray, samples: int) -> FloatArray:
    """Free motion from ``start`` to ``end`` through a detour: every joint that moves the contact
    link goes `FREE_DETOUR` rad (or m) off the straight line half way, alternating in sign, so
    the move is no rotation about one axis (which a face touching a point on that axis, or an
    edge crossing it, could not tell from a contact)."""
    robot = plan.robot
    moving = [robot.joint_names.index(j) for j in robot.joints_moving(plan.spec.link)]
    via = 0.5 * (start + end)
    via[moving] += FREE_DETOUR * np.where(np.arange(len(moving)) % 2 == 0, 1.0, -1.0)
    first = samples // 2
    return np.concatenate([smooth_path(start, via, first), via[None],
                           smooth_path(via, end, samples - first - 1)]) if samples > 0 else (
        np.empty((0, start.size)))


def _away_path(plan: _Plan, environment: EnvironmentTruth, config: FloatArray, samples: int,
               path: Path | None, *, release: bool) -> FloatArray:
    """(samples, nj) approach onto (or, ``release``, away from) ``config`` in contact.

    Every joint that moves the contact link takes part: the path runs along the minimum-norm
    joint direction that moves the contact residual by `APPROACH_DISTANCE` equally along each
    direction the joints can move it (for an edge on a point both directions normal to the
    edge), eased by a smoothstep.  So the shape leaves the feature diagonally instead of sliding
    within the plane of the sensing motion, where a short approach would itself look like a
    stationary contact.
    """
    if samples <= 0:
        return np.empty((0, config.size))
    robot = plan.robot
    moving = [robot.joint_names.index(j) for j in robot.joints_moving(plan.spec.link)]
    constraint = ContactConstraint(robot, plan.spec.link, plan.spec.shape, environment, moving)
    _, jac = constraint.jacobian(config[None])
    _, singular, vt = np.linalg.svd(jac[0])
    if singular[0] < 1e-9:
        raise GeometryError(path, "the joints do not move the contact point; no approach")
    rank = int(np.sum(singular > singular[0] * 1e-6))
    direction = (vt[:rank].T / singular[:rank]).sum(axis=1)
    if jac.shape[1] == 1 and (jac[0] @ direction)[0] < 0:
        direction = -direction  # scalar signed distances: stay outside (d > 0)
    delta = np.zeros(config.size)
    delta[np.asarray(moving)] = APPROACH_DISTANCE * direction / math.sqrt(rank)
    s = (np.arange(samples) + 1.0) / samples if release else np.arange(samples) / samples
    ease = s * s * (3.0 - 2.0 * s)
    values = config[None] + (ease if release else 1.0 - ease)[:, None] * delta[None]
    distance = constraint.distance(values)
    if np.any(distance <= 0.0) or (jac.shape[1] == 1 and np.any(constraint.residual(values) < 0)):
        raise GeometryError(path, "an approach or release path would cross the contact; "
                            "shorten approach: or check the start configuration")
    return values


def _episode_plan(geometry: Geometry, truth: Truth, session: SessionTruth, index: int,
                  environment: EnvironmentTruth | None, touch: Touch | None,
                  motion: Motion) -> _Plan:
    """`_plan` of one episode, its errors naming the episode."""
    sub = dataclasses.replace(session, environment=environment, touch=touch, motion=motion,
                              episodes=None)
    position = next(i for i, s in enumerate(truth.sessions) if s.name == session.name)
    try:
        return _plan(geometry, truth, sub)
    except GeometryError as exc:
        prefix = f"sessions[{position}]"
        parts = [p.replace(prefix, f"{prefix}.episodes[{index}]", 1) if isinstance(p, str) else p
                 for p in exc.parts]
        raise GeometryError(truth.path, parts) from None


def _simulate_episodes(geometry: Geometry, truth: Truth, session: SessionTruth,
                       options: SimulationOptions) -> SimulatedLog:
    """A long log: for each episode approach, contact (with its slip), release; free motion
    between them; at rest before the first approach and after the last release."""
    assert session.episodes is not None
    rate, path = truth.rate_hz, truth.path
    approach_n = round(session.approach_s * rate)
    pieces: list[FloatArray] = []
    contact_mask: list[NDArray[np.bool_]] = []
    episodes: list[SimulatedEpisode] = []
    cursor = 0
    worst = 0.0
    first_plan: _Plan | None = None
    for index, episode in enumerate(session.episodes):
        where = f"episode {index}"
        plan = _episode_plan(geometry, truth, session, index, episode.environment, episode.touch,
                             episode.motion)
        first_plan = first_plan or plan
        start_i, stop_i = round(episode.start_s * rate), round(episode.end_s * rate)
        samples = stop_i - start_i
        if samples < 2:
            raise GeometryError(path, f"{where}: {samples} samples in contact at {rate:g} Hz; "
                                "make it longer")
        contact, error = _contact_phase(plan, samples, path, f"{session.name} {where}")
        environments = [plan.environment]
        slip_i = None
        if episode.slip is not None:
            if plan.environment.kind != "point":
                raise GeometryError(path, f"{where}.slip: a slip moves an environment point; "
                                    f"contact {plan.spec.name} is against a "
                                    f"{plan.environment.kind}")
            assert plan.environment.point is not None
            slip_i = round(episode.slip.at_s * rate)
            if not start_i + 2 <= slip_i <= stop_i - 2:
                raise GeometryError(path, f"{where}.slip.at: leaves fewer than 2 samples on a "
                                    "side of the slip")
            moved = EnvironmentTruth("point", point=plan.environment.point + episode.slip.shift)
            after_plan = _episode_plan(geometry, truth, session, index, moved, None,
                                       episode.motion)
            after, after_error = _contact_phase(after_plan, samples, path,
                                                f"{session.name} {where} after its slip")
            contact = np.concatenate([contact[:slip_i - start_i], after[slip_i - start_i:]])
            error = max(error, after_error)
            environments.append(moved)
        worst = max(worst, error)
        approach = _away_path(plan, environments[0], contact[0], approach_n, path, release=False)
        release = _away_path(plan, environments[-1], contact[-1], approach_n, path, release=True)
        approach_i = start_i - approach_n
        if pieces:
            pieces.append(_free_leg(plan, pieces[-1][-1], approach[0] if approach_n else
                                    contact[0], approach_i - cursor))
        else:
            rest = approach[0] if approach_n else contact[0]
            pieces.append(np.repeat(rest[None], approach_i, axis=0))
        contact_mask.append(np.zeros(approach_i - cursor, dtype=bool))
        pieces += [approach, contact, release]
        contact_mask += [np.zeros(approach_n, dtype=bool), np.ones(samples, dtype=bool),
                         np.zeros(approach_n, dtype=bool)]
        cursor = stop_i + approach_n
        episodes.append(SimulatedEpisode(index, approach_i, start_i, stop_i, cursor, slip_i,
                                         tuple(environments)))
    assert first_plan is not None
    total = (round(session.duration_s * rate) if session.duration_s is not None
             else cursor + round(rate))
    pieces.append(np.repeat(pieces[-1][-1:], total - cursor, axis=0))
    contact_mask.append(np.zeros(total - cursor, dtype=bool))
    clean = np.concatenate(pieces)
    in_contact = np.concatenate(contact_mask)
    _warn_limits(first_plan.robot, clean, session.name)
    log.info("simulated %s: %d samples, %d episodes, contact error %.2g m", session.name,
             clean.shape[0], len(episodes), worst)
    return _noisy_log(geometry, truth, session, first_plan, clean, in_contact, options, worst,
                      tuple(episodes))
