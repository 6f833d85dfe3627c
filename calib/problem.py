"""The joint calibration problem: shared shape parameters, per-log environment features, priors.

Unknowns (all offsets from a reference, see :mod:`lcest.calib.params`):

- per contact, its shape parameters (shared by every log);
- per contact and log, its environment feature (point, plane or line, world frame);
- optionally, per-joint encoder offsets shared across logs (radians, or metres for prismatic).

Residual rows, each divided by its standard deviation so that the sum of squares is the negative
log-posterior: every sample's distance (per contact sigma, after its whitening when one is set:
`CalibrationProblem.whiten`, :mod:`lcest.calib.whitening`), every reference point
(``(s - s_ref) / std``) and every prior (``offset / prior_std``: the ruler value and how far it may
be off).  The Jacobian is assembled block by block from the analytic per-pair Jacobians; joint
offsets are differentiated through the kinematics by central differences of the link poses.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Protocol

import numpy as np
from lcest.calib.params import EnvironmentModel, Parameter, ShapeModel
from lcest.calib.residuals import PAIRS, BlockPoses, block_residual
from numpy.typing import NDArray

from lcest.errors import SolverError

if TYPE_CHECKING:
    from lcest.motion import JointMotion

FloatArray = NDArray[np.float64]

#: Step for differentiating link poses with respect to joint offsets (rad): central differences
#: are accurate to ~h^2 = 1e-12 here, far below joint noise.
OFFSET_STEP = 1e-6


class JointKinematics(Protocol):
    """Link poses of one log as a function of joint encoder offsets (see calib.sessions)."""

    @property
    def joint_names(self) -> tuple[str, ...]:
        """The joints that carry an offset."""
        ...

    def poses(self, link: str, offsets: FloatArray) -> tuple[FloatArray, FloatArray]:
        """World rotation (n, 3, 3) and translation (n, 3) of ``link`` with ``offsets`` added."""
        ...


@dataclass(frozen=True)
class Session:
    """One log: the contact link's world poses per contact name, and optionally its kinematics.

    ``kinematics`` re-evaluates the poses with the calibrated joint offsets; ``motion`` (separate,
    over every joint moving a contact link) with shifted joint values, for the bias correction
    (`lcest.motion.JointMotion`, which `lcest.calib.bias` differentiates the residuals through).
    """

    log: str
    poses: Mapping[str, tuple[FloatArray, FloatArray]]
    kinematics: JointKinematics | None = None
    joint_axes: Mapping[str, Mapping[str, FloatArray]] | None = None  # contact -> joint -> axis
    motion: JointMotion | None = None
    times_s: FloatArray | None = None  # per sample, s from the first (where a residual jump is)


@dataclass(frozen=True)
class ReferencePoint:
    """An independently measured environment point of one contact in one log (world, metres)."""

    log: str
    contact: str
    point: FloatArray
    std: float


@dataclass(frozen=True)
class Slot:
    """Where one scalar unknown sits in the parameter vector, and what it belongs to."""

    index: int
    parameter: Parameter
    contact: str | None  # None for joint offsets
    log: str | None  # set for environment parameters
    group: str  # "shape" | "environment" | "joint_offset"

    @property
    def label(self) -> str:
        if self.group == "shape":
            return f"{self.contact}.{self.parameter.name}"
        if self.group == "environment":
            return f"{self.contact}@{self.log}.{self.parameter.name}"
        return f"joint_offset.{self.parameter.name}"


@dataclass(frozen=True)
class Block:
    """Residual rows of one contact in one log."""

    contact: int  # index into problem.shapes
    session: int  # index into problem.sessions
    env_slice: slice
    rows: slice
    components: int
    poses: BlockPoses


class CalibrationProblem:
    """Residuals and Jacobian of the whole calibration over the full parameter vector ``theta``.

    ``theta`` holds every minimal parameter (free or not); the driver optimises a subset through
    a selection matrix.  Residuals are weighted (dimensionless): samples by their contact's sigma,
    references by their std, priors by their prior std.
    """

    def __init__(
        self,
        shapes: Sequence[ShapeModel],
        sessions: Sequence[Session],
        environments: Mapping[tuple[int, int], EnvironmentModel],
        sigmas: Sequence[float],
        references: Sequence[ReferencePoint] = (),
        joint_offsets: Sequence[Parameter] = (),
        prior_free: Sequence[bool] | None = None,
    ) -> None:
        self.shapes = tuple(shapes)
        self.sessions = tuple(sessions)
        self.environments = dict(environments)
        self.sigmas = np.asarray(sigmas, dtype=np.float64)
        slots: list[Slot] = []
        self.shape_slices: list[slice] = []
        for shape in self.shapes:
            start = len(slots)
            for p in shape.parameters:
                slots.append(Slot(len(slots), p, shape.contact, None, "shape"))
            self.shape_slices.append(slice(start, len(slots)))
        self.blocks: list[Block] = []
        row = 0
        for c, shape in enumerate(self.shapes):
            for j, session in enumerate(self.sessions):
                env = self.environments[(c, j)]
                start = len(slots)
                for p in env.parameters():
                    slots.append(Slot(len(slots), p, shape.contact, session.log, "environment"))
                rotations, translations = session.poses[shape.contact]
                poses = BlockPoses.from_poses(rotations, translations)
                k = PAIRS[(shape.type, env.kind)][0]
                rows = slice(row, row + poses.count * k)
                row = rows.stop
                self.blocks.append(Block(c, j, slice(start, len(slots)), rows, k, poses))
        start = len(slots)
        for p in joint_offsets:
            slots.append(Slot(len(slots), p, None, None, "joint_offset"))
        self.offset_slice = slice(start, len(slots))
        self.slots = tuple(slots)
        self.sample_rows = row
        # References: three rows each, on the environment point of their block.
        self.reference_rows: list[tuple[slice, slice, EnvironmentModel, ReferencePoint]] = []
        by_key = {(self.shapes[b.contact].contact, self.sessions[b.session].log): b for b in self.blocks}
        for ref in references:
            block = by_key[(ref.contact, ref.log)]
            env = self.environments[(block.contact, block.session)]
            if env.kind != "point":  # the reference file loader refuses these with a file name
                raise SolverError(ref.log, f"contact {ref.contact}: a reference point needs a "
                                  f"point environment, not a {env.kind}")
            self.reference_rows.append((slice(row, row + 3), block.env_slice, env, ref))
            row += 3
        self.data_rows = row
        # Priors: one row per parameter that has a prior and may move.
        movable = [True] * len(slots) if prior_free is None else list(prior_free)
        self.prior_index = np.array(
            [s.index for s in slots if s.parameter.prior_std is not None and movable[s.index]],
            dtype=np.int64,
        )
        self.prior_std = np.array([slots[i].parameter.prior_std for i in self.prior_index], float)
        self.rows = row + self.prior_index.size
        self.projection: FloatArray | None = None
        self.anchor: FloatArray | None = None
        # per block, every sample's whitening matrix (n, k, k), dimensionless; None: none
        self.whitening: list[FloatArray] | None = None

    def whiten(self, matrices: Sequence[FloatArray] | None) -> None:
        """Weigh every sample's residual by its own matrix ``A_i`` (one (n, k, k) array per block,
        dimensionless: :mod:`lcest.calib.whitening` scales ``W_i^(1/2)`` to keep metres), before
        the contact's sigma divides it: the sum of squares is then ``sum r_i^T A_i^T A_i r_i /
        sigma^2``.  Held fixed while solving (the caller recomputes them between solves); kept
        by `with_sessions`, so the bias correction differentiates the same objective.  None
        switches it off."""
        if matrices is not None:
            matrices = [np.asarray(m, dtype=np.float64) for m in matrices]
            for b, m in zip(self.blocks, matrices, strict=True):
                if m.shape != (b.poses.count, b.components, b.components):
                    raise ValueError(f"whitening of shape {m.shape} for a block of "
                                     f"{b.poses.count} samples x {b.components} components")
        self.whitening = None if matrices is None else list(matrices)

    def whitened(self, block: int, values: FloatArray) -> FloatArray:
        """Block ``block``'s residuals (n, k) or their derivatives (n, k, ...) times its samples'
        whitening matrices (unchanged when there are none)."""
        if self.whitening is None:
            return values
        matrices = self.whitening[block]
        if values.ndim == 2:  # batched matmul: several times faster than einsum here
            return np.asarray(np.matmul(matrices, values[:, :, None])[:, :, 0], dtype=np.float64)
        flat = values.reshape(values.shape[0], values.shape[1], -1)
        return np.asarray(np.matmul(matrices, flat).reshape(values.shape), dtype=np.float64)

    def whitened_block_residuals(self, theta: FloatArray) -> list[FloatArray]:
        """`block_residuals` after each sample's whitening (metres, as the sigma measures them)."""
        return [self.whitened(j, r) for j, r in enumerate(self.block_residuals(theta))]

    def blind(self, projection: FloatArray | None, anchor: FloatArray | None = None) -> None:
        """Make the sample residuals blind to some parameter directions.

        The samples are evaluated at ``anchor + projection @ (theta - anchor)``: directions the
        projection removes are seen only by references and priors.  Calibration uses this for
        directions the motion does not explore, where joint noise would otherwise act as
        information and pull them (see :mod:`lcest.calib.identifiability`).  None switches it off.
        """
        self.projection = projection
        self.anchor = None if projection is None else np.asarray(anchor, dtype=np.float64)

    def sample_theta(self, theta: FloatArray) -> FloatArray:
        """The parameters the samples are evaluated at (``theta`` unless blinded)."""
        if self.projection is None or self.anchor is None:
            return theta
        return np.asarray(self.anchor + self.projection @ (theta - self.anchor), dtype=np.float64)

    @property
    def size(self) -> int:
        return len(self.slots)

    def with_sessions(self, sessions: Sequence[Session]) -> CalibrationProblem:
        """The same problem (parameters, environments, weights, priors, blinding) over other link
        poses: ``sessions`` match ``self.sessions`` one to one, with the same sample counts."""
        other = copy.copy(self)
        other.sessions = tuple(sessions)
        other.blocks = [
            replace(
                b,
                poses=BlockPoses.from_poses(
                    *other.sessions[b.session].poses[self.shapes[b.contact].contact]
                ),
            )
            for b in self.blocks
        ]
        return other

    def block_poses(self, offsets: FloatArray | None) -> list[BlockPoses]:
        """Link poses of every block, recomputed through the kinematics when offsets are set."""
        if offsets is None or offsets.size == 0 or not np.any(offsets):
            return [b.poses for b in self.blocks]
        out = []
        for b in self.blocks:
            session = self.sessions[b.session]
            assert session.kinematics is not None
            link = self.shapes[b.contact].link
            out.append(BlockPoses.from_poses(*session.kinematics.poses(link, offsets)))
        return out

    def _offsets(self, theta: FloatArray) -> FloatArray:
        return theta[self.offset_slice]

    def block_residuals(self, theta: FloatArray) -> list[FloatArray]:
        """Unweighted residuals (n, k) per block, metres."""
        theta = self.sample_theta(theta)
        poses = self.block_poses(self._offsets(theta))
        out = []
        for b, pose in zip(self.blocks, poses):
            shape = self.shapes[b.contact]
            env = self.environments[(b.contact, b.session)]
            res = block_residual(
                shape, theta[self.shape_slices[b.contact]], env, theta[b.env_slice], pose,
                jacobian=False,
            )
            out.append(res.residuals)
        return out

    def residuals(self, theta: FloatArray) -> FloatArray:
        """All weighted residual rows: samples, references, priors."""
        out = np.empty(self.rows)
        for b, r in zip(self.blocks, self.whitened_block_residuals(theta)):
            out[b.rows] = r.ravel() / self.sigmas[b.contact]
        for rows, env_slice, env, ref in self.reference_rows:
            point, _, _ = env.value(theta[env_slice])
            out[rows] = (point - ref.point) / ref.std
        out[self.data_rows :] = theta[self.prior_index] / self.prior_std
        return out

    def jacobian(
        self, theta: FloatArray, columns: NDArray[np.int64] | None = None, *, raw: bool = False
    ) -> FloatArray:
        """Weighted Jacobian (rows x columns of theta; all columns when ``columns`` is None).

        ``raw`` ignores the blinding (for the identifiability analysis).
        """
        cols = np.arange(self.size) if columns is None else np.asarray(columns)
        if raw or self.projection is None:
            return self._jacobian(theta, cols)
        # Samples at the blinded parameters, through the projection; the rest as usual.
        jac = self._jacobian(theta, cols, samples=False)
        used = np.flatnonzero(np.any(self.projection[:, cols] != 0.0, axis=1))
        samples = self._jacobian(self.sample_theta(theta), used)
        jac[: self.sample_rows] = samples[: self.sample_rows] @ self.projection[np.ix_(used, cols)]
        return jac

    def _jacobian(
        self, theta: FloatArray, columns: NDArray[np.int64], *, samples: bool = True
    ) -> FloatArray:
        cols = columns
        position = np.full(self.size, -1, dtype=np.int64)
        position[cols] = np.arange(cols.size)
        jac = np.zeros((self.rows, cols.size))
        offsets = self._offsets(theta)
        poses = self.block_poses(offsets) if samples else []
        for j, (b, pose) in enumerate(zip(self.blocks, poses)):
            shape = self.shapes[b.contact]
            env = self.environments[(b.contact, b.session)]
            res = block_residual(
                shape, theta[self.shape_slices[b.contact]], env, theta[b.env_slice], pose,
                jacobian=True,
            )
            assert res.d_shape is not None and res.d_env is not None
            weight = 1.0 / self.sigmas[b.contact]
            n_rows = b.rows.stop - b.rows.start
            for block_jac, where in (
                (self.whitened(j, res.d_shape), self.shape_slices[b.contact]),
                (self.whitened(j, res.d_env), b.env_slice),
            ):
                local = position[where]
                keep = local >= 0
                if np.all(keep) and np.all(np.diff(local) == 1):  # the usual case: a slice
                    np.multiply(
                        block_jac.reshape(n_rows, -1), weight,
                        out=jac[b.rows, local[0] : local[-1] + 1],
                    )
                elif np.any(keep):
                    flat = block_jac.reshape(n_rows, -1)[:, keep]
                    jac[b.rows, local[keep]] = flat * weight
            self._offset_columns(jac, j, theta, offsets, position, weight)
        for rows, env_slice, env, _ref in self.reference_rows:
            local = position[env_slice]
            if env.kind == "point":
                for axis in range(3):
                    if local[axis] >= 0:
                        jac[rows.start + axis, local[axis]] = 1.0 / _ref.std
        prior_cols = position[self.prior_index]
        keep = prior_cols >= 0
        prior_rows = self.data_rows + np.arange(self.prior_index.size)
        jac[prior_rows[keep], prior_cols[keep]] = 1.0 / self.prior_std[keep]
        return jac

    def _offset_columns(
        self,
        jac: FloatArray,
        index: int,
        theta: FloatArray,
        offsets: FloatArray,
        position: NDArray[np.int64],
        weight: float,
    ) -> None:
        """Columns of joint offsets: central differences of block ``index``'s residuals."""
        block = self.blocks[index]
        local = position[self.offset_slice]
        if not np.any(local >= 0):
            return
        session = self.sessions[block.session]
        assert session.kinematics is not None
        shape = self.shapes[block.contact]
        env = self.environments[(block.contact, block.session)]
        x, y = theta[self.shape_slices[block.contact]], theta[block.env_slice]
        for k, column in enumerate(local):
            if column < 0:
                continue
            values = []
            for sign in (1.0, -1.0):
                shifted = offsets.copy()
                shifted[k] += sign * OFFSET_STEP
                pose = BlockPoses.from_poses(*session.kinematics.poses(shape.link, shifted))
                values.append(block_residual(shape, x, env, y, pose, jacobian=False).residuals)
            derivative = self.whitened(index, (values[0] - values[1]) / (2 * OFFSET_STEP))
            jac[block.rows, column] = derivative.ravel() * weight

    def block_jacobian_rows(self, jac: FloatArray) -> list[FloatArray]:
        """The sample rows of a Jacobian split per block and per sample: (n, k, columns)."""
        return [
            jac[b.rows].reshape(b.poses.count, b.components, jac.shape[1]) for b in self.blocks
        ]
