"""What a contact estimate means for force control at the link (the paper's own experiment).

Model (static, stated once here and in the README):

* The robot is at rest at one configuration ``q`` (gravity compensated: the torques below are
  on top of whatever holds the arm up), touching the environment at one point of the contact
  link.  The contact is a point contact without friction torque: it transmits a force, no moment.
* To apply the force ``F`` (world frame, newtons, the force the link exerts on the environment)
  at a link point ``p``, an open-loop controller commands ``tau = J(p)^T F``, where ``J(p)`` is the
  translational Jacobian (3 x joints, world axes) of the point ``p`` fixed to the link:
  pinocchio's frame Jacobian, ``LOCAL_WORLD_ALIGNED``, of a frame placed at ``p`` on the link.
* When the contact is really at another link point ``p'``, the environment's reaction there is
  the only thing that balances ``tau``: ``J(p')^T F_actual = tau``.  With three independent
  joints moving the link this has one solution; with more it is over-determined (the arm would
  move in the null space, the torque not balanced is reported as ``residual_torque``), with fewer
  under-determined; in every case ``F_actual`` is the least-squares (minimum-norm) solution
  ``pinv(J(p')^T) tau``.
* The force error is ``|F_actual - F| / |F|``.

For an estimate, ``p`` is its link point and ``p'`` ranges over the 95 % ellipsoid of the
environment point's covariance (world frame), each environment point seen from the link at ``q``
and projected onto the shape (an edge only moves the contact along itself, a face within itself;
a robot point shape does not move at all).  The worst case is the largest error over the
ellipsoid's surface (a deterministic set of points plus the linearised worst direction); the rms
is over the Gaussian truncated to the ellipsoid (a fixed-seed sample).
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from lcest import units
from lcest.errors import LcestError, ModelError, Setting, spell
from lcest.shapes import Box, Capsule, ContactSpec, Edge, Face, Mesh, Point, Sphere

if TYPE_CHECKING:
    from lcest.estimate import EstimateOptions
    from lcest.geometry import Geometry
    from lcest.jointlog import JointLog
    from lcest.results import ContactEstimate, LogEstimate
    from lcest.robot import RobotModel

FloatArray = NDArray[np.float64]

#: The probability mass of the position ellipsoid the force error is taken over.
CONFIDENCE = 0.95
#: Points on the ellipsoid's surface searched for the worst case (a Fibonacci lattice).
SURFACE_POINTS = 2000
#: Draws of the truncated Gaussian for the rms (fixed seed: the figure is reproducible).
RMS_DRAWS = 4000
RMS_SEED = 2007
#: An edge whose line passes this close (m) to the link frame origin has no outward side.
_NORMAL_FLOOR = 1e-9


@dataclass(frozen=True)
class ImpactRequest:
    """``estimate --force``: the commanded force and where in the window to evaluate it.

    ``direction`` is a world-frame unit vector, or None for the contact normal; ``at_s`` is
    seconds from the log's first sample (None: the window's last sample).
    """

    force: float  # newtons, > 0
    direction: tuple[float, float, float] | None = None
    at_s: float | None = None


@dataclass(frozen=True)
class ForceError:
    """The force error the position uncertainty implies, as fractions of the commanded force."""

    worst: float
    rms: float
    worst_point: FloatArray  # world frame, m: the environment point of the worst case
    confidence: float = CONFIDENCE

    def to_json(self) -> dict[str, Any]:
        return {
            "confidence": self.confidence,
            "worst": float(self.worst),
            "rms": float(self.rms),
            "worst_point": [float(v) for v in self.worst_point],
        }


@dataclass(frozen=True)
class ContactImpact:
    """Joint torques for a commanded force at the estimated link point, and their error.

    ``jacobian`` is (3, joints) in world axes at ``point``; ``torques`` per joint of
    ``joint_names`` (N m for revolute joints, N for prismatic ones).
    """

    time_s: float  # s from the log's first sample
    sample: int  # index of the configuration in the window used
    joint_names: tuple[str, ...]
    joint_values: FloatArray  # rad or m
    link_point: FloatArray  # link frame, m
    point: FloatArray  # world frame, m: the link point at this configuration
    force: FloatArray  # world frame, N
    direction_source: str
    jacobian: FloatArray
    torques: FloatArray
    force_error: ForceError | None
    note: str = ""

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "model": "static point contact, gravity compensated: tau = J^T F",
            "time": float(self.time_s),
            "sample": int(self.sample),
            "joint_names": list(self.joint_names),
            "joint_values": [float(v) for v in self.joint_values],
            "link_point": [float(v) for v in self.link_point],
            "point": [float(v) for v in self.point],
            "force": [float(v) for v in self.force],
            "force_magnitude": float(np.linalg.norm(self.force)),
            "force_direction_source": self.direction_source,
            "jacobian": [[float(v) for v in row] for row in self.jacobian],
            "torques": [float(v) for v in self.torques],
            "force_error": None if self.force_error is None else self.force_error.to_json(),
        }
        if self.note:
            out["note"] = self.note
        return out

    def lines(self) -> list[str]:
        """Lines for the human table (under the contact's block)."""
        magnitude = float(np.linalg.norm(self.force))
        torques = ", ".join(f"{n} {t:+.3g}" for n, t in zip(self.joint_names, self.torques))
        lines = [
            f"    impact        {magnitude:g} N along {units.vector(self.force / magnitude, digits=3)} "
            f"({self.direction_source}) at t = {self.time_s:.3f} s",
            f"    torques       {torques} (N m; N for prismatic joints)",
        ]
        if self.force_error is not None:
            lines.append(
                f"    force error   {100 * self.force_error.worst:.3g} % worst, "
                f"{100 * self.force_error.rms:.3g} % rms over the {100 * CONFIDENCE:g} % position "
                "ellipsoid"
            )
        if self.note:
            lines.append(f"    impact note   {self.note}")
        return lines


@dataclass(frozen=True)
class AssumedComparison:
    """`compare_assumed`: an open-loop controller that assumes the contact at ``assumed_point``."""

    log: str
    contact: str
    assumed_point: FloatArray  # world frame, m
    assumed_link_point: FloatArray  # the same point fixed to the link, link frame, m
    offset: float  # m, from the estimated contact point at the configuration
    force: FloatArray  # commanded, world, N
    actual_force: FloatArray  # what the contact at the estimated point receives, world, N
    force_error: float  # |actual - commanded| / |commanded|
    residual_torque: float  # |J_est^T F_actual - tau|, N m: torque the contact cannot balance
    estimate: ContactImpact

    def to_json(self) -> dict[str, Any]:
        return {
            "log": self.log,
            "contact": self.contact,
            "assumed_point": [float(v) for v in self.assumed_point],
            "assumed_link_point": [float(v) for v in self.assumed_link_point],
            "offset": float(self.offset),
            "force": [float(v) for v in self.force],
            "actual_force": [float(v) for v in self.actual_force],
            "force_error": float(self.force_error),
            "residual_torque": float(self.residual_torque),
            "estimate": self.estimate.to_json(),
        }

    def lines(self) -> list[str]:
        """The human report of ``lcest impact``."""
        own = self.estimate.force_error
        magnitude = float(np.linalg.norm(self.force))
        lines = [
            f"{self.log}: {self.contact}",
            f"  assumed point   {units.vector(self.assumed_point, digits=5)} m (world), "
            f"{self.offset * 1000:.1f} mm from the estimated contact",
            f"  commanded       {magnitude:g} N along {units.vector(self.force / magnitude, digits=3)}",
            f"  received        {units.vector(self.actual_force, digits=3)} N at the estimated point",
            f"  force error     {100 * self.force_error:.3g} % with the assumed point",
        ]
        if own is not None:
            lines.append(
                f"  with estimate   {100 * own.worst:.3g} % worst, {100 * own.rms:.3g} % rms over "
                f"its {100 * own.confidence:g} % position ellipsoid"
            )
        elif self.estimate.note:
            lines.append(f"  with estimate   {self.estimate.note}")
        if self.residual_torque > 1e-9 * max(1.0, magnitude):
            lines.append(f"  unbalanced      {self.residual_torque:.3g} N m of torque the contact "
                         "cannot balance (the arm would move)")
        return lines


# ------------------------------------------------------------------------------- kinematics
def point_jacobian(
    robot: RobotModel, q: FloatArray, link: str, link_point: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Translational and angular Jacobians (3, joints) of ``link_point`` fixed to ``link``.

    Pinocchio's frame Jacobian in ``LOCAL_WORLD_ALIGNED`` (world axes, at the point) of an
    operational frame added at ``link_point`` (link frame, m) to a copy of the model; ``q`` is
    one pinocchio configuration (nq,).  Columns follow ``robot.joint_names`` (a mimic joint's
    motion is in its master's column).
    """
    import pinocchio as pin

    model = pin.Model(robot.model)
    parent = robot.frame_id(link)
    frame = model.frames[parent]
    placement = frame.placement * pin.SE3(np.eye(3), np.asarray(link_point, dtype=np.float64))
    added = model.addFrame(
        pin.Frame("lcest_contact_point", frame.parentJoint, parent, placement,
                  pin.FrameType.OP_FRAME)
    )
    data = model.createData()
    pin.computeJointJacobians(model, data, np.asarray(q, dtype=np.float64))
    pin.updateFramePlacements(model, data)
    full = np.array(pin.getFrameJacobian(model, data, added, pin.LOCAL_WORLD_ALIGNED))
    columns = _velocity_columns(robot)
    return full[:3, columns], full[3:, columns]


def _velocity_columns(robot: RobotModel) -> list[int]:
    """The velocity index of each joint of ``robot.joint_names`` (one column each)."""
    model = robot.model
    columns = []
    for name in robot.joint_names:
        joint = model.joints[int(model.getJointId(name))]
        if joint.nv != 1:
            raise ModelError(robot.source, f"joint {name} has {joint.nv} velocity dofs; expected 1")
        columns.append(int(joint.idx_v))
    return columns


def shifted_jacobians(
    linear: FloatArray, angular: FloatArray, offsets: FloatArray
) -> FloatArray:
    """Jacobians (m, 3, joints) of the link points ``offsets`` (m, 3; world, m) away from the
    point of ``linear``/``angular`` (`point_jacobian`): v' = v + w x offset (rigid link)."""
    # column k: linear[:, k] + angular[:, k] x offset
    crossed = np.cross(angular.T[None, :, :], offsets[:, None, :])  # (m, joints, 3)
    return linear[None, :, :] + crossed.transpose(0, 2, 1)


def actual_forces(jacobians: FloatArray, torques: FloatArray) -> FloatArray:
    """Least-squares contact forces (m, 3) balancing ``torques`` through each ``J^T`` (m, 3, n)."""
    pinv = np.linalg.pinv(np.transpose(jacobians, (0, 2, 1)))  # (m, 3, n)
    return np.einsum("mkn,n->mk", pinv, torques)


# ------------------------------------------------------------------------- the contact normal
def normal_defined(spec: ContactSpec) -> bool:
    """Whether `contact_normal` gives a direction for this contact (else --force-direction)."""
    shape = spec.shape
    if spec.environment == "plane":
        return isinstance(shape, Point)
    if spec.environment != "point":
        return False
    if isinstance(shape, Edge):
        return bool(np.linalg.norm(_edge_offset(shape)) > _NORMAL_FLOOR)
    return isinstance(shape, (Face, Capsule, Sphere, Box, Mesh))


def direction_required(spec: ContactSpec) -> bool:
    """Whether ``estimate --force`` needs ``--force-direction`` for this contact: it gets an
    impact (an environment point, or a robot point on a plane) but its shape defines no normal."""
    gets_impact = spec.environment == "point" or (
        spec.environment == "plane" and isinstance(spec.shape, Point)
    )
    return gets_impact and not normal_defined(spec)


def _edge_offset(shape: Edge) -> FloatArray:
    """The edge line's offset from the link frame origin, normal to the edge (link frame)."""
    u = shape.direction
    return np.asarray(shape.point - (shape.point @ u) * u, dtype=np.float64)


def contact_normal(
    spec: ContactSpec,
    estimate: ContactEstimate,
    link_point: FloatArray,
    rotation: FloatArray,
    translation: FloatArray,
) -> tuple[FloatArray, str] | None:
    """The direction (world, unit) in which the link pushes the environment, and its words.

    Edge: normal to the edge, from the link frame origin's foot on the edge's normal plane
    through the edge (the link body lies on the origin's side).  Face: its outward normal.
    Solid shapes: the outward surface normal at the link point.  Robot point on a plane: the
    plane normal, pointing from the link frame origin's side into the plane.  None where the
    shape defines no normal (a point against a point, a line environment, an edge through the
    link frame origin).
    """
    if not normal_defined(spec):
        return None
    shape = spec.shape
    if spec.environment == "plane":
        assert estimate.plane is not None
        normal, offset = estimate.plane
        side = float(normal @ translation - offset)
        return (normal if side <= 0 else -normal), "plane normal, into the plane"
    if isinstance(shape, Edge):
        local = _edge_offset(shape)
        words = "normal to the edge, outward from the link axis"
    elif isinstance(shape, Face):
        local, words = shape.normal, "face outward normal"
    else:
        from lcest.nonlinear import shape_distance

        local = shape_distance(shape, np.asarray(link_point, dtype=np.float64)[None, :])[1][0]
        words = f"{shape.type} outward surface normal at the link point"
        if not np.all(np.isfinite(local)) or np.linalg.norm(local) < _NORMAL_FLOOR:
            return None
    world = rotation @ local
    return world / np.linalg.norm(world), words


def contact_link_point(
    spec: ContactSpec,
    estimate: ContactEstimate,
    rotation: FloatArray | None = None,
    translation: FloatArray | None = None,
) -> FloatArray | None:
    """The estimated contact point in the link frame (m), None where the estimate gives none.

    With the link's pose at one configuration (``rotation``, ``translation``: link -> world) and
    an environment point estimated, the point where the link touches it there: the environment
    point seen from the link, projected onto the shape (a sliding contact moves along an edge
    during the sweep, so this differs from ``estimate.link_point``, the mean over the samples).
    Without a pose: ``estimate.link_point`` (or a robot point shape's point).
    """
    if isinstance(spec.shape, Point):
        return np.asarray(spec.shape.point, dtype=np.float64)
    if rotation is not None and translation is not None and estimate.position is not None \
            and estimate.link_point is not None:
        seen = rotation.T @ (np.asarray(estimate.position, dtype=np.float64) - translation)
        return np.asarray(project_on_shape(spec, seen[None, :])[0], dtype=np.float64)
    if estimate.link_point is not None:
        return np.asarray(estimate.link_point, dtype=np.float64)
    return None


def project_on_shape(spec: ContactSpec, link_points: FloatArray) -> FloatArray:
    """Link-frame points (m, 3) moved onto the contact shape where the contact can be."""
    shape = spec.shape
    if isinstance(shape, Edge):
        along = (link_points - shape.point) @ shape.direction
        return shape.point + along[:, None] * shape.direction
    if isinstance(shape, Face):
        height = (link_points - shape.point) @ shape.normal
        return link_points - height[:, None] * shape.normal
    if isinstance(shape, Point):
        return np.repeat(np.asarray(shape.point, dtype=np.float64)[None, :], len(link_points), 0)
    from lcest.nonlinear import shape_distance

    return shape_distance(shape, link_points)[2]


# ------------------------------------------------------------------------- the error itself
def ellipsoid_radius(confidence: float = CONFIDENCE, dims: int = 3) -> float:
    """Mahalanobis radius of the ``confidence`` ellipsoid of a ``dims``-D Gaussian."""
    from scipy.stats import chi2

    return float(np.sqrt(chi2.ppf(confidence, dims)))


def _fibonacci_sphere(count: int) -> FloatArray:
    """``count`` nearly uniform unit vectors (a deterministic Fibonacci lattice)."""
    index = np.arange(count) + 0.5
    z = 1.0 - 2.0 * index / count
    phi = index * math.pi * (3.0 - math.sqrt(5.0))
    r = np.sqrt(1.0 - z * z)
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def _square_root(covariance: FloatArray) -> FloatArray:
    values, vectors = np.linalg.eigh(0.5 * (covariance + covariance.T))
    return np.asarray(vectors * np.sqrt(np.clip(values, 0.0, None)), dtype=np.float64)


def uncertainty_force_error(
    spec: ContactSpec,
    link_point: FloatArray,
    covariance: FloatArray,
    rotation: FloatArray,
    linear: FloatArray,
    angular: FloatArray,
    force: FloatArray,
) -> ForceError:
    """`ForceError` of commanding ``force`` at ``link_point`` when the environment point lies
    anywhere in the 95 % ellipsoid of ``covariance`` (world, m^2) about the estimate.

    ``rotation`` is the link's orientation at the configuration, ``linear``/``angular`` the
    `point_jacobian` of ``link_point`` there.  ``worst_point`` is the worst case's shift of the
    environment point (world, m), which `contact_impact` turns into the point itself.
    """
    torques = linear.T @ force
    root = _square_root(covariance)
    radius = ellipsoid_radius()

    def received(world_shifts: FloatArray) -> FloatArray:
        """Forces (m, 3) the contact receives when the environment point is shifted so."""
        moved = project_on_shape(spec, link_point + world_shifts @ rotation)  # R^T shift, rows
        offsets = (moved - link_point) @ rotation.T  # back to world axes
        return actual_forces(shifted_jacobians(linear, angular, offsets), torques)

    def errors(world_shifts: FloatArray) -> FloatArray:
        return np.linalg.norm(received(world_shifts) - force, axis=1) / np.linalg.norm(force)

    # the linearised map d(received force)/d(shift) gives the surface's worst direction
    step = 1e-6
    actual = received(np.vstack([np.eye(3) * step, -np.eye(3) * step]))
    gain = ((actual[:3] - actual[3:]) / (2 * step)).T  # (3 force, 3 shift)
    _, _, vt = np.linalg.svd(gain @ root)
    surface = np.vstack([_fibonacci_sphere(SURFACE_POINTS), vt[0], -vt[0]])
    shifts = radius * surface @ root.T
    worst_errors = errors(shifts)
    k = int(np.argmax(worst_errors))
    rng = np.random.default_rng(RMS_SEED)
    draws = rng.standard_normal((RMS_DRAWS, 3))
    inside = draws[np.einsum("ij,ij->i", draws, draws) <= radius**2]
    rms_errors = errors(inside @ root.T)
    return ForceError(
        worst=float(worst_errors[k]),
        rms=float(np.sqrt(np.mean(rms_errors**2))),
        worst_point=np.asarray(shifts[k], dtype=np.float64),
    )


def contact_impact(
    spec: ContactSpec,
    estimate: ContactEstimate,
    robot: RobotModel,
    joint_values: FloatArray,
    request: ImpactRequest,
    *,
    time_s: float,
    sample: int,
) -> ContactImpact | None:
    """The `ContactImpact` of one contact estimate at one configuration (``joint_values``, in
    ``robot.joint_names`` order); None when the estimate gives no link point.

    Raises `LcestError` when the force direction is neither given nor defined by the shape.
    """
    q = robot.q_from_joint_values(np.asarray(joint_values, dtype=np.float64)[None, :])
    rotations, translations = robot.frame_poses(spec.link, q)
    rotation, translation = rotations[0], translations[0]
    link_point = contact_link_point(spec, estimate, rotation, translation)
    if link_point is None:
        return None
    if request.direction is not None:
        direction = np.asarray(request.direction, dtype=np.float64)
        direction = direction / np.linalg.norm(direction)
        source = "given"
    else:
        found = contact_normal(spec, estimate, link_point, rotation, translation)
        if found is None:
            raise LcestError(None, [f"contact {spec.name}: a {spec.shape.type} against a "
                             f"{spec.environment} defines no contact normal; give ",
                             Setting("direction", "x,y,z")])
        direction, source = found
    force = request.force * direction
    linear, angular = point_jacobian(robot, q[0], spec.link, link_point)
    torques = linear.T @ force
    error: ForceError | None = None
    note = ""
    if isinstance(spec.shape, Point):
        error = ForceError(worst=0.0, rms=0.0, worst_point=rotation @ link_point + translation)
        note = ("a robot point shape fixes the contact point on the link; the estimate's "
                "uncertainty does not move it")
    elif not estimate.identifiable:
        note = f"no force error: {estimate.identifiability}"
    elif estimate.position is None or not np.all(np.isfinite(estimate.covariance)):
        note = "no force error: the estimate has no finite position covariance"
    else:
        covariance = np.asarray(estimate.covariance, dtype=np.float64)
        error = uncertainty_force_error(
            spec, link_point, covariance, rotation, linear, angular, force
        )
        error = replace(error, worst_point=np.asarray(estimate.position) + error.worst_point)
    return ContactImpact(
        time_s=time_s,
        sample=sample,
        joint_names=robot.joint_names,
        joint_values=np.asarray(joint_values, dtype=np.float64),
        link_point=link_point,
        point=rotation @ link_point + translation,
        force=force,
        direction_source=source,
        jacobian=linear,
        torques=torques,
        force_error=error,
        note=note,
    )


def force_error_at(
    spec: ContactSpec, robot: RobotModel, estimate: ContactEstimate, environment_point: FloatArray
) -> float:
    """The force error of ``estimate.impact``'s torques when the environment point really is
    ``environment_point`` (world, m): the contact there (seen from the link at the impact's
    configuration, projected onto the shape) receives ``pinv(J_true^T) tau``.  For checking a
    predicted `ForceError` against a known truth (simulations, a measured point)."""
    impact = estimate.impact
    if impact is None:
        raise ValueError(spell(f"contact {spec.name} has no impact (estimate with ",
                               Setting("impact"), ")"))
    q = robot.q_from_joint_values(impact.joint_values[None, :])
    rotations, translations = robot.frame_poses(spec.link, q)
    at_truth = replace(estimate, position=np.asarray(environment_point, dtype=np.float64))
    true_point = contact_link_point(spec, at_truth, rotations[0], translations[0])
    if true_point is None:
        raise ValueError(f"contact {spec.name} has no contact point on the link")
    true_jacobian, _ = point_jacobian(robot, q[0], spec.link, true_point)
    received = actual_forces(true_jacobian[None], impact.torques)[0]
    return float(np.linalg.norm(received - impact.force) / np.linalg.norm(impact.force))


# ------------------------------------------------------------------------------ per log
def configuration_at(
    path: str | os.PathLike[str], geometry: Geometry, options: EstimateOptions,
    at_s: float | None, *, chunk_messages: int | None = None,
) -> tuple[FloatArray, float, int]:
    """Joint values (robot.joint_names order), time (s from log start) and window index of the
    window's sample nearest ``at_s`` (None: its last sample); `LcestError` if ``at_s`` is
    outside the window.

    The log is streamed chunk by chunk (`lcest.formats.iter_log_chunks`) keeping one candidate
    sample, so memory stays bounded like the streamed estimate's.
    """
    from lcest.formats import CHUNK_SAMPLES, WholeReadRequired, iter_log_chunks, read_log

    def chunks() -> Iterator[JointLog]:
        try:
            yield from iter_log_chunks(path, options.read,
                                       chunk_messages=chunk_messages or CHUNK_SAMPLES)
        except WholeReadRequired:
            raise _Restart from None

    try:
        return _nearest_sample(path, geometry, options, at_s, chunks())
    except _Restart:
        return _nearest_sample(path, geometry, options, at_s, iter([read_log(path, options.read)]))


class _Restart(Exception):
    """The chunked read found it needs the whole log: start over with `read_log`."""


def _nearest_sample(
    path: str | os.PathLike[str], geometry: Geometry, options: EstimateOptions,
    at_s: float | None, chunks: Iterator[JointLog],
) -> tuple[FloatArray, float, int]:
    origin: int | None = None
    best: tuple[float, float, int, JointLog] | None = None  # (distance, time, index, sample)
    seen = 0
    first_time = last_time = math.nan
    for chunk in chunks:
        if len(chunk) == 0:
            continue
        if origin is None:
            origin = int(chunk.stamps_ns[0])
        window = chunk.window(options.start_s, options.end_s, origin_ns=origin)
        if len(window) == 0:
            continue
        times = (window.stamps_ns - origin).astype(np.float64) * 1e-9
        if seen == 0:
            first_time = float(times[0])
        last_time = float(times[-1])
        k = len(window) - 1 if at_s is None else int(np.argmin(np.abs(times - at_s)))
        distance = 0.0 if at_s is None else abs(float(times[k]) - at_s)
        if best is None or distance <= best[0]:
            best = (distance, float(times[k]), seen + k, window.take(np.array([k])))
        seen += len(window)
    if best is None:
        raise LcestError(path, ["no samples in the window for ", Setting("force")])
    if at_s is not None and not first_time - 1e-9 <= at_s <= last_time + 1e-9:
        raise LcestError(path, [Setting("at_s", at_s), " s is outside the window used "
                                f"({first_time:.3f} to {last_time:.3f} s from the log start)"])
    robot = geometry.require_robot()
    q = geometry.configurations(best[3], options.contact)  # only the needed joints required
    return robot.joint_values_from_q(q)[0], best[1], best[2]


def with_impacts(
    result: LogEstimate, path: str | os.PathLike[str], geometry: Geometry,
    options: EstimateOptions, *, chunk_messages: int | None = None,
) -> LogEstimate:
    """``result`` with every contact's ``impact`` for ``options.impact`` (a warning for a
    contact without a link point)."""
    request = options.impact
    assert request is not None
    values, time_s, sample = configuration_at(path, geometry, options, request.at_s,
                                              chunk_messages=chunk_messages)
    robot = geometry.require_robot()
    contacts = []
    warnings = list(result.warnings)
    for estimate in result.contacts:
        spec = geometry.contact(estimate.name)
        try:
            impact = contact_impact(spec, estimate, robot, values, request,
                                    time_s=time_s, sample=sample)
        except LcestError as exc:
            raise LcestError(path, exc.parts) from None
        if impact is None:
            warnings.append(f"contact {spec.name}: no impact: a {spec.shape.type} against a "
                            f"{spec.environment} gives no contact point on the link")
        contacts.append(replace(estimate, impact=impact))
    return replace(result, contacts=tuple(contacts), warnings=tuple(warnings))


def estimate_with_impact(
    path: str | os.PathLike[str], geometry: Geometry, options: EstimateOptions,
    chunk_messages: int,
) -> LogEstimate:
    """`lcest.estimate.estimate_log` and then `with_impacts` (``options.impact`` is set)."""
    from lcest.estimate import estimate_log

    result = estimate_log(path, geometry, replace(options, impact=None),
                          chunk_messages=chunk_messages)
    return with_impacts(result, path, geometry, options, chunk_messages=chunk_messages)


# ------------------------------------------------------------------- an assumed contact point
def compare_assumed(
    geometry: Geometry,
    document: dict[str, Any],
    assumed_point: FloatArray,
    *,
    source: str,
    force: float | None = None,
    log_name: str | None = None,
    contact_name: str | None = None,
) -> AssumedComparison:
    """The force error of an open-loop controller that assumes the contact at ``assumed_point``
    (world, m) while it is at the estimate's link point.

    ``document`` is an estimate JSON report made with ``--force`` (its ``impact`` gives the
    configuration and the commanded force; ``force`` rescales the latter); ``source`` names the
    file in errors.  The controller's torques are ``J(assumed)^T F``; the contact receives
    ``pinv(J(estimate)^T) tau``.
    """
    entry, contact = _pick(document, source, log_name, contact_name)
    impact = contact.get("impact")
    if not isinstance(impact, dict):
        raise LcestError(source, [f"contact {contact.get('name')} of {entry.get('log')} has no "
                                  "impact; make the report with lcest estimate ",
                                  Setting("impact", "N")])
    robot = geometry.require_robot()
    spec = geometry.contact(str(contact.get("name")))
    try:
        names = tuple(str(n) for n in impact["joint_names"])
        values = np.asarray(impact["joint_values"], dtype=np.float64)
        link_point = np.asarray(impact["link_point"], dtype=np.float64)
        commanded = np.asarray(impact["force"], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as exc:
        raise LcestError(source, f"impact of contact {spec.name} is malformed ({exc})") from None
    if names != robot.joint_names or values.shape != (len(names),) or link_point.shape != (3,) \
            or commanded.shape != (3,) or not np.all(np.isfinite(values)):
        raise LcestError(source, f"impact of contact {spec.name} does not match robot "
                         f"{robot.name} of {geometry.path} (joints {', '.join(robot.joint_names)})")
    if force is not None:
        commanded = commanded / np.linalg.norm(commanded) * force
    q = robot.q_from_joint_values(values[None, :])
    rotations, translations = robot.frame_poses(spec.link, q)
    rotation, translation = rotations[0], translations[0]
    assumed_link = rotation.T @ (np.asarray(assumed_point, dtype=np.float64) - translation)
    assumed_linear, _ = point_jacobian(robot, q[0], spec.link, assumed_link)
    true_linear, _ = point_jacobian(robot, q[0], spec.link, link_point)
    torques = assumed_linear.T @ commanded
    actual = actual_forces(true_linear[None], torques)[0]
    estimate = _estimate_from_json(contact, spec, source)
    unit = commanded / np.linalg.norm(commanded)
    own = contact_impact(
        spec, estimate, robot, values,
        ImpactRequest(float(np.linalg.norm(commanded)),
                      (float(unit[0]), float(unit[1]), float(unit[2]))),
        time_s=float(impact.get("time", 0.0)), sample=int(impact.get("sample", 0)),
    )
    assert own is not None
    own = replace(own, direction_source=str(impact.get("force_direction_source", "given")))
    return AssumedComparison(
        log=str(entry.get("log")),
        contact=spec.name,
        assumed_point=np.asarray(assumed_point, dtype=np.float64),
        assumed_link_point=assumed_link,
        offset=float(np.linalg.norm(rotation @ (assumed_link - link_point))),
        force=commanded,
        actual_force=actual,
        force_error=float(np.linalg.norm(actual - commanded) / np.linalg.norm(commanded)),
        residual_torque=float(np.linalg.norm(true_linear.T @ actual - torques)),
        estimate=own,
    )


def _pick(
    document: dict[str, Any], source: str, log_name: str | None, contact_name: str | None
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The one (result, contact) of an estimate report the options select."""
    results = document.get("results") if isinstance(document, dict) else None
    if not isinstance(results, list):
        raise LcestError(source, "not an lcest estimate report (no results list)")
    chosen = []
    for entry in results:
        if not isinstance(entry, dict) or entry.get("error") is not None:
            continue
        if log_name is not None and entry.get("log") != log_name \
                and Path(str(entry.get("log"))).name != log_name:
            continue
        for contact in entry.get("contacts") or []:
            if isinstance(contact, dict) and contact_name in (None, contact.get("name")):
                chosen.append((entry, contact))
    if len(chosen) != 1:
        pairs = ", ".join(f"{e.get('log')}:{c.get('name')}" for e, c in chosen) or "none"
        raise LcestError(source, [f"{len(chosen)} log contacts match (choose one with ",
                                  Setting("log_name"), " and ", Setting("contact_name"),
                                  f"): {pairs}"])
    return chosen[0]


def _estimate_from_json(contact: dict[str, Any], spec: ContactSpec, source: str) -> ContactEstimate:
    """The parts of a `ContactEstimate` the force error needs, read back from its JSON (the
    fields it does not need are placeholders: this object is not reported)."""
    from lcest.results import ContactEstimate

    try:
        position = contact.get("position")
        plane = contact.get("plane")
        covariance = np.array(
            [[math.inf if v is None else float(v) for v in row] for row in contact["covariance"]]
        )
        estimate = ContactEstimate(
            name=spec.name, link=spec.link, environment=spec.environment,
            shape_type=spec.shape.type, samples_used=int(contact.get("samples_used", 0)),
            covariance=covariance, std=np.sqrt(np.clip(np.diag(covariance), 0, None)),
            parameter_names=tuple(contact.get("parameters", ())),
            rms_residual=0.0, sigma=0.0, sigma_source="given", condition=0.0,
            eigenvalues=np.zeros(3), weak_direction=np.zeros(3), weak_std=0.0,
            identifiable=bool(contact["identifiable"]),
            identifiability=str(contact.get("identifiability", "")),
            position=None if position is None else np.asarray(position, dtype=np.float64),
            plane=None if plane is None else (np.asarray(plane["normal"], dtype=np.float64),
                                              float(plane["offset"])),
            link_point=None if contact.get("link_point") is None
            else np.asarray(contact["link_point"], dtype=np.float64),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise LcestError(source, f"contact {spec.name} is malformed ({exc})") from None
    return estimate


# ------------------------------------------------------------------------------- URDF frames
def contact_frames_urdf(
    geometry: Geometry, result: LogEstimate, source_text: str, source: str
) -> tuple[str, list[str]]:
    """``source_text`` (the robot's URDF) with a fixed ``contact_NAME`` link per contact of
    ``result`` that has a link point, attached to the contact link at it.

    The frame's z axis is the contact normal where the shape defines one in the link frame
    (edge, face, solid shapes), its x axis along an edge; identity orientation otherwise.  The
    elements are inserted as text before ``</robot>``, so the source's comments, namespaces and
    layout stay as they were.  Returns the text and warnings for contacts left out.
    """
    import xml.etree.ElementTree as ET

    from lcest.geometry import matrix_rpy

    root = ET.fromstring(source_text)
    taken = {el.get("name") for el in root.iter() if el.tag in ("link", "joint")}
    blocks: list[str] = []
    warnings: list[str] = []
    for estimate in result.contacts:
        spec = geometry.contact(estimate.name)
        link_point = contact_link_point(spec, estimate)
        if link_point is None or not estimate.identifiable:
            why = "no link point" if link_point is None else estimate.identifiability
            warnings.append(f"contact {spec.name}: no frame written ({why})")
            continue
        link_name, joint_name = f"contact_{spec.name}", f"contact_{spec.name}_joint"
        for name in (link_name, joint_name):
            if name in taken:
                raise LcestError(source, f"the URDF already has a link or joint named {name}")
        rotation = frame_rotation(spec, link_point)
        xyz = " ".join(repr(float(v)) for v in link_point)
        rpy = " ".join(repr(float(v)) for v in matrix_rpy(rotation))
        parent_link = _urdf_link_of(root, spec.link, source)
        blocks.append(
            f'  <!-- contact {spec.name} estimated by lcest from {Path(result.log).name} -->\n'
            f'  <link name="{link_name}"/>\n'
            f'  <joint name="{joint_name}" type="fixed">\n'
            f'    <parent link="{parent_link}"/>\n'
            f'    <child link="{link_name}"/>\n'
            f'    <origin xyz="{xyz}" rpy="{rpy}"/>\n'
            f'  </joint>\n'
        )
    end = source_text.rfind("</robot>")
    if end < 0:
        # a prefixed root (<x:robot>): insert before its closing tag
        end = source_text.rfind("</")
    text = source_text[:end] + "".join(blocks) + source_text[end:]
    return text, warnings


def frame_rotation(spec: ContactSpec, link_point: FloatArray) -> FloatArray:
    """Rotation (link frame <- contact frame): z along the contact normal where the shape
    defines one in the link frame, x along an edge; the identity otherwise."""
    from lcest.shapes import perpendicular_basis

    shape = spec.shape
    normal: FloatArray | None = None
    if spec.environment == "point" and normal_defined(spec):
        if isinstance(shape, Edge):
            normal = _edge_offset(shape)
        elif isinstance(shape, Face):
            normal = shape.normal
        else:
            from lcest.nonlinear import shape_distance

            normal = shape_distance(shape, link_point[None, :])[1][0]
    if normal is None:
        return np.eye(3)
    z = normal / np.linalg.norm(normal)
    if isinstance(shape, Edge):
        x = shape.direction - (shape.direction @ z) * z
        x = x / np.linalg.norm(x)
    else:
        x = perpendicular_basis(z)[0]
    return np.column_stack([x, np.cross(z, x), z])


def _urdf_link_of(root: Any, link: str, source: str) -> str:
    """``link`` when it is a ``<link>`` of the URDF (a contact on a joint frame is refused: the
    link point is in that frame, and a fixed joint needs a link to hang from)."""
    names = {el.get("name") for el in root.iter() if el.tag == "link" or el.tag.endswith("}link")}
    if link in names:
        return link
    raise LcestError(source, f"{link} is not a <link> of the URDF; a contact frame needs a link "
                     "to attach to (name the contact's link in the geometry file)")


def write_contact_urdf(
    path: str | os.PathLike[str], geometry: Geometry, result: LogEstimate
) -> list[str]:
    """Write the robot's URDF plus the contact frames of ``result`` atomically; warnings."""
    from lcest.atomic import atomic_open
    from lcest.calib.report import robot_urdf_path

    urdf = robot_urdf_path(geometry)
    try:
        text = urdf.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise LcestError(urdf, f"cannot read the robot's URDF: {exc}") from None
    out, warnings = contact_frames_urdf(geometry, result, text, os.fspath(urdf))
    if not any(line.strip().startswith("<link name=\"contact_") for line in out.splitlines()):
        raise LcestError(path, "no contact has an identifiable link point; no URDF written")
    if geometry.robot_path is not None and _has_relative_mesh(text) and \
            Path(path).resolve().parent != urdf.resolve().parent:
        warnings.append(f"{urdf} names meshes by relative paths; {path} is in another folder, "
                        "so they resolve elsewhere (copy the meshes or use package:// URIs)")
    with atomic_open(path, "w", encoding="utf-8") as handle:
        handle.write(out)
    return warnings


def _has_relative_mesh(text: str) -> bool:
    import re

    return any(not name.startswith(("package://", "file://", "/"))
               for name in re.findall(r'<mesh\b[^>]*\bfilename="([^"]+)"', text))
