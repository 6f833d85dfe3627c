"""From logs to calibration sessions: link poses per contact, kinematics for joint offsets.

Reading and windowing go through :mod:`lcest.estimate` (the same path as ``lcest estimate``), so
a log calibrates exactly the samples it would be estimated from.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from lcest.calib.problem import Session
from numpy.typing import NDArray

from lcest.geometry import Geometry
from lcest.jointlog import JointLog
from lcest.motion import JointMotion
from lcest.robot import RobotModel

FloatArray = NDArray[np.float64]

#: Joint step (rad) for finding joint axes in the world by differencing link rotations.
AXIS_STEP = 1e-6
#: Samples used to average the world axis of each joint (the axes barely move in a sensing log).
AXIS_SAMPLES = 25


@dataclass(frozen=True)
class RobotKinematics:
    """Link poses of one log with encoder offsets added to some of its joints.

    ``values`` are the logged model-joint values (n, len(robot.joint_names)), rad or m;
    ``joint_names`` the joints that carry an offset (a subset of the robot's).
    """

    robot: RobotModel
    values: FloatArray
    joint_names: tuple[str, ...]

    def poses(self, link: str, offsets: FloatArray) -> tuple[FloatArray, FloatArray]:
        """World rotation (n, 3, 3) and translation (n, 3) of ``link`` with ``offsets`` added."""
        shifts = dict(zip(self.joint_names, np.asarray(offsets, dtype=np.float64)))
        return JointMotion(self.robot, self.values).poses(link, shifts)


def joint_axes(robot: RobotModel, values: FloatArray, link: str) -> dict[str, FloatArray]:
    """World unit axis of every revolute joint moving ``link``, averaged over a few samples.

    Found from the link rotation's change when one joint moves: ``dR R^T = [w]x dq``.
    """
    picked = values[np.linspace(0, values.shape[0] - 1, min(AXIS_SAMPLES, values.shape[0])).astype(int)]
    base_rot, _ = robot.frame_poses(link, robot.q_from_joint_values(picked))
    axes = {}
    for name in robot.joints_moving(link):
        moved = picked.copy()
        moved[:, robot.joint_names.index(name)] += AXIS_STEP
        rot, _ = robot.frame_poses(link, robot.q_from_joint_values(moved))
        skew = np.einsum("nij,nkj->nik", rot, base_rot).mean(axis=0) / AXIS_STEP
        axis = np.array([skew[2, 1] - skew[1, 2], skew[0, 2] - skew[2, 0], skew[1, 0] - skew[0, 1]])
        norm = float(np.linalg.norm(axis))
        if norm > 0.5:  # a prismatic joint turns nothing
            axes[name] = axis / norm
    return axes


def session_from_joint_log(
    joint_log: JointLog,
    geometry: Geometry,
    *,
    name: str,
    offset_joints: Sequence[str] = (),
    contacts: Sequence[str] | None = None,
) -> Session:
    """A calibration session from an already read (and windowed) joint log."""
    robot = geometry.require_robot()
    chosen = [c for c in geometry.contacts if contacts is None or c.name in contacts]
    q = robot.configurations(
        joint_log, geometry.joint_names, fixed=geometry.fixed_joint_values(),
        frames=[c.link for c in chosen] or None,
    )
    values = robot.joint_values_from_q(q)
    q = robot.q_from_joint_values(values)
    poses = {c.name: robot.frame_poses(c.link, q) for c in chosen}
    axes = {c.name: joint_axes(robot, values, c.link) for c in chosen}
    kinematics = RobotKinematics(robot, values, tuple(offset_joints)) if offset_joints else None
    times = (joint_log.stamps_ns - joint_log.stamps_ns[0]) * 1e-9 if len(joint_log) else None
    return Session(name, poses, kinematics, axes, JointMotion(robot, values, q), times_s=times)


def load_sessions(
    paths: Sequence[str | os.PathLike[str]],
    geometry: Geometry,
    options: object | None = None,
    *,
    offset_joints: Sequence[str] = (),
    contacts: Sequence[str] | None = None,
) -> list[Session]:
    """Read every log (``options``: an :class:`lcest.estimate.EstimateOptions`) into sessions.

    Sessions are named by the path as given on the command line.
    """
    from lcest.estimate import EstimateOptions, load_window
    from lcest.progress import tracked

    opts = options if isinstance(options, EstimateOptions) else EstimateOptions()
    chosen = [c.name for c in geometry.contacts if contacts is None or c.name in contacts]
    opts = replace(opts, read=geometry.read_options(
        opts.read, chosen[0] if len(chosen) == 1 else None
    ))
    return [
        session_from_joint_log(
            load_window(path, opts), geometry, name=os.fspath(path),
            offset_joints=offset_joints, contacts=contacts,
        )
        for path in tracked(paths, len(paths), "reading logs")
    ]


def offset_joints_for(geometry: Geometry, contacts: Sequence[str] | None = None) -> tuple[str, ...]:
    """The joints whose encoder offsets can matter: those moving any calibrated contact's link."""
    robot = geometry.require_robot()
    moving: set[str] = set()
    for c in geometry.contacts:
        if contacts is None or c.name in contacts:
            moving.update(robot.joints_moving(c.link))
    return tuple(n for n in robot.joint_names if n in moving)
