"""What the logged motion can and cannot determine, decided from the motion, said in words.

At a solution, the weighted Jacobian's columns are whitened by each parameter's prior std (or, with
no prior, by a no-prior scale: see :data:`lcest.calib.params.NO_PRIOR_LENGTH`), so that a data
information of 1 along a direction means "the data pin this as well as the prior does".

Two traps are avoided:

- Joint noise wiggles the link poses, which gives every direction a little apparent information
  that grows with the number of samples, even a direction no motion explored (method.md,
  "Identifiability").  So information from the samples only counts along directions whose
  information *per sample* (averaged within each log) reaches :data:`MOTION_FLOOR`: a change of one
  prior std must move the residuals by at least one noise std on average.  More samples of the
  same motion never make a direction identifiable; more varied motion does.
- Environment parameters have no prior and adjust to any shape change they can absorb.  Shape
  combinations are judged after eliminating them (the Schur complement of the information), so
  "link3 edge offset along y" is recognised as confounded with every log's contact point, not
  counted as determined through them.

Reference points are independent measurements, so their information always counts.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np
from lcest.calib.params import ShapeModel
from lcest.calib.problem import CalibrationProblem, Slot
from numpy.typing import NDArray

from lcest import units
from lcest.common import MIN_DIRECTION_SPREAD, MIN_SPATIAL_SPREAD
from lcest.errors import Setting, spell

FloatArray = NDArray[np.float64]

#: Per-sample information (in prior-whitened units, averaged within each log) a direction needs
#: before the samples count as evidence for it.  Pose wiggle from joint noise gives about
#: (scale / lever arm)^2 whatever the noise level: 0.005-0.01 for centimetre shape priors on a
#: half-metre link, up to ~0.1 for the 5 cm no-prior scale of a contact point (a log at rest:
#: 0.104 along the PUMA edge).  Motion gives (prior std * swept angle / sigma)^2: ~0.37 for the
#: weakly excited in-plane offset + tilt of the PUMA sample sessions, thousands for a well
#: excited combination.  The floor sits between the two (their geometric mean).  A weakly
#: excited direction above it is pulled by joint noise (errors in the variables, several std
#: with thousands of samples); :mod:`lcest.calib.bias` removes that pull instead of blinding the
#: direction, which would discard its refinement (with 0.5 the PUMA in-plane offset stayed at
#: the ruler value, 14 mm off, without a reference).
MOTION_FLOOR = 0.2

#: A combination is undetermined when the data give less information than the prior (or the
#: no-prior scale): its std from the data alone exceeds the prior std.
DETERMINED = 1.0

#: Components of a direction named in words (whitened units, the direction has unit length).
COMPENSATION = 0.3

#: Joint axes within this cosine of a direction are named as that direction.
AXIS_COSINE = 0.98

#: Parameter pairs with a larger absolute correlation are reported.
CORRELATION = 0.9


@dataclass(frozen=True)
class Confound:
    """One undetermined combination of shared parameters, in words."""

    parameters: tuple[str, ...]  # slot labels, largest component first
    weights: tuple[float, ...]  # components of the whitened unit direction
    data_std: float  # std of the combination from the data alone, in prior stds (inf: none)
    words: str
    recommendation: str
    # the combination in physical units over ``Identifiability.columns``: the shared parameters'
    # change and the environment change that absorbs it (what moving along it leaves unchanged)
    direction: FloatArray | None = None


@dataclass(frozen=True)
class EnvironmentGap:
    """An environment feature of one log that its motion does not determine."""

    contact: str
    log: str
    direction: FloatArray  # world unit direction (point environments) or parameter direction
    words: str


@dataclass(frozen=True)
class Identifiability:
    """Result of the analysis over the columns ``columns`` of the parameter vector."""

    columns: NDArray[np.int64]
    singular_values: FloatArray  # of the whitened, weighted data Jacobian, descending
    motion_information: FloatArray  # per-sample information eigenvalues, descending
    confounds: tuple[Confound, ...]
    environment_gaps: tuple[EnvironmentGap, ...]
    hold: tuple[int, ...]  # parameter indices held at their prior (one per confound)
    blind: FloatArray  # (columns, b) whitened directions the motion does not explore
    scales: FloatArray  # whitening scale of each column (prior std or no-prior scale)

    def projection(self, size: int) -> FloatArray:
        """(size, size) projection removing the blind directions (physical units), for blinding."""
        full = np.eye(size)
        if self.blind.shape[1] == 0:
            return full
        local = np.eye(self.columns.size) - self.blind @ self.blind.T
        local = self.scales[:, None] * local / self.scales[None, :]
        full[np.ix_(self.columns, self.columns)] = local
        return full

    @property
    def identifiable(self) -> bool:
        return not self.confounds and not self.environment_gaps


#: A link whose rms turn (rad) and rms travel (m) about its mean pose stay below both of these
#: did not move: the same floors as estimate's (``lcest.linear``: a 0.5 deg turn, 1 mm of travel),
#: well above the jitter of joint noise at rest (0.02 deg: ~0.03 deg and ~0.3 mm on a PUMA
#: forearm) and far below any sensing sweep (degrees, centimetres).
REST_TURN = float(np.sqrt(MIN_DIRECTION_SPREAD))
REST_TRAVEL = MIN_SPATIAL_SPREAD


def link_motion(rotations: FloatArray, translations: FloatArray) -> tuple[float, float]:
    """The rms turn (rad) and rms travel (m) of a link's poses about their mean pose."""
    from scipy.spatial.transform import Rotation

    turns = Rotation.from_matrix(rotations)
    angles = (turns.mean().inv() * turns).magnitude()
    travel = translations - translations.mean(axis=0)
    return (float(np.sqrt(np.mean(angles**2))),
            float(np.sqrt(np.mean(np.einsum("ni,ni->n", travel, travel)))))


def at_rest(poses: Mapping[str, tuple[FloatArray, FloatArray]], links: Mapping[str, str]) -> str:
    """Words for a log whose every contact link stayed still (empty when one moved).

    ``poses``: per contact the link's rotations (n, 3, 3) and translations (n, 3), world frame;
    ``links``: contact -> link name, for the words.
    """
    words = []
    for contact, (rotations, translations) in poses.items():
        turn, travel = link_motion(rotations, translations)
        if turn >= REST_TURN or travel >= REST_TRAVEL:
            return ""
        words.append(f"{links.get(contact, contact)} turned {math.degrees(turn):.2g} deg and "
                     f"moved {units.mm(travel, digits=2, significant=True)} rms")
    if not words:
        return ""
    return f"the robot did not move ({'; '.join(dict.fromkeys(words))})"


def _pinv_sym(matrix: FloatArray) -> FloatArray:
    if matrix.size == 0:
        return matrix
    values, vectors = np.linalg.eigh(matrix)
    cutoff = max(values.max(initial=0.0), 0.0) * 1e-12
    inverse = np.where(values > cutoff, 1.0 / np.where(values > cutoff, values, 1.0), 0.0)
    return np.asarray((vectors * inverse) @ vectors.T, dtype=np.float64)


def analyse(
    problem: CalibrationProblem,
    theta: FloatArray,
    columns: NDArray[np.int64],
    sample_weights: list[FloatArray] | None = None,
) -> Identifiability:
    """Decide which shared-parameter combinations and environment features the data determine.

    ``sample_weights`` (per block, per sample) are robust-loss weights: an outlier's jump would
    otherwise count as motion.
    """
    columns = np.asarray(columns, dtype=np.int64)
    jac = problem.jacobian(theta, columns, raw=True)
    scales = np.array([problem.slots[i].parameter.scale for i in columns])
    whitened = jac * scales
    n = columns.size
    raw = np.zeros((n, n))
    per_sample = np.zeros((n, n))
    for k, block in enumerate(problem.blocks):
        rows = whitened[block.rows]
        if sample_weights is not None:
            rows = rows * np.repeat(np.sqrt(sample_weights[k]), block.components)[:, None]
            whitened[block.rows] = rows
        info = rows.T @ rows
        raw += info
        per_sample += info / block.poses.count
    values, vectors = np.linalg.eigh(per_sample)
    kept = vectors[:, values >= MOTION_FLOOR]
    blind = vectors[:, values < MOTION_FLOOR]
    projector = kept @ kept.T
    reference = whitened[problem.sample_rows : problem.data_rows]
    genuine = projector @ raw @ projector + reference.T @ reference
    data = whitened[: problem.data_rows]
    singular = np.linalg.svd(data, compute_uv=False) if data.size else np.zeros(0)

    groups = [problem.slots[i].group for i in columns]
    shared = np.array([g != "environment" for g in groups])
    env = ~shared
    confounds: list[Confound] = []
    hold: list[int] = []
    if np.any(shared):
        g_ss = genuine[np.ix_(shared, shared)]
        g_se = genuine[np.ix_(shared, env)]
        g_ee = genuine[np.ix_(env, env)]
        schur = g_ss - g_se @ _pinv_sym(g_ee) @ g_se.T
        s_values, s_vectors = np.linalg.eigh(0.5 * (schur + schur.T))
        shared_cols = columns[shared]
        h_se = raw[np.ix_(shared, env)]
        h_ee_inv = _pinv_sym(raw[np.ix_(env, env)])
        for value, vector in zip(s_values, s_vectors.T):
            if value >= DETERMINED:
                continue
            order = np.argsort(-np.abs(vector))
            held = next(int(shared_cols[k]) for k in order if int(shared_cols[k]) not in hold)
            hold.append(held)
            # The environment change that best absorbs this shape change (whitened units), and how
            # much of the shape change's effect on each log's residuals it absorbs.
            absorbing = -(h_ee_inv @ (h_se.T @ vector))
            absorbed = _absorbed(problem, whitened, shared, env, vector, absorbing)
            along = np.zeros(n)
            along[shared] = vector * scales[shared]
            along[env] = absorbing * scales[env]
            confounds.append(replace(
                _confound(problem, vector, order, shared_cols, value,
                          absorbing * scales[env], columns[env], absorbed),
                direction=along,
            ))
    gaps = _environment_gaps(problem, genuine, columns)
    motion = np.sort(values)[::-1]
    return Identifiability(
        columns, singular, motion, tuple(confounds), tuple(gaps), tuple(hold), blind, scales
    )


def _environment_gaps(
    problem: CalibrationProblem, genuine: FloatArray, columns: NDArray[np.int64]
) -> list[EnvironmentGap]:
    gaps = []
    position = {int(c): k for k, c in enumerate(columns)}
    for block in problem.blocks:
        local = [position[i] for i in range(block.env_slice.start, block.env_slice.stop)
                 if i in position]
        if not local:
            continue
        info = genuine[np.ix_(local, local)]
        values, vectors = np.linalg.eigh(0.5 * (info + info.T))
        shape = problem.shapes[block.contact]
        log = problem.sessions[block.session].log
        env = problem.environments[(block.contact, block.session)]
        for value, vector in zip(values, vectors.T):
            if value >= DETERMINED:
                continue
            if env.kind == "point":
                direction = vector / np.linalg.norm(vector)
                where = f"along world direction {_vec(direction)}"
                feature = "contact point"
            else:
                direction = vector
                where = "in " + ", ".join(
                    p.name for p, w in zip(env.parameters(), vector) if abs(w) > COMPENSATION
                )
                feature = f"contact {env.kind}"
            gaps.append(
                EnvironmentGap(
                    shape.contact,
                    log,
                    direction,
                    f"{log}: the {feature} of {shape.contact} is not determined {where}: the "
                    f"motion never moved {shape.link} across it (log a sweep through a larger "
                    "angle, or a motion that turns the link about that direction)",
                )
            )
    return gaps


def _absorbed(
    problem: CalibrationProblem,
    whitened: FloatArray,
    shared: NDArray[np.bool_],
    env: NDArray[np.bool_],
    vector: FloatArray,
    absorbing: FloatArray,
) -> dict[int, bool]:
    """Per block: does the environment absorb the effect of the shape change ``vector``?

    True when the change alone would be seen in that log (per-sample information above the
    motion floor) and the environment change removes most of it (what is left is under half).
    """
    out = {}
    for k, block in enumerate(problem.blocks):
        rows = whitened[block.rows]
        alone = rows[:, shared] @ vector
        left = alone + rows[:, env] @ absorbing
        seen = float(alone @ alone) / block.poses.count >= MOTION_FLOOR
        out[k] = seen and float(np.linalg.norm(left)) < 0.5 * float(np.linalg.norm(alone))
    return out


def _confound(
    problem: CalibrationProblem,
    vector: FloatArray,
    order: NDArray[np.int64],
    shared_cols: NDArray[np.int64],
    info: float,
    compensation: FloatArray,
    env_cols: NDArray[np.int64],
    absorbed: dict[int, bool],
) -> Confound:
    labels = tuple(problem.slots[int(shared_cols[k])].label for k in order if abs(vector[k]) > 0.2)
    weights = tuple(float(vector[k]) for k in order if abs(vector[k]) > 0.2)
    main = [problem.slots[int(shared_cols[k])] for k in order if abs(vector[k]) > 0.2]
    std = float("inf") if info <= 0 else float(1.0 / np.sqrt(info))
    turned = _shape_twins(problem, vector, order, shared_cols)
    if turned is not None:
        joint, shape = turned
        angle = joint.parameter.kind == "angle"
        motion, noun, key = (
            ("turn", "rotation", "direction_deg") if angle else ("shift", "offset", "point")
        )
        chosen = [*main, *(s for s in shape if s not in main)]
        index = {int(c): k for k, c in enumerate(shared_cols)}
        return Confound(
            tuple(s.label for s in chosen),
            tuple(float(vector[index[s.index]]) for s in chosen),
            std,
            f"{' combined with '.join(describe_slot(problem, s) for s in shape)} is confounded "
            f"with {describe_slot(problem, joint)}: hold one (give it a tight prior); a "
            "reference contact point or another log cannot separate them",
            spell(f"to choose which one carries the {motion}, give the "
                  f"{describe_slot(problem, joint)} a tight prior (", Setting("joint_offset_prior_deg"),
                  f") or the shape's {noun} (prior: {{{key}: ...}} in the geometry file), or leave "
                  f"{', '.join(s.label for s in shape)} out of ", Setting("free")),
        )
    subject = " combined with ".join(describe_slot(problem, s) for s in main)
    by_log: dict[str, FloatArray] = {}
    position = {int(c): k for k, c in enumerate(env_cols)}
    env_kind = "point"
    for k, block in enumerate(problem.blocks):
        env = problem.environments[(block.contact, block.session)]
        idx = [position[i] for i in range(block.env_slice.start, block.env_slice.stop)
               if i in position]
        if not idx:
            continue
        env_kind = env.kind
        if absorbed[k] and float(np.linalg.norm(compensation[idx])) > 0:
            by_log[problem.sessions[block.session].log] = compensation[idx]
    logs = [s.log for s in problem.sessions]
    if by_log:
        whose = "each log's" if len(by_log) == len(logs) else (
            "the " + ", ".join(by_log) + " log's"
        )
        if env_kind == "point":
            along = _axis_words(problem, by_log, main)
            words = f"{subject} is confounded with {whose} contact point along {along}"
        else:
            words = f"{subject} is confounded with {whose} contact {env_kind}"
        recommendation = spell(
            "to determine it, add a reference contact point for one log (", Setting("references"),
            "), a log in a different configuration branch, or a tighter prior"
        )
    else:
        words = f"{subject} is not excited by the motion in any log"
        recommendation = (
            "to determine it, log motions that move the link through larger or different angles, "
            "or give a tighter prior"
        )
    return Confound(labels, weights, std, words, recommendation)


#: A shape parameter moving by at least this fraction of a joint offset (same unit, physical
#: size) in an undetermined combination is that offset's twin (see `_shape_twins`).
TWIN_FRACTION = 0.5


def _shape_twins(
    problem: CalibrationProblem,
    vector: FloatArray,
    order: NDArray[np.int64],
    shared_cols: NDArray[np.int64],
) -> tuple[Slot, list[Slot]] | None:
    """A joint offset and the shape parameters that undo it in the combination ``vector``.

    An encoder offset of the last joint before the contact link turns (or, prismatic, shifts)
    the link's shape exactly as a rotation of the shape about that joint's axis plus an origin
    shift (or a shift) does, so the two can trade any amount: their physical sizes in the
    combination are then alike (the whitened weights differ by the ratio of the priors, 0.5 deg
    against a few degrees).  None when the combination moves no joint offset together with a
    shape parameter of its unit.
    """
    slots = [problem.slots[int(c)] for c in shared_cols]
    physical = np.array([vector[k] * s.parameter.scale for k, s in enumerate(slots)])
    for k in order:
        joint = slots[int(k)]
        if joint.group != "joint_offset" or abs(vector[k]) <= 0.2:
            continue
        size = abs(float(physical[k]))
        twins = [
            slots[int(j)] for j in order
            if slots[int(j)].group == "shape"
            and slots[int(j)].parameter.kind == joint.parameter.kind
            and abs(float(physical[j])) >= TWIN_FRACTION * size
        ]
        if twins:
            return joint, twins
    return None


def _axis_words(
    problem: CalibrationProblem, shifts: dict[str, FloatArray], main: list[Slot]
) -> str:
    """Name the world direction of the environment shifts by the joint axes it follows."""
    contact = next((s.contact for s in main if s.contact is not None), None)
    directions = {log: v / np.linalg.norm(v) for log, v in shifts.items()}
    names: list[str] | None = None
    for session in problem.sessions:
        if session.log not in directions:
            continue
        axes = (session.joint_axes or {}).get(contact or "", {}) if contact else {}
        if not axes:
            for per_contact in (session.joint_axes or {}).values():
                axes = per_contact
                break
        d = directions[session.log]
        matching = [j for j, axis in axes.items() if abs(float(axis @ d)) >= AXIS_COSINE]
        names = matching if names is None else [j for j in names if j in matching]
    if names:
        return _joint_axis_name(names)
    first = next(iter(directions.values()))
    if all(abs(float(first @ d)) >= AXIS_COSINE for d in directions.values()):
        return f"world direction {_vec(first)}"
    return "a world direction that differs per log"


def _joint_axis_name(names: list[str]) -> str:
    matches = [re.fullmatch(r"(.*?)(\d+)", n) for n in names]
    if all(matches) and len({m.group(1) for m in matches if m}) == 1:
        prefix = matches[0].group(1) if matches[0] else ""
        numbers = "/".join(m.group(2) for m in matches if m)
        return f"the {prefix} {numbers} axis"
    return "the " + "/".join(names) + " axis"


_SHAPE_WORDS = {
    ("edge", "point"): "edge offset along {axis}",
    ("edge", "direction"): "edge direction tilt toward {axis}",
    ("capsule", "point"): "capsule axis offset along {axis}",
    ("capsule", "direction"): "capsule axis tilt toward {axis}",
    ("face", "normal"): "face normal tilt toward {axis}",
    ("point", "point"): "point offset along {axis}",
    ("sphere", "center"): "sphere centre offset along {axis}",
    ("box", "origin"): "box offset along {axis}",
    ("box", "rotation"): "box rotation about {axis}",
    ("box", "size"): "box size along {axis}",
    ("mesh", "origin"): "mesh offset along {axis}",
    ("mesh", "rotation"): "mesh rotation about {axis}",
}


def describe_parameter(shape: ShapeModel, name: str) -> str:
    """Words for one shape parameter, e.g. ``link3 edge offset along y``."""
    if name == "offset":
        text = "face offset along its normal"
    elif name == "point.along":
        text = "capsule position along its axis"
    elif name in ("radius", "length"):
        text = f"{shape.type} {name}"
    else:
        head, _, axis = name.partition(".")
        text = _SHAPE_WORDS.get((shape.type, head), f"{shape.type} {head} along {{axis}}").format(
            axis=axis
        )
    return f"{shape.link} {text}"


def describe_slot(problem: CalibrationProblem, slot: Slot) -> str:
    if slot.group == "shape":
        shape = next(s for s in problem.shapes if s.contact == slot.contact)
        return describe_parameter(shape, slot.parameter.name)
    if slot.group == "joint_offset":
        return f"{slot.parameter.name} encoder offset"
    return f"{slot.contact} contact {slot.parameter.name} in {slot.log}"


def correlated_pairs(
    covariance: FloatArray, labels: list[str], threshold: float = CORRELATION
) -> list[tuple[str, str, float]]:
    """Parameter pairs whose correlation exceeds ``threshold`` in absolute value."""
    std = np.sqrt(np.clip(np.diag(covariance), 0.0, None))
    with np.errstate(divide="ignore", invalid="ignore"):
        rho = covariance / np.outer(std, std)
    pairs = []
    rows, cols = np.triu_indices(len(labels), k=1)
    for i, j in zip(rows, cols):
        if np.isfinite(rho[i, j]) and abs(rho[i, j]) > threshold:
            pairs.append((labels[i], labels[j], float(rho[i, j])))
    return sorted(pairs, key=lambda p: -abs(p[2]))


def _vec(v: FloatArray) -> str:
    return units.vector(v, digits=2, signed=False)
