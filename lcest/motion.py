"""Shift a joint, recompute the link poses: the one view of joint noise through the kinematics.

Both errors-in-variables bias corrections (`lcest.eiv` for the estimate, `lcest.calib.bias` for
calibration) and calibration's joint-offset kinematics (`lcest.calib.sessions`) differentiate
link poses with respect to the logged joint values by adding a shift to some joints' values in
every sample and evaluating the link poses again.  `JointMotion` is where that happens: the
samples' joint values of one log (or of the estimate's bias reservoir), and any link's poses
with some joints shifted.  `LinkMotion` is the estimate's handle on it: one contact link of a
robot, evaluated at whatever configurations the bias reservoir holds at the end.

Joint values are the robot's model-joint values (n, len(robot.joint_names)), rad or m; poses are
world rotations (n, 3, 3) and translations (n, 3), metres.
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from lcest.robot import RobotModel

FloatArray = NDArray[np.float64]


class JointMotion:
    """Link poses of a set of samples with every sample's joint values shifted.

    ``values`` (n, len(robot.joint_names)) are the samples' joint values and ``q`` (n, nq) their
    pinocchio configurations; give either (the other is derived; both when the caller has them,
    so the unshifted poses are exactly the caller's).
    """

    def __init__(
        self, robot: RobotModel, values: FloatArray | None = None, q: FloatArray | None = None
    ) -> None:
        if values is None and q is None:
            raise ValueError("JointMotion needs the joint values or the configurations")
        self.robot = robot
        self._values = values
        self._q = q

    @cached_property
    def values(self) -> FloatArray:
        """The samples' joint values (n, len(robot.joint_names)), rad or m."""
        if self._values is not None:
            return self._values
        assert self._q is not None
        return self.robot.joint_values_from_q(self._q)

    @cached_property
    def q(self) -> FloatArray:
        """The samples' pinocchio configurations (n, nq)."""
        if self._q is not None:
            return self._q
        return self.robot.q_from_joint_values(self.values)

    def moving(self, link: str) -> tuple[str, ...]:
        """The logged joints whose motion moves ``link`` (robot joint order)."""
        return self.robot.joints_moving(link)

    def poses(
        self, link: str, shifts: Mapping[str, float] | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """World rotation (n, 3, 3) and translation (n, 3) of ``link`` with joint ``name``
        shifted by ``shifts[name]`` (rad, or m for a prismatic joint) in every sample."""
        if not shifts:
            return self.robot.frame_poses(link, self.q)
        values = self.values.copy()
        for name, shift in shifts.items():
            values[:, self.robot.joint_names.index(name)] += shift
        return self.robot.frame_poses(link, self.robot.q_from_joint_values(values))


class LinkMotion:
    """One link of a robot as the estimate's bias correction sees it: which joints move it
    (``moving``, columns of ``robot.joint_names``) and its poses at given configurations, as is
    or with one joint shifted (`JointMotion` at those configurations)."""

    def __init__(self, robot: RobotModel, link: str) -> None:
        self.robot = robot
        self.link = link
        self.moving: tuple[int, ...] = tuple(
            robot.joint_names.index(name) for name in robot.joints_moving(link)
        )

    def poses(self, q: FloatArray) -> tuple[FloatArray, FloatArray]:
        """World rotations (n, 3, 3) and translations (n, 3) of the link."""
        return JointMotion(self.robot, q=q).poses(self.link)

    def shifted_configurations(self, q: FloatArray, joint: int, step: float) -> FloatArray:
        """Configurations ``q`` (n, nq) with joint ``joint`` (column of ``robot.joint_names``)
        ``step`` higher (rad or m)."""
        values = JointMotion(self.robot, q=q).values.copy()
        values[:, joint] += step
        return self.robot.q_from_joint_values(values)

    def shifted_poses(self, q: FloatArray, joint: int, step: float) -> tuple[FloatArray, FloatArray]:
        """`poses` with joint ``joint`` (column of ``robot.joint_names``) ``step`` higher."""
        return JointMotion(self.robot, q=q).poses(self.link, {self.robot.joint_names[joint]: step})
