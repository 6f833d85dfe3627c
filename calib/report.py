"""What calibrate writes: the calibrated geometry file, the JSON document, tables, a URDF.

Calibrated geometry: the input geometry with refined shapes, and per contact

- ``std``: per-parameter standard deviation, grouped like the shape keys (metres; ``*_deg``
  groups in degrees), e.g. ``{point: {x: 0.0004, y: 0.03}, direction_deg: {x: 0.05, y: 0.01}}``;
- ``held_at_prior``: ``[{parameter, reason}]`` for what the data could not determine;
- ``provenance``: ``{logs, references, date, lcest_version, sigma, converged}``.

It is a valid ``--geometry`` input for ``lcest estimate``.
"""

from __future__ import annotations

import datetime as _dt
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any
from xml.parsers import expat

import numpy as np
from lcest.calib.calibrate import CalibrationResult, LogResult, ParameterResult, loo_disagreeing
from numpy.typing import NDArray

from lcest import __version__, units
from lcest.errors import ModelError, OutputError, Setting, spell
from lcest.geometry import Geometry, matrix_rpy, rpy_matrix
from lcest.report import SCHEMA_VERSION

FloatArray = NDArray[np.float64]


_deg = units.tilt_deg
_finite = units.finite_or_none


def std_document(parameters: Sequence[ParameterResult]) -> dict[str, Any]:
    """Per-parameter std grouped by shape key: metres, and degrees for ``*_deg`` groups."""
    return _grouped(parameters, "std")


def bias_document(parameters: Sequence[ParameterResult]) -> dict[str, Any]:
    """Per-parameter errors-in-variables bias removed, grouped like :func:`std_document`."""
    return _grouped(parameters, "bias")


def _grouped(parameters: Sequence[ParameterResult], attribute: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for p in parameters:
        head, _, axis = p.name.partition(".")
        raw = float(getattr(p, attribute))
        value = raw if p.kind == "length" else _deg(raw)
        key = head if p.kind == "length" else f"{head}_deg"
        if axis:
            out.setdefault(key, {})[axis] = _finite(value)
        else:
            out[key] = _finite(value)
    return out


def quality_gate(result: CalibrationResult) -> list[str]:
    """Why the calibration fails its quality gate (``lcest calibrate`` exits 3); empty: passed.

    The fit did not converge; parameters named in ``--free`` were not determined; a log was at
    rest (left out); a log's contact feature is not determined by its motion; a log that stays in
    the fit fails the misfit test (unless ``allow_misfit``).  Each reason names its log once.
    """
    reasons = []
    if not result.converged:
        reasons.append(f"the fit did not converge ({result.message})")
    if result.undetermined_explicit:
        reasons.append(spell(
            "parameters named in ", Setting("free"), " are not determined by the data and were "
            f"held at their prior: {', '.join(result.undetermined_explicit)}"
        ))
    reasons.extend(f"{Path(log).name}: {words}; left out of the calibration"
                   for log, words in result.motionless.items())
    # A log whose contact point the motion does not determine is not a calibration anyone should
    # use: the output is written, the gate fails.  (The words name the log.)
    reasons.extend(gap.words for gap in result.identifiability.environment_gaps)
    if not result.allow_misfit:  # logs that stay in the fit and fail the misfit test (lcest.fit)
        reasons.extend(
            f"{Path(item.log).name}: {item.contact}: {item.fit.verdict()}"
            for item in result.logs if item.fit is not None and not item.fit.consistent
        )
    return reasons


def gate_document(result: CalibrationResult) -> dict[str, Any]:
    """JSON ``quality_gate``: ``{passed: bool, reasons: [str]}`` (:func:`quality_gate`)."""
    reasons = quality_gate(result)
    return {"passed": not reasons, "reasons": reasons}


def calibrated_geometry(
    geometry: Geometry,
    result: CalibrationResult,
    *,
    output: Path,
    logs: Sequence[str],
    references: str | None = None,
    robot_spec: str | None = None,
) -> Geometry:
    """The geometry to write: refined contacts with std, held_at_prior and provenance."""
    refined = {spec.name: spec for spec in result.contacts}
    gate = gate_document(result)
    date = _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()
    contacts = []
    for spec in geometry.contacts:
        if spec.name not in refined:
            contacts.append(spec)
            continue
        mine = [p for p in result.parameters if p.contact == spec.name and p.free]
        metadata = dict(spec.metadata)
        metadata["std"] = std_document(mine)
        metadata["held_at_prior"] = [
            {"parameter": p.name, "reason": p.reason} for p in mine if p.held
        ]
        block = contact_covariance(result, spec.name)
        if block is not None:
            metadata["covariance"] = block
        provenance: dict[str, Any] = {
            "logs": list(logs),
            "date": date,
            "lcest_version": __version__,
            "sigma": float(result.sigmas[spec.name]),
            "sigma_source": result.sigma_source,
            # converged and passed the quality gate: a calibration that exits 3 is never
            # "converged: true"
            "converged": bool(result.converged) and gate["passed"],
            "quality_gate": gate,
        }
        # the geometry format keeps only std / held_at_prior / provenance, so the correction
        # is recorded with how the file was made
        correction: dict[str, Any] = {"bias": bias_document(mine)}
        if spec.name in result.joint_noise:
            correction["joint_noise_deg"] = math.degrees(result.joint_noise[spec.name])
        if spec.name in result.joint_noise_prismatic:
            correction["joint_noise_mm"] = 1000 * result.joint_noise_prismatic[spec.name]
        notes = [p.note for p in mine if p.note]
        if notes:
            correction["notes"] = notes
        provenance["errors_in_variables"] = correction
        if references:
            provenance["references"] = references
        if result.joint_offsets:
            provenance["joint_offsets_deg"] = {
                name: math.degrees(value) for name, (value, _) in result.joint_offsets.items()
            }
        metadata["provenance"] = provenance
        contacts.append(replace(refined[spec.name], metadata=metadata))
    # a URDF path is relative to the input file: made absolute, it is written relative to output
    robot = robot_spec or (str(geometry.robot_path.resolve()) if geometry.robot_path else None)
    robot = robot or geometry.robot_spec
    return replace(geometry, path=output, robot_spec=robot, contacts=tuple(contacts))


def contact_covariance(result: CalibrationResult, contact: str) -> dict[str, Any] | None:
    """The ``covariance:`` block of one calibrated contact: its free shape parameters and the
    joint offsets, with every correlation between them (`lcest.geometry_std.covariance_document`),
    or None when calibrate kept no covariance.  Parameters whose variance is not finite (neither
    data nor prior determine them) are left out: the block must be a valid covariance."""
    from lcest.geometry_std import JOINT_OFFSET_PREFIX, covariance_document

    if result.covariance is None:
        return None
    prefix = f"{contact}."
    keep = [
        i for i, label in enumerate(result.covariance_labels)
        if label.startswith((prefix, JOINT_OFFSET_PREFIX))
        and math.isfinite(float(result.covariance[i, i]))
    ]
    # and any whose row is not finite, so the block always loads back as a covariance
    keep = [i for i in keep if np.isfinite(result.covariance[i, keep]).all()]
    if not keep:
        return None
    names = [
        label.removeprefix(prefix) if label.startswith(prefix) else label
        for label in (result.covariance_labels[i] for i in keep)
    ]
    matrix = result.covariance[np.ix_(keep, keep)]
    return covariance_document(names, 0.5 * (matrix + matrix.T))


_vector = units.json_numbers


# ------------------------------------------------------------------ environment features
#
# A log's environment feature is a point [x, y, z], a plane [normal, offset h] (n.x = h) or a
# line [point, direction] (world frame, metres); its std follows the parameters of
# `lcest.calib.params.EnvironmentModel`: point x, y, z (m); plane offset (m) then two tilts of
# the normal; line two offsets of its point across it (m) then two tilts of its direction
# (tangents).  A change of a plane or line is a distance and a tilt, never the norm of the
# difference of the stacked vectors (that adds a unit vector's change to metres).


@dataclass(frozen=True)
class FeatureChange:
    """How a log's environment feature differs from another one of the same kind.

    ``distance`` (metres): point, between the points; plane, the change of its offset h with
    the normals turned the same way (signed: along the normal); line, the move of its point
    across the first line.  ``tilt_deg``: angle between the normals or directions (None for a
    point).
    """

    kind: str
    distance: float
    tilt_deg: float | None = None


def _angle_deg(a: FloatArray, b: FloatArray) -> float:
    return math.degrees(math.atan2(float(np.linalg.norm(np.cross(a, b))), float(a @ b)))


def feature_change(kind: str, first: FloatArray, second: FloatArray) -> FeatureChange:
    """``second`` relative to ``first`` (both point / plane / line vectors, see above)."""
    a = np.asarray(first, dtype=np.float64)
    b = np.asarray(second, dtype=np.float64)
    if kind == "plane":
        normal_b, offset_b = b[:3], float(b[3])
        if float(a[:3] @ normal_b) < 0:  # the same plane with its normal turned
            normal_b, offset_b = -normal_b, -offset_b
        return FeatureChange(kind, offset_b - float(a[3]), _angle_deg(a[:3], normal_b))
    if kind == "line":
        direction = a[3:] / np.linalg.norm(a[3:])
        move = b[:3] - a[:3]
        across = move - (move @ direction) * direction  # a move along the line is no move
        other = b[3:] if float(direction @ b[3:]) >= 0 else -b[3:]
        return FeatureChange(kind, float(np.linalg.norm(across)), _angle_deg(direction, other))
    return FeatureChange(kind, float(np.linalg.norm(b[:3] - a[:3])))


def change_document(change: FeatureChange) -> dict[str, float | None]:
    """JSON of a change: ``moved`` (point, line: m) or ``offset`` (plane: m), ``tilt_deg``."""
    key = "offset" if change.kind == "plane" else "moved"
    out: dict[str, float | None] = {key: _finite(change.distance)}
    if change.tilt_deg is not None:
        out["tilt_deg"] = _finite(change.tilt_deg)
    return out


def feature_std(kind: str, std: FloatArray) -> dict[str, Any]:
    """Per shown quantity: point ``{point: [m] * 3}``; plane ``{offset: m, normal_tilt_deg:
    [deg, deg]}``; line ``{point: [m, m], direction_tilt_deg: [deg, deg]}`` (tilts about two
    perpendicular axes)."""
    values = [float(v) for v in np.asarray(std, dtype=np.float64)]
    if kind == "plane":
        return {"offset": _finite(values[0]),
                "normal_tilt_deg": [_finite(_deg(v)) for v in values[1:3]]}
    if kind == "line":
        return {"point": [_finite(v) for v in values[:2]],
                "direction_tilt_deg": [_finite(_deg(v)) for v in values[2:4]]}
    return {"point": [_finite(v) for v in values[:3]]}


def _mm_text(value: float, signed: bool = False) -> str:
    return units.mm(value, digits=2, signed=signed)


def _deg_text(value: float) -> str:
    return units.deg(value)


def change_text(change: FeatureChange) -> str:
    """``1.23 mm`` (point), ``offset +0.83 mm, tilt 1.150 deg`` (plane), ``point 0.83 mm, tilt
    1.150 deg`` (line)."""
    if change.kind == "plane":
        return f"offset {_mm_text(change.distance, signed=True)}, tilt {_deg_text(change.tilt_deg or 0.0)}"
    if change.kind == "line":
        return f"point {_mm_text(change.distance)}, tilt {_deg_text(change.tilt_deg or 0.0)}"
    return _mm_text(change.distance)


def feature_text(kind: str, vector: FloatArray) -> str:
    """A feature with its units: ``(x, y, z) m``; ``normal (..), offset +0.0802 m``; ``point
    (..) m, direction (..)``."""
    v = np.asarray(vector, dtype=np.float64)

    def triple(x: FloatArray) -> str:
        return units.vector(x)

    if kind == "plane":
        return f"normal {triple(v[:3])}, offset {float(v[3]):+.4f} m"
    if kind == "line":
        return f"point {triple(v[:3])} m, direction {triple(v[3:6])}"
    return f"{triple(v[:3])} m"


def std_text(kind: str, std: FloatArray) -> str:
    """The std of each shown quantity, with units (tilts about two perpendicular axes)."""
    values = [float(x) for x in np.asarray(std, dtype=np.float64)]

    def mm(xs: Sequence[float]) -> str:
        return units.mm_list(xs)

    def deg(xs: Sequence[float]) -> str:
        return units.deg_list([_deg(x) for x in xs])

    if kind == "plane":
        return f"offset {mm(values[:1])}; normal tilt {deg(values[1:3])}"
    if kind == "line":
        return f"point {mm(values[:2])}; direction tilt {deg(values[2:4])}"
    return mm(values[:3])


def log_cells(item: LogResult) -> dict[str, str]:
    """Table cells of one log's feature (report.md): ``nominal``, ``calibrated``, ``std``,
    ``moved`` and ``reference`` (distance of a point from its reference; n/a otherwise)."""
    kind = item.environment
    reference = "n/a"
    if item.reference is not None and kind == "point":
        reference = _mm_text(feature_change(kind, item.reference, item.after).distance)
    return {
        "nominal": feature_text(kind, item.before),
        "calibrated": feature_text(kind, item.after),
        "std": std_text(kind, item.after_std),
        "moved": change_text(feature_change(kind, item.before, item.after)),
        "reference": reference,
    }


#: Why a log's leave-one-out prediction can disagree with the others' calibration.
LOO_CAUSES = (
    "a slip during the log, a contact at another place (or on another part of the link) than "
    "the shape describes, or a wrong topic or joint mapping"
)


def loo_warnings(result: CalibrationResult) -> list[str]:
    """One warning per log whose leave-one-out prediction disagrees with its calibrated feature
    by more than LOO_DISAGREES combined std, with the other logs' disagreement beside it."""
    out = []
    for item in loo_disagreeing(result.logs):
        if item.loo_shift is None or item.loo_std is None:
            continue
        others = [o.loo_shift for o in result.logs
                  if o.loo_shift is not None and o.log != item.log and o.contact == item.contact]
        beside = f"; the other logs: at most {_mm_text(max(others))}" if others else ""
        out.append(
            f"{Path(item.log).name}: calibrated without it, the other logs put its "
            f"{item.contact} contact {_mm_text(item.loo_shift)} away from where the calibration "
            f"with it does ({item.loo_shift / item.loo_std:.0f} combined std{beside}): this log "
            f"disagrees with the others; likely {LOO_CAUSES}. Check it, or calibrate without it"
        )
    return out


def log_document(item: LogResult, disagrees: bool = False) -> dict[str, Any]:
    """One log's entry of the JSON document.

    ``before`` / ``after`` are the feature vectors, ``after_std`` the raw per-parameter std (the
    parameter units above), ``std`` the same per shown quantity (:func:`feature_std`),
    ``change`` how calibration moved the feature (:func:`change_document`), ``shift`` its
    distance part (m).
    """
    kind = item.environment
    moved = feature_change(kind, item.before, item.after)
    out: dict[str, Any] = {
        "log": item.log,
        "contact": item.contact,
        "environment": kind,
        "samples": int(item.samples),
        "before": _vector(item.before),
        "after": _vector(item.after),
        "after_std": _vector(item.after_std),
        "std": feature_std(kind, item.after_std),
        "change": change_document(moved),
        "shift": _finite(abs(moved.distance)),
        "rms_before": _finite(item.rms_before),
        "rms_after": _finite(item.rms_after),
        "downweighted": int(item.downweighted),
        "reference": None,
        "reference_error": None,
        "leave_one_out": None,
    }
    if item.reference is not None:
        out["reference"] = _vector(item.reference)
        out["reference_error"] = _finite(float(np.linalg.norm(item.after[:3] - item.reference)))
    if item.loo is not None:
        loo = feature_change(kind, item.after, item.loo)
        out["leave_one_out"] = {
            "environment": _vector(item.loo),
            "distance_to_calibrated": _finite(abs(loo.distance)),
            "change_from_calibrated": change_document(loo),
            "rms": _finite(item.loo_rms),
            # from_calibrated_geometry (m): the prediction's distance from the log's feature
            # solved the same way with the geometry calibrated on every log; combined_std (m):
            # its std from both calibrations; disagrees: above LOO_DISAGREES of it (a warning)
            "from_calibrated_geometry": None if item.loo_shift is None else _finite(item.loo_shift),
            "combined_std": None if item.loo_std is None else _finite(item.loo_std),
            "disagrees": disagrees,
        }
    out["fit"] = None if item.fit is None else item.fit.to_json()
    return out


def held_combination(p: ParameterResult, result: CalibrationResult) -> str | None:
    """The held combination (``+0.71 a +0.71 b``) a refined parameter belongs to, or None."""
    for confound in result.confounds:
        if p.label in confound.parameters:
            return " ".join(f"{w:+.2f} {name}" for name, w in
                            zip(confound.parameters, confound.weights, strict=True))
    return None


def parameter_status(p: ParameterResult, result: CalibrationResult) -> str:
    """One word for a parameter's outcome, the same in every output: ``held at prior``,
    ``refined`` (with the held combination it still moved in, if any) or ``fixed``."""
    if p.held:
        return "held at prior"
    if not p.free:
        return "fixed"
    combination = held_combination(p, result)
    return "refined" if combination is None else f"refined (combination held: {combination})"


def result_document(result: CalibrationResult, output: str | None = None, *,
                    reasons: Sequence[str] | None = None) -> dict[str, Any]:
    """The calibration document: ``lcest calibrate --json`` and a report folder's report.json.

    ``reasons``: the quality gate's failures when the caller has them (else
    `quality_gate`).  Schema: ``lcest schema calibrate`` (`lcest/schemas/calibrate.json`).
    Undetermined values (an infinite std) are null.
    """
    ident = result.identifiability
    parameters = []
    for p in result.parameters:
        entry: dict[str, Any] = {
            "parameter": p.label,
            "contact": p.contact,
            "name": p.name,
            "kind": p.kind,
            "unit": "m" if p.kind == "length" else "rad (tangent of the tilt)",
            "offset": _finite(p.offset),
            "std": _finite(p.std),
            "prior_std": _finite(p.prior_std),
            "free": bool(p.free),
            "held_at_prior": bool(p.held),
            "status": parameter_status(p, result),
            "bias": _finite(p.bias),
            "reason": p.reason or None,
            "note": p.note or None,
        }
        parameters.append(entry)
    if reasons is None:
        reasons = quality_gate(result)
    return {
        "lcest": SCHEMA_VERSION,
        "calibration": {
            "output": output,
            # the fit converged and the quality gate passed (exit 0); the optimiser's own
            # verdict is in status / message; the gate itself is the document's quality_gate
            "converged": bool(result.converged) and not reasons,
            "status": int(result.status),
            "message": result.message,
            "evaluations": int(result.nfev),
            "cost": _finite(result.cost),
            "sigma": {c: _finite(v) for c, v in result.sigmas.items()},
            "sigma_source": result.sigma_source,
            "joint_noise_deg": {c: _finite(math.degrees(v)) for c, v in result.joint_noise.items()},
            "joint_noise_mm": {
                c: _finite(1000 * v) for c, v in result.joint_noise_prismatic.items()
            },
            "contacts": [
                {"name": s.name, "link": s.link, "shape": _shape_json(s.shape)}
                for s in result.contacts
            ],
            "parameters": parameters,
            "held_at_prior": [p.label for p in result.parameters if p.held],
            "undetermined": [
                {
                    "parameters": list(c.parameters),
                    "weights": [_finite(w) for w in c.weights],
                    "data_std_in_prior_stds": _finite(c.data_std),
                    "words": c.words,
                    "recommendation": c.recommendation,
                }
                for c in result.confounds
            ],
            "environment_gaps": [
                {"log": g.log, "contact": g.contact, "words": g.words}
                for g in result.environment_gaps
            ],
            "motionless": [{"log": log, "words": words} for log, words in result.motionless.items()],
            "warnings": loo_warnings(result),
            "gauges": gauges(result),
            "singular_values": _vector(ident.singular_values),
            "motion_information": _vector(ident.motion_information),
            "correlations": [
                {"a": a, "b": b, "rho": _finite(rho)} for a, b, rho in result.correlations
            ],
            "joint_offsets": {
                name: {"offset": _finite(value), "std": _finite(std)}
                for name, (value, std) in result.joint_offsets.items()
            },
        },
        "logs": [log_document(item, any(item is d for d in loo_disagreeing(result.logs)))
                 for item in result.logs],
        "excluded": [log_document(item) for item in result.excluded],
        "quality_gate": {"passed": not reasons, "reasons": list(reasons)},
    }


def _shape_json(shape: Any) -> dict[str, Any]:
    out: dict[str, Any] = {"type": shape.type}
    for key in ("point", "direction", "normal", "center", "length", "radius", "size", "scale"):
        if hasattr(shape, key):
            value = getattr(shape, key)
            out[key] = float(value) if np.ndim(value) == 0 else _vector(value)
    if hasattr(shape, "file"):
        out["file"] = str(shape.file)
    rotation = getattr(shape, "rotation", None)
    if rotation is not None:  # box or placed mesh: its origin, shape frame -> link frame
        out["origin"] = {"xyz": _vector(shape.translation), "rpy": _vector(matrix_rpy(rotation))}
    return out


def _mm(value: float) -> str:
    return units.mm(value, digits=2, unit=False)


def _value(p: ParameterResult) -> str:
    if p.kind == "length":
        return f"{units.mm(p.offset, digits=2, signed=True)} +- {units.mm(p.std, digits=2)}"
    return (f"{units.deg(_deg(p.offset), signed=True)} +- "
            f"{units.deg(_deg(p.std))}")


GAUGES = {
    "edge": "its position along the infinite edge changes nothing (a gauge): not a parameter",
    "face": "its position within the infinite face changes nothing (a gauge): not a parameter",
}


def gauges(result: CalibrationResult) -> list[str]:
    """Words for the gauge directions removed by the parametrisation."""
    return [f"{s.contact}: {GAUGES[s.type]}" for s in result.shapes if s.type in GAUGES]


def render_text(result: CalibrationResult, output: str | None = None) -> str:
    """The human summary printed on stdout."""
    lines = []
    gate = quality_gate(result)
    state = "converged" if result.converged else f"did NOT converge ({result.message})"
    lines.append(f"calibration {state} in {result.nfev} evaluations")
    if gate:  # the report says why it exits 3
        lines.append("quality gate FAILED:")
        lines.extend(f"  - {reason}" for reason in gate)
    for name, sigma in result.sigmas.items():
        noise = result.joint_noise.get(name)
        linear = result.joint_noise_prismatic.get(name)
        kinds = ([] if noise is None else [f"{math.degrees(noise):.4f} deg"]) + (
            [] if linear is None else [f"{linear * 1000:.4f} mm"]
        )
        joints = f"; joint noise {', '.join(kinds)}" if kinds else ""
        lines.append(f"  {name}: sigma {sigma * 1000:.3f} mm ({result.sigma_source}){joints}")
    lines.append("")
    lines.append(f"{'parameter':<34} {'change from nominal':>28}  status")
    for p in result.parameters:
        if not p.free:
            continue
        lines.append(f"{p.label:<34} {_value(p):>28}  {parameter_status(p, result)}")
    lines.append("")
    # Point contacts only: millimetres in the headers.  Planes and lines: a distance and a tilt
    # in each cell, with their units.
    points = all(i.environment == "point" for i in result.logs)

    def cell(change: FeatureChange) -> str:
        return _mm(change.distance) if points else change_text(change)

    moved = [cell(feature_change(i.environment, i.before, i.after)) for i in result.logs]
    loos = ["-" if i.loo is None else cell(feature_change(i.environment, i.after, i.loo))
            for i in result.logs]
    unit = " mm" if points else ""
    width = max([len("moved" + unit), *map(len, moved)])
    loo_width = max([len("LOO" + unit), *map(len, loos)])
    lines.append(
        f"{'log':<28} {'contact':<14} {'moved' + unit:>{width}} {'rms before mm':>13} "
        f"{'rms after mm':>12} {'LOO' + unit:>{loo_width}}"
    )
    for item, shift, loo in zip(result.logs, moved, loos):
        lines.append(
            f"{Path(item.log).name:<28} {item.contact:<14} {shift:>{width}} "
            f"{_mm(item.rms_before):>13} {_mm(item.rms_after):>12} {loo:>{loo_width}}"
        )
    lines.extend(fit_lines(result))
    warnings = loo_warnings(result)
    if warnings:
        lines.append("")
        lines.extend(f"warning: {w}" for w in warnings)
    notes = [p.note for p in result.parameters if p.free and p.note]
    if notes:
        lines.append("")
        lines.extend(notes)
    for confound in result.confounds:
        lines.append("")
        lines.append(f"not determined: {confound.words}")
        lines.append(f"  held at its prior; {confound.recommendation}")
    for gap in result.environment_gaps:
        lines.append(f"not determined: {gap.words}")
    for gauge in gauges(result):
        lines.append(f"gauge: {gauge}")
    if result.correlations:
        lines.append("")
        lines.append("strong correlations (|rho| > 0.9):")
        for a, b, rho in result.correlations[:10]:
            lines.append(f"  {a} ~ {b}: {rho:+.3f}")
    return "\n".join(lines) + "\n"


def fit_lines(result: CalibrationResult) -> list[str]:
    """The misfit test's findings (`lcest.fit`): logs left out of the fit, logs that fail."""
    lines = [f"{Path(item.log).name}: {item.fit.verdict()}; left out of the fit"
             for item in result.excluded if item.fit is not None]
    lines += [f"{Path(item.log).name}: {item.contact}: {item.fit.verdict()}"
              for item in result.logs if item.fit is not None and not item.fit.consistent]
    return ["", *lines] if lines else []


# ----------------------------------------------------------------------------------- URDF


def _axis_rotation(axis: FloatArray, angle: float) -> FloatArray:
    a = axis / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.asarray(np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k))


def corrected_urdf(source: Path, offsets: Mapping[str, float]) -> str:
    """URDF text with each offset folded into its joint's origin.

    The true angle is the logged one plus the offset, so ``origin * Rot(axis, q + o)`` becomes
    ``(origin * Rot(axis, o)) * Rot(axis, q)``: the origin's rotation gains ``Rot(axis, o)``.
    Prismatic offsets move the origin along the axis instead.

    Only the kinematic joints (``/robot/joint``) are edited, never a ``<transmission>``'s or a
    ``<gazebo>`` block's ``<joint>`` of the same name.  The file is edited as text: only the
    ``xyz`` / ``rpy`` attributes of those joints' ``<origin>`` change (an origin is added to a
    joint without one), so comments, namespaces, formatting and everything else stay as they were.
    """
    try:
        data = source.read_bytes()
        joints = _kinematic_joints(data)
    except (OSError, expat.ExpatError) as exc:
        raise ModelError(source, f"cannot read the robot's URDF to correct it: {exc}") from None
    edits: list[tuple[int, int, bytes]] = []
    for name, offset in offsets.items():
        joint = joints.get(name)
        if joint is None:
            raise ModelError(source, f"joint {name} is not a joint of the URDF's <robot>")
        if joint.start_tag.endswith(b"/>"):
            raise ModelError(source, f"joint {name} is an empty element; it has no axis or origin")
        xyz = np.array([float(v) for v in joint.origin.get("xyz", "0 0 0").split()])
        rotation = rpy_matrix(np.array([float(v) for v in joint.origin.get("rpy", "0 0 0").split()]))
        axis = np.array([float(v) for v in (joint.axis or "1 0 0").split()])
        if joint.kind == "prismatic":
            xyz = xyz + rotation @ (axis / np.linalg.norm(axis)) * offset
        else:
            rotation = rotation @ _axis_rotation(axis, offset)
        values = {"xyz": " ".join(repr(float(v) + 0.0) for v in xyz),  # + 0.0: no "-0.0"
                  "rpy": " ".join(repr(float(v) + 0.0) for v in matrix_rpy(rotation))}
        if joint.origin_span is None:
            attributes = " ".join(f'{key}="{value}"' for key, value in values.items())
            at = joint.start + len(joint.start_tag)
            edits.append((at, at, f"<origin {attributes}/>".encode()))
        else:
            begin, end = joint.origin_span
            edits.append((begin, end, _set_attributes(data[begin:end], values)))
    for begin, end, text in sorted(edits, reverse=True):
        data = data[:begin] + text + data[end:]
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ModelError(source, f"the URDF is not UTF-8 text ({exc}); save it as UTF-8") from None


@dataclass
class _JointTags:
    """Where a kinematic joint's tags are in the URDF bytes, and what they say."""

    start: int  # byte offset of ``<joint``
    start_tag: bytes
    kind: str
    origin: dict[str, str] = field(default_factory=dict)
    origin_span: tuple[int, int] | None = None  # the ``<origin ...>`` start tag
    axis: str | None = None


def _tag_end(data: bytes, begin: int) -> int:
    """Index just past the ``>`` closing the tag that starts at ``begin`` (quotes respected)."""
    quote = 0
    for i in range(begin, len(data)):
        c = data[i]
        if quote:
            if c == quote:
                quote = 0
        elif c in b"\"'":
            quote = c
        elif c == ord(">"):
            return i + 1
    raise expat.ExpatError("unterminated tag")


def _kinematic_joints(data: bytes) -> dict[str, _JointTags]:
    """The ``/robot/joint`` elements of a URDF by name, with their ``origin`` and ``axis``."""
    parser = expat.ParserCreate()
    stack: list[str] = []
    joints: dict[str, _JointTags] = {}
    current: list[_JointTags] = []

    def start(tag: str, attributes: dict[str, str]) -> None:
        begin = parser.CurrentByteIndex
        if stack == ["robot"] and tag == "joint":
            joint = _JointTags(begin, data[begin:_tag_end(data, begin)], attributes.get("type", ""))
            joints[attributes.get("name", "")] = joint
            current[:] = [joint]
        elif len(stack) == 2 and current and stack[1] == "joint":
            if tag == "origin" and current[0].origin_span is None:
                current[0].origin = dict(attributes)
                current[0].origin_span = (begin, _tag_end(data, begin))
            elif tag == "axis":
                current[0].axis = attributes.get("xyz")
        stack.append(tag)

    def end(tag: str) -> None:
        stack.pop()
        if len(stack) == 1:
            current.clear()

    parser.StartElementHandler = start
    parser.EndElementHandler = end
    parser.Parse(data, True)
    return joints


def _set_attributes(tag: bytes, values: Mapping[str, str]) -> bytes:
    """A start tag with the given attributes' values replaced, or added before its end."""
    text = tag.decode("latin-1")  # byte for byte: whatever the file's encoding
    for key, value in values.items():
        found = re.search(rf"\s{key}\s*=\s*([\"'])(.*?)\1", text, re.DOTALL)
        if found is not None:
            text = text[: found.start(2)] + value + text[found.end(2):]
        else:
            close = len(text) - (2 if text.endswith("/>") else 1)
            text = f"{text[:close].rstrip()} {key}=\"{value}\"{text[close:]}"
    return text.encode("latin-1")


def robot_urdf_path(geometry: Geometry) -> Path:
    """The URDF of the geometry's robot (the packaged file for a built-in robot)."""
    path = geometry.robot_path
    if path is not None:
        return path
    from importlib.resources import files

    packaged = Path(str(files("lcest") / "data" / f"{geometry.robot_spec}.urdf"))
    if not packaged.is_file():
        raise OutputError(None, f"no URDF for the built-in robot {geometry.robot_spec}")
    return packaged
