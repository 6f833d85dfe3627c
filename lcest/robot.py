"""Robot models (a URDF or the built-in PUMA 560) loaded with pinocchio; link poses for all samples.

Pinocchio is the source of the model: it parses the URDF and gives the joint types, axes, joint
placements, the tree (parents, supports) and the frame placements.  Forward kinematics for a whole
log is then composed here with vectorised numpy over samples, because a per-sample pinocchio call
costs microseconds and a log may hold a million samples.  The composition uses nothing but the
quantities pinocchio parsed, and the tests check it against ``pin.framesForwardKinematics`` to
1e-12 on random configurations.  Joint types the batch path does not know fall back to a
per-sample pinocchio loop, so the answer never depends on that list being complete.

Conventions: world frame = pinocchio's universe (the URDF root), metres and radians; rotations map
frame coordinates to world coordinates (``x_world = R @ x_frame + t``).  A configuration ``q`` is
pinocchio's: a continuous joint takes two entries (cos, sin), a mimic joint takes none.
"""

from __future__ import annotations

import difflib
import logging
import math
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from lcest.errors import ModelError, Setting
from lcest.formats.base import ReadOptions
from lcest.jointlog import JointLog

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
BUILTIN_ROBOTS: tuple[str, ...] = ("puma560",)
_WORLD_ALIASES: tuple[str, ...] = ("world", "universe")

# Samples per block of the batch composition: the (3, 3, block) working arrays stay in cache.
# Measured on the PUMA link6 chain, 1M samples: 2^12-2^13 about 0.29 s, 2^17 0.6 s; about half of
# it is the sines and cosines.
_BLOCK = 1 << 13

_Kind = Literal["revolute", "continuous", "prismatic"]

#: A revolute joint value beyond this many turns (rad) is not an angle in radians: a real log
#: never winds an arm joint more than a turn or two, while degrees read as radians reach tens
#: to hundreds (90 deg read as 90 rad is over 14 turns).  Continuous joints have no limit: this
#: is their only check.
PLAUSIBLE_TURNS = 3.0

#: How far beyond its URDF limit a revolute joint value may be (rad) before it is taken for a
#: unit mistake: 90 deg.  Real logs exceed limits by encoder offsets and soft-limit overshoot,
#: hundredths of a radian, never a quarter turn.
LIMIT_SLACK = math.pi / 2

#: Share of a joint's samples that may be implausible (spikes, glitches) before the log is refused.
IMPLAUSIBLE_SHARE = 0.05
#: Samples (evenly spaced) on which that share is estimated.
PLAUSIBILITY_SAMPLES = 4096

# pinocchio joint model short names -> (kind, fixed axis or None when the model stores its axis)
_JOINT_KINDS: dict[str, tuple[_Kind, tuple[float, float, float] | None]] = {
    "JointModelRX": ("revolute", (1.0, 0.0, 0.0)),
    "JointModelRY": ("revolute", (0.0, 1.0, 0.0)),
    "JointModelRZ": ("revolute", (0.0, 0.0, 1.0)),
    "JointModelRevoluteUnaligned": ("revolute", None),
    "JointModelRUBX": ("continuous", (1.0, 0.0, 0.0)),
    "JointModelRUBY": ("continuous", (0.0, 1.0, 0.0)),
    "JointModelRUBZ": ("continuous", (0.0, 0.0, 1.0)),
    "JointModelRevoluteUnboundedUnaligned": ("continuous", None),
    "JointModelPX": ("prismatic", (1.0, 0.0, 0.0)),
    "JointModelPY": ("prismatic", (0.0, 1.0, 0.0)),
    "JointModelPZ": ("prismatic", (0.0, 0.0, 1.0)),
    "JointModelPrismaticUnaligned": ("prismatic", None),
}


@dataclass(frozen=True)
class _JointStep:
    """One joint of a kinematic chain, as the batch composition needs it.

    The joint's pose relative to its parent joint is ``placement * motion(value)``, where the
    value is ``q[q_index]`` (revolute, prismatic), ``(q[q_index], q[q_index + 1])`` as (cos, sin)
    (continuous) or ``scaling * q[q_index] + offset`` (mimic: q_index is the master's).
    """

    joint_id: int
    kind: _Kind
    axis: FloatArray  # unit, in the joint frame
    placement_rotation: FloatArray  # (3, 3) parent joint frame <- this joint frame at zero motion
    placement_translation: FloatArray  # (3,)
    q_index: int
    scaling: float = 1.0
    offset: float = 0.0


def _unaligned_axis(joint: Any, kind: _Kind) -> FloatArray:
    """The unit axis of an unaligned joint, from pinocchio's motion subspace S (joint frame).

    The Python binding does not expose ``axis`` on every unaligned joint model (not on
    RevoluteUnboundedUnaligned), but S = [linear; angular] is the axis for all of them and does
    not depend on q.
    """
    q = np.zeros(int(joint.idx_q) + int(joint.nq))
    if kind == "continuous":
        q[joint.idx_q] = 1.0  # (cos, sin) = (1, 0): a valid configuration
    data = joint.createData()
    joint.calc(data, q)
    subspace = np.asarray(data.S, dtype=np.float64).reshape(6)
    axis = subspace[:3] if kind == "prismatic" else subspace[3:]
    return axis / np.linalg.norm(axis)


class RobotModel:
    """A kinematic robot model: which joints take log values and where every frame is.

    ``joint_names`` are the model joints that take one value from a joint log (revolute,
    continuous, prismatic; not fixed, not mimic) in pinocchio order.  Limits are in radians or
    metres, ``±inf`` for continuous joints.
    """

    def __init__(self, name: str, model: Any, source: str, plain_model: Any | None = None) -> None:
        """Wrap a pinocchio ``model`` built with mimic joints (``mimic=True``).

        ``plain_model`` is the same URDF built without mimic support: pinocchio's Python binding
        does not expose the joint type and axis inside a ``JointModelMimic``, so they are read
        from the joint of the same name there.  ``source`` names the file in error messages.
        """
        import pinocchio as pin

        self.name = name
        self.source = source
        self._load_args: tuple[str, Path, tuple[Path, ...]] | None = None  # set by load_robot
        self._pin = pin
        self._model = model
        self._data = model.createData()
        self._frame_ids = self._index_frames()
        self._plans: dict[int, _ChainPlan | None] = {}

        names: list[str] = []
        kinds: list[_Kind] = []
        q_slots: list[tuple[int, int]] = []  # (idx_q, nq) per log joint
        lower: list[float] = []
        upper: list[float] = []
        self._steps: dict[int, _JointStep | None] = {}
        self._mimic_master: dict[int, int] = {}  # mimic joint id -> master joint id
        idx_q_owner = {
            int(model.joints[j].idx_q): j
            for j in range(1, model.njoints)
            if model.joints[j].shortname() != "JointModelMimic" and model.joints[j].nq > 0
        }
        for jid in range(1, model.njoints):
            joint = model.joints[jid]
            jname = str(model.names[jid])
            short = joint.shortname()
            if short == "JointModelMimic":
                self._steps[jid] = self._mimic_step(jid, joint, plain_model)
                self._mimic_master[jid] = idx_q_owner.get(int(joint.idx_q), -1)
                continue
            kind_axis = _JOINT_KINDS.get(short)
            if kind_axis is None:
                raise ModelError(
                    source,
                    f"joint {jname} is a {short.removeprefix('JointModel')} joint; a joint log "
                    "gives one value per joint, so lcest supports revolute, continuous, prismatic, "
                    "fixed and mimic joints",
                )
            kind, _axis = kind_axis
            self._steps[jid] = self._step(jid, joint, kind, _axis, q_index=int(joint.idx_q))
            names.append(jname)
            kinds.append(kind)
            q_slots.append((int(joint.idx_q), int(joint.nq)))
            if kind == "continuous":
                lower.append(-math.inf)
                upper.append(math.inf)
            else:
                lower.append(float(model.lowerPositionLimit[joint.idx_q]))
                upper.append(float(model.upperPositionLimit[joint.idx_q]))
        self.joint_names: tuple[str, ...] = tuple(names)
        #: kind of each of ``joint_names``: "revolute", "continuous" or "prismatic"
        self.joint_kinds: tuple[_Kind, ...] = tuple(kinds)
        self._q_slots = tuple(q_slots)
        self._one_value_per_q = all(idx == col and nq == 1 for col, (idx, nq) in enumerate(q_slots))
        self._joint_ids = {n: int(model.getJointId(n)) for n in names}
        self.lower_limits: FloatArray = np.array(lower, dtype=np.float64)
        self.upper_limits: FloatArray = np.array(upper, dtype=np.float64)
        self.nq: int = int(model.nq)

    # ----------------------------------------------------------------------------- model parts
    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        """Pickle as "load this model again", so geometries travel to worker processes
        (multiprocessing, Dask): pinocchio models and the module handle do not pickle."""
        if self._load_args is None:
            raise TypeError("only robot models made by load_robot can be pickled")
        return (load_robot, self._load_args)

    def _step(
        self,
        jid: int,
        joint: Any,
        kind: _Kind,
        fixed_axis: tuple[float, float, float] | None,
        *,
        q_index: int,
        scaling: float = 1.0,
        offset: float = 0.0,
    ) -> _JointStep:
        axis = (
            np.array(fixed_axis, dtype=np.float64)
            if fixed_axis is not None
            else _unaligned_axis(joint, kind)
        )
        placement = self._model.jointPlacements[jid]
        return _JointStep(
            joint_id=jid,
            kind=kind,
            axis=axis,
            placement_rotation=np.array(placement.rotation, dtype=np.float64),
            placement_translation=np.array(placement.translation, dtype=np.float64).reshape(3),
            q_index=q_index,
            scaling=scaling,
            offset=offset,
        )

    def _mimic_step(self, jid: int, joint: Any, plain_model: Any | None) -> _JointStep | None:
        """The batch step of a mimic joint, or None (per-sample fallback) if its type is unknown."""
        mimic = joint.extract()
        jname = str(self._model.names[jid])
        if plain_model is None or not plain_model.existJointName(jname):
            return None
        plain = plain_model.joints[plain_model.getJointId(jname)]
        kind_axis = _JOINT_KINDS.get(plain.shortname())
        if kind_axis is None or kind_axis[0] == "continuous":
            # a continuous mimic is mapped through pinocchio's (cos, sin) Lie group, not as
            # scaling * angle + offset: leave it to the per-sample pinocchio path
            return None
        kind, axis = kind_axis
        return self._step(
            jid,
            plain,
            kind,
            axis,
            q_index=int(joint.idx_q),
            scaling=float(mimic.scaling),
            offset=float(mimic.offset),
        )

    def _index_frames(self) -> dict[str, int]:
        """Frame name -> id; a body frame wins over a joint frame of the same name."""
        rank = {"BODY": 0, "FIXED_JOINT": 1, "OP_FRAME": 2, "SENSOR": 3, "JOINT": 4}
        best: dict[str, tuple[int, int]] = {}
        for fid, frame in enumerate(self._model.frames):
            r = rank.get(str(frame.type).rsplit(".", 1)[-1], 5)
            if frame.name not in best or r < best[frame.name][0]:
                best[frame.name] = (r, fid)
        ids = {name: fid for name, (_, fid) in best.items()}
        for alias in _WORLD_ALIASES:
            ids.setdefault(alias, 0)  # frame 0 is pinocchio's universe: the world frame
        return ids

    @property
    def model(self) -> Any:
        """The pinocchio ``Model`` (for Jacobians, IK and checks; do not modify it)."""
        return self._model

    # ----------------------------------------------------------------------------------- frames
    def has_frame(self, name: str) -> bool:
        """Whether ``name`` is a frame (link, joint or fixed-joint frame) of the model."""
        return name in self._frame_ids

    def frame_names(self) -> tuple[str, ...]:
        """All frame names, in pinocchio order, plus the world aliases."""
        return tuple(self._frame_ids)

    def check_frame(self, name: str, path: str) -> None:
        """Raise `ModelError` naming ``path`` if ``name`` is not a frame, listing close matches."""
        if self.has_frame(name):
            return
        close = difflib.get_close_matches(name, self.frame_names(), n=5, cutoff=0.5)
        hint = f"close matches: {', '.join(close)}" if close else (
            f"its links are: {', '.join(self._body_names())}"
        )
        raise ModelError(path, f"{name!r} is not a link or frame of robot {self.name}; {hint}")

    def _body_names(self) -> list[str]:
        return [f.name for f in self._model.frames if str(f.type).endswith("BODY")]

    def frame_id(self, name: str) -> int:
        """The pinocchio frame id of ``name`` (`ModelError` if unknown)."""
        self.check_frame(name, self.source)
        return self._frame_ids[name]

    def joints_moving(self, frame: str) -> tuple[str, ...]:
        """The log joints (``joint_names``) whose motion moves ``frame``, mimic masters included."""
        fid = self.frame_id(frame)
        support = set(self._model.supports[self._model.frames[fid].parentJoint])
        moving = {int(j) for j in support}
        moving |= {self._mimic_master[j] for j in support if j in self._mimic_master}
        return tuple(n for n in self.joint_names if self._joint_ids[n] in moving)

    def joints_moving_any(self, frames: Sequence[str] | None) -> tuple[str, ...]:
        """`joints_moving` of every frame in ``frames``, in model order (None: every joint)."""
        if frames is None:
            return self.joint_names
        moving = {name for frame in frames for name in self.joints_moving(frame)}
        return tuple(n for n in self.joint_names if n in moving)

    def read_options(
        self,
        read: ReadOptions,
        joint_map: Mapping[str, str] | None = None,
        frames: Sequence[str] | None = None,
        angle_unit: Literal["rad", "deg"] | None = None,
    ) -> ReadOptions:
        """``read`` completed with what this model knows about the log's joints.

        Prismatic joints become ``linear_joints`` (never converted from degrees) and the joints
        moving ``frames`` become ``required_joints``, both by their log names (``joint_map``:
        log name -> model name).  ``angle_unit`` (a geometry file's ``angle_unit:``) is used
        when ``read`` states none.
        """
        from dataclasses import replace

        reverse = {model: logged for logged, model in (joint_map or {}).items()}
        linear = frozenset(
            reverse.get(n, n) for n, kind in zip(self.joint_names, self.joint_kinds)
            if kind == "prismatic"
        )
        required = None if frames is None else frozenset(
            reverse.get(n, n) for n in self.joints_moving_any(frames)
        )
        return replace(
            read,
            angle_unit=read.angle_unit if read.angle_unit is not None else angle_unit,
            linear_joints=read.linear_joints | linear,
            required_joints=required if read.required_joints is None else read.required_joints,
        )

    # --------------------------------------------------------------------------- configurations
    def configurations(
        self,
        joint_log: JointLog,
        joint_map: Mapping[str, str] | None = None,
        *,
        fixed: Mapping[str, float] | None = None,
        frames: Sequence[str] | None = None,
    ) -> FloatArray:
        """Pinocchio configurations ``(n, nq)`` for every sample of ``joint_log``.

        ``joint_map`` maps log joint names to model joint names (the geometry file's
        ``joint_names:``); unmapped log names are taken as model names.  Log joints the model does
        not have are ignored.  Model joints the log lacks are held at ``fixed[name]`` (rad or m,
        the geometry file's ``fixed_joints:``) or 0, unless they move one of ``frames`` (None:
        every model joint is needed): those raise `ModelError` naming them.  Revolute values far
        outside any plausible range (`PLAUSIBLE_TURNS`, `LIMIT_SLACK`) raise `ModelError`
        suggesting the log is in degrees.
        """
        mapping = dict(joint_map or {})
        column_of: dict[str, int] = {}
        given_by: dict[str, str] = {}
        for col, log_name in enumerate(joint_log.joint_names):
            model_name = mapping.get(log_name, log_name)
            if model_name not in self._joint_ids:
                continue
            if model_name in column_of:
                raise ModelError(
                    joint_log.source.path,
                    f"log joints {given_by[model_name]!r} and {log_name!r} both give model joint "
                    f"{model_name!r}; fix joint_names: in the geometry file",
                )
            column_of[model_name] = col
            given_by[model_name] = log_name
        needed = set(self.joints_moving_any(frames))
        missing = [n for n in self.joint_names if n not in column_of and n in needed]
        if missing:
            reverse = {m: lg for lg, m in mapping.items()}
            shown = [f"{n} (mapped from {reverse[n]})" if n in reverse else n for n in missing]
            moved = "" if frames is None else f", which move {', '.join(dict.fromkeys(frames))}"
            raise ModelError(
                joint_log.source.path,
                f"the log lacks model joint(s) {', '.join(shown)} of robot {self.name}{moved}; "
                f"the log has {', '.join(joint_log.joint_names) or 'no joints'}; map log names "
                "to model names with joint_names: in the geometry file",
            )
        columns = [column_of.get(n, -1) for n in self.joint_names]
        self._check_plausible(joint_log, columns)
        held = {n: float((fixed or {}).get(n, 0.0)) for n in self.joint_names if n not in column_of}
        if not held and self._one_value_per_q:  # one copy, straight from the log's columns
            return np.ascontiguousarray(joint_log.position[:, columns], dtype=np.float64)
        values = np.empty((len(joint_log), len(self.joint_names)), dtype=np.float64)
        for index, (name, column) in enumerate(zip(self.joint_names, columns)):
            values[:, index] = held[name] if column < 0 else joint_log.position[:, column]
        return self.q_from_joint_values(values)

    def _check_plausible(self, joint_log: JointLog, columns: Sequence[int]) -> None:
        """Raise `ModelError` when a logged revolute joint is mostly outside any plausible range.

        ``columns``: the log column of each model joint (-1: not in the log).  A joint is
        implausible when more than `IMPLAUSIBLE_SHARE` of its samples lie beyond
        `PLAUSIBLE_TURNS` turns or more than `LIMIT_SLACK` beyond its URDF limits (estimated on
        `PLAUSIBILITY_SAMPLES` evenly spaced samples): a few spikes are outliers for the robust
        loss, a degrees log is off in most samples.
        """
        n = len(joint_log)
        angular = [i for i, c in enumerate(columns) if c >= 0 and self.joint_kinds[i] != "prismatic"]
        if n == 0 or not angular:
            return
        turns = PLAUSIBLE_TURNS * 2 * math.pi
        lower, upper = self.lower_limits[angular], self.upper_limits[angular]
        limited = np.isfinite(lower) & np.isfinite(upper) & (upper > lower)
        low = np.where(limited, np.maximum(lower - LIMIT_SLACK, -turns), -turns)
        high = np.where(limited, np.minimum(upper + LIMIT_SLACK, turns), turns)
        # The share is estimated on evenly spaced samples: a degrees log is off in most of them,
        # and the check costs the same for a million samples as for a few thousand.
        step = max(1, n // PLAUSIBILITY_SAMPLES)
        values = joint_log.position[::step][:, [columns[i] for i in angular]]
        outside = np.count_nonzero((values < low) | (values > high), axis=0)
        share = outside / values.shape[0]
        worst = int(np.argmax(share))
        if share[worst] <= IMPLAUSIBLE_SHARE:
            return
        index = angular[worst]
        column = joint_log.position[:, columns[index]]  # the error path: the whole column
        reach = float(column[np.argmax(np.abs(column))])
        if limited[worst]:
            where = (f", far outside its limits [{lower[worst]:.3g}, {upper[worst]:.3g}] rad in "
                     f"{share[worst]:.0%} of the samples")
        else:
            where = (f" ({abs(reach) / (2 * math.pi):.3g} turns; more than {PLAUSIBLE_TURNS:g} "
                     f"turns in {share[worst]:.0%} of the samples)")
        raise ModelError(
            joint_log.source.path,
            [f"joint {self.joint_names[index]} reaches {reach:.4g} rad{where}: not an angle in "
             "radians; if the log is in degrees, read it with ", Setting("angle_unit", "deg"),
             " (or angle_unit: deg in the geometry file)"],
        )

    def q_from_joint_values(self, values: FloatArray) -> FloatArray:
        """``(n, len(joint_names))`` joint values (rad, m) -> ``(n, nq)`` pinocchio q."""
        values = np.asarray(values, dtype=np.float64)
        if values.ndim != 2 or values.shape[1] != len(self.joint_names):
            raise ValueError(
                f"joint values of shape {values.shape}, expected (n, {len(self.joint_names)})"
            )
        if self._one_value_per_q:  # no continuous joint: q is the values in joint order
            return np.array(values, dtype=np.float64, order="C", copy=True)
        q = np.empty((values.shape[0], self.nq), dtype=np.float64)
        for col, (idx, nq) in enumerate(self._q_slots):
            if nq == 2:
                q[:, idx] = np.cos(values[:, col])
                q[:, idx + 1] = np.sin(values[:, col])
            else:
                q[:, idx] = values[:, col]
        return q

    def joint_values_from_q(self, q: FloatArray) -> FloatArray:
        """``(n, nq)`` pinocchio q -> ``(n, len(joint_names))`` joint values (continuous: atan2)."""
        q = np.asarray(q, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != self.nq:
            raise ValueError(f"configurations of shape {q.shape}, expected (n, {self.nq})")
        values = np.empty((q.shape[0], len(self.joint_names)), dtype=np.float64)
        for col, (idx, nq) in enumerate(self._q_slots):
            values[:, col] = np.arctan2(q[:, idx + 1], q[:, idx]) if nq == 2 else q[:, idx]
        return values

    # ------------------------------------------------------------------------------ kinematics
    def frame_poses(self, frame: str, q: FloatArray) -> tuple[FloatArray, FloatArray]:
        """World-frame pose of ``frame`` at every configuration of ``q`` ``(n, nq)``.

        Returns rotations ``(n, 3, 3)`` (frame -> world) and translations ``(n, 3)`` in metres.
        """
        fid = self.frame_id(frame)
        q = np.asarray(q, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != self.nq:
            raise ValueError(f"configurations of shape {q.shape}, expected (n, {self.nq})")
        plan = self._plan(fid)
        if plan is None:
            return self.frame_poses_reference(frame, q)
        n = q.shape[0]
        rotations = np.empty((n, 3, 3), dtype=np.float64)
        translations = np.empty((n, 3), dtype=np.float64)
        for start in range(0, n, _BLOCK):
            stop = min(start + _BLOCK, n)
            rotations[start:stop], translations[start:stop] = _compose(plan, q[start:stop])
        return rotations, translations

    def frame_jacobians(
        self, frame: str, q: FloatArray, columns: Sequence[int] | None = None
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """`frame_poses` and the frame Jacobian at every configuration of ``q`` ``(n, nq)``.

        Returns rotations ``(n, 3, 3)``, translations ``(n, 3)`` (metres) and the Jacobian
        ``(n, 6, nv)``: rows (linear velocity of the frame origin, angular velocity), both in
        world axes (pinocchio's ``LOCAL_WORLD_ALIGNED``), columns the velocity coordinates, one
        per entry of ``joint_names`` in that order (metres or radians per radian or metre of the
        joint value; a mimic joint adds ``multiplier`` times its own motion to its master's
        column).  ``columns`` (indices into ``joint_names``, e.g. `moving_columns`) keeps only
        those, in that order.  Composed with vectorised numpy from the same chain as
        `frame_poses`; a chain the batch path does not know falls back to one pinocchio call per
        sample.  The linear velocity of any other point of the frame is `point_jacobian`.
        """
        fid = self.frame_id(frame)
        q = np.asarray(q, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != self.nq:
            raise ValueError(f"configurations of shape {q.shape}, expected (n, {self.nq})")
        wanted = list(range(int(self._model.nv))) if columns is None else [int(c) for c in columns]
        plan = self._plan(fid)
        if plan is None:
            rot, trans, jac = self.frame_jacobians_reference(frame, q)
            return rot, trans, np.ascontiguousarray(jac[:, :, wanted])
        n = q.shape[0]
        place = {col: i for i, col in enumerate(wanted)}
        column = {idx_q: place.get(col, -1) for col, (idx_q, _) in enumerate(self._q_slots)}
        rotations = np.empty((n, 3, 3), dtype=np.float64)
        translations = np.empty((n, 3), dtype=np.float64)
        jacobians = np.zeros((6, len(wanted), n), dtype=np.float64)  # rows over samples
        for start in range(0, n, _BLOCK):
            stop = min(start + _BLOCK, n)
            screws: list[tuple[FloatArray, FloatArray]] = []
            rot, trans = _compose(plan, q[start:stop], screws)
            rotations[start:stop], translations[start:stop] = rot, trans
            for k, (axis, origin) in enumerate(screws):
                col, scale = column[plan.q_index[k]], plan.scaling[k]
                if col < 0:
                    continue
                block = jacobians[:, col, start:stop]
                if plan.kinds[k] == "prismatic":
                    block[:3] += scale * axis
                    continue
                lever = trans.T - origin
                block[0] += scale * (axis[1] * lever[2] - axis[2] * lever[1])
                block[1] += scale * (axis[2] * lever[0] - axis[0] * lever[2])
                block[2] += scale * (axis[0] * lever[1] - axis[1] * lever[0])
                block[3:] += scale * axis
        # an (n, 6, nv) view of rows over samples (what lcest.weights computes on)
        return rotations, translations, jacobians.transpose(2, 0, 1)

    def moving_columns(self, frame: str) -> tuple[int, ...]:
        """The columns of ``joint_names`` (and of the Jacobian's velocity coordinates) whose
        joints move ``frame`` (`joints_moving`)."""
        return tuple(self.joint_names.index(name) for name in self.joints_moving(frame))

    def frame_jacobians_reference(
        self, frame: str, q: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """`frame_jacobians` by one pinocchio call per sample: the fallback and the test
        reference."""
        pin = self._pin
        fid = self.frame_id(frame)
        q = np.asarray(q, dtype=np.float64)
        jacobians = np.empty((q.shape[0], 6, int(self._model.nv)), dtype=np.float64)
        for i in range(q.shape[0]):  # also places every frame (oMf), read below
            jacobians[i] = pin.computeFrameJacobian(
                self._model, self._data, q[i], fid, pin.LOCAL_WORLD_ALIGNED)
        rotations, translations = self.frame_poses_reference(frame, q)
        return rotations, translations, jacobians

    def frame_poses_reference(self, frame: str, q: FloatArray) -> tuple[FloatArray, FloatArray]:
        """`frame_poses` by one pinocchio call per sample: the fallback and the test reference."""
        pin = self._pin
        fid = self.frame_id(frame)
        q = np.asarray(q, dtype=np.float64)
        n = q.shape[0]
        rotations = np.empty((n, 3, 3), dtype=np.float64)
        translations = np.empty((n, 3), dtype=np.float64)
        for i in range(n):
            pin.forwardKinematics(self._model, self._data, q[i])
            pose = pin.updateFramePlacement(self._model, self._data, fid)
            rotations[i] = pose.rotation
            translations[i] = pose.translation
        return rotations, translations

    def _plan(self, frame_id: int) -> _ChainPlan | None:
        """The batch plan of a frame (cached); None if a joint on its chain needs the fallback."""
        if frame_id in self._plans:
            return self._plans[frame_id]
        frame = self._model.frames[frame_id]
        steps = [self._steps.get(int(j)) for j in list(self._model.supports[frame.parentJoint])[1:]]
        plan = None
        if all(step is not None for step in steps):
            plan = _plan(
                [step for step in steps if step is not None],
                np.array(frame.placement.rotation, dtype=np.float64),
                np.array(frame.placement.translation, dtype=np.float64).reshape(3),
            )
        self._plans[frame_id] = plan
        return plan


def _aligning_basis(axis: FloatArray) -> FloatArray:
    """A rotation Q whose third column is the unit ``axis``: Rot_axis(theta) = Q Rz(theta) Q^T."""
    a = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(helper, a)
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    return np.column_stack([u, v, a])


@dataclass(frozen=True)
class _ChainPlan:
    """Constants for composing one frame's pose over a block of samples (see `_compose`).

    The running rotation is kept as W_k = R_k Q_k, where R_k is the world rotation of joint k and
    Q_k turns the joint axis onto z.  Then each joint costs one constant 3x3 product
    (M_k = Q_{k-1}^T A_k Q_k, A_k the joint placement) and a plane rotation of two columns.
    """

    kinds: tuple[_Kind, ...]
    rotations: tuple[FloatArray, ...]  # M_k
    translations: tuple[FloatArray, ...]  # Q_{k-1}^T p_k, p_k the placement translation
    slide_directions: tuple[FloatArray, ...]  # prismatic: axis in W_k coordinates; else unused
    q_index: tuple[int, ...]
    scaling: tuple[float, ...]
    offset: tuple[float, ...]
    frame_rotation: FloatArray  # Q_last^T F
    frame_translation: FloatArray  # Q_last^T f


def _plan(
    chain: Sequence[_JointStep], frame_rotation: FloatArray, frame_translation: FloatArray
) -> _ChainPlan:
    previous = np.eye(3)  # Q of the world
    rotations, translations, slides = [], [], []
    for step in chain:
        basis = np.eye(3) if step.kind == "prismatic" else _aligning_basis(step.axis)
        rotations.append(previous.T @ step.placement_rotation @ basis)
        translations.append(previous.T @ step.placement_translation)
        slides.append(step.axis.copy())  # prismatic: basis = I, so W_k = R_k
        previous = basis
    return _ChainPlan(
        kinds=tuple(step.kind for step in chain),
        rotations=tuple(rotations),
        translations=tuple(translations),
        slide_directions=tuple(slides),
        q_index=tuple(step.q_index for step in chain),
        scaling=tuple(step.scaling for step in chain),
        offset=tuple(step.offset for step in chain),
        frame_rotation=previous.T @ frame_rotation,
        frame_translation=previous.T @ frame_translation,
    )


def _apply(W: FloatArray | None, vector: FloatArray, n: int) -> FloatArray:
    """``W @ vector`` for every sample; W is (3, 3, n) (None: identity), result (3, n)."""
    if W is None:
        return np.repeat(vector[:, None], n, axis=1)
    out = np.zeros((3, n))
    for k in range(3):
        if vector[k] != 0.0:  # placements are mostly axis-aligned: skip the zero terms
            out += vector[k] * W[:, k, :]
    return out


def point_jacobian(
    jacobians: FloatArray, translations: FloatArray, points: FloatArray
) -> FloatArray:
    """Linear velocity Jacobian ``(n, 3, nv)`` of world ``points`` (n, 3) fixed to a frame, from
    the frame's `RobotModel.frame_jacobians` ``(n, 6, nv)`` and origins ``translations`` (n, 3):
    ``v_point = v_origin + omega x (point - origin)`` per column (world axes, metres)."""
    lever = np.asarray(points, dtype=np.float64) - translations
    angular = jacobians[:, 3:, :]
    cross = np.empty_like(angular)
    cross[:, 0] = angular[:, 1] * lever[:, 2, None] - angular[:, 2] * lever[:, 1, None]
    cross[:, 1] = angular[:, 2] * lever[:, 0, None] - angular[:, 0] * lever[:, 2, None]
    cross[:, 2] = angular[:, 0] * lever[:, 1, None] - angular[:, 1] * lever[:, 0, None]
    return np.asarray(jacobians[:, :3, :] + cross, dtype=np.float64)


def _compose(
    plan: _ChainPlan, q: FloatArray, screws: list[tuple[FloatArray, FloatArray]] | None = None
) -> tuple[FloatArray, FloatArray]:
    """World pose of a frame for a block of samples ``q`` (n, nq): rotations (n,3,3), t (n,3).

    ``screws``, when given, receives per joint of the chain its world axis (3, n) and the world
    position of its frame origin (3, n), after the joint's motion: what `RobotModel.frame_jacobians`
    builds the Jacobian from.

    Arrays are laid out (3, 3, n): every element of the rotation is a contiguous row over samples,
    so the constant products are BLAS calls ((3, 3) @ (3, n) for each row block) and the joint
    rotations are elementwise row operations.  A batched (n, 3, 3) @ (n, 3, 3) product was 5-10x
    slower for a million samples.
    """
    n = q.shape[0]
    W: FloatArray | None = None  # None: identity (the chain starts at the world)
    t = np.zeros((3, n))
    for k, kind in enumerate(plan.kinds):
        t += _apply(W, plan.translations[k], n)
        M = plan.rotations[k]
        W = np.repeat(M[:, :, None], n, axis=2) if W is None else np.matmul(M.T, W)
        if kind == "continuous":  # q holds (cos, sin) itself, used as given, as pinocchio does
            c = np.ascontiguousarray(q[:, plan.q_index[k]])
            s = np.ascontiguousarray(q[:, plan.q_index[k] + 1])
        else:
            value = plan.scaling[k] * q[:, plan.q_index[k]] + plan.offset[k]  # mimic: from master
            if kind == "prismatic":
                slide = _apply(W, plan.slide_directions[k], n)
                t += slide * value
                if screws is not None:
                    screws.append((slide, t.copy()))
                continue
            c, s = np.cos(value), np.sin(value)
        if screws is not None:  # the joint axis is W's third column, unchanged by Rz(theta)
            screws.append((W[:, 2, :].copy(), t.copy()))
        # right-multiply by Rz(theta): column 0 <- c b0 + s b1, column 1 <- c b1 - s b0
        b0 = W[:, 0, :].copy()
        b1 = W[:, 1, :]
        W[:, 0, :] *= c
        W[:, 0, :] += s * b1
        b1 *= c
        b1 -= s * b0
    t += _apply(W, plan.frame_translation, n)
    if W is None:
        rotation = np.repeat(plan.frame_rotation[None], n, axis=0)
    else:
        rotation = np.matmul(plan.frame_rotation.T, W).transpose(2, 0, 1)
    return np.ascontiguousarray(rotation), np.ascontiguousarray(t.T)


# ------------------------------------------------------------------------------------- loading
def _check_xml(path: Path) -> None:
    """Parse the URDF as XML first: expat names the line and column, pinocchio does not."""
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise ModelError(path, f"not a valid URDF: XML error: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ModelError(path, f"cannot read URDF: {exc}") from None
    if root.tag != "robot":
        raise ModelError(path, f"not a URDF: the root element is <{root.tag}>, expected <robot>")


def _pin_message(exc: Exception) -> str:
    """The message and hint of a pinocchio exception, without its source-file preamble."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    keep = [line for line in lines if line.startswith(("message:", "hint:"))]
    picked = []
    for line in keep:
        index = lines.index(line)
        body = line.split(":", 1)[1].strip() or (lines[index + 1] if index + 1 < len(lines) else "")
        picked.append(body)
    return "; ".join(picked) if picked else " ".join(lines) or type(exc).__name__


def _build(path: Path) -> tuple[Any, Any]:
    """Pinocchio models with and without mimic joints, pinocchio errors as `ModelError`."""
    import pinocchio as pin

    try:
        model = pin.buildModelFromUrdf(str(path), mimic=True)
        plain = pin.buildModelFromUrdf(str(path), mimic=False)
    except Exception as exc:  # pinocchio raises ValueError, RuntimeError, std exceptions: all ours
        raise ModelError(path, f"pinocchio cannot load this URDF: {_pin_message(exc)}") from None
    if model.njoints <= 1:
        raise ModelError(path, "the URDF has no movable joints")
    return model, plain


def load_robot(spec: str, base_dir: Path, package_dirs: Sequence[Path] = ()) -> RobotModel:
    """Load the built-in robot ``spec`` ("puma560") or the URDF at ``spec``.

    A relative URDF path is taken relative to ``base_dir`` (the geometry file's folder).
    ``package_dirs`` are the folders where ``package://`` URIs resolve; the kinematic model does
    not need meshes, so they are only checked to exist.  Failures raise `ModelError` naming the
    file.
    """
    for folder in package_dirs:
        if not Path(folder).is_dir():
            raise ModelError(folder, "package_dirs entry is not a folder")
    if spec in BUILTIN_ROBOTS:
        resource = resources.files("lcest") / "data" / f"{spec}.urdf"
        with resources.as_file(resource) as urdf:
            model, plain = _build(urdf)
        robot = RobotModel(spec, model, source=spec, plain_model=plain)
        robot._load_args = (spec, Path(base_dir), tuple(Path(p) for p in package_dirs))
        return robot
    path = Path(spec).expanduser()
    if not path.is_absolute():
        path = Path(base_dir) / path
    if not path.exists():
        builtins = ", ".join(BUILTIN_ROBOTS)
        raise ModelError(path, f"URDF file not found (built-in robots: {builtins})")
    if path.is_dir():
        raise ModelError(path, "is a folder, expected a URDF file")
    _check_xml(path)
    model, plain = _build(path)
    robot = RobotModel(str(spec), model, source=str(path), plain_model=plain)
    robot._load_args = (str(path), Path(base_dir), tuple(Path(p) for p in package_dirs))
    log.debug("loaded %s: %d log joints", path, len(robot.joint_names))
    return robot
