"""The bundled example: the paper's PUMA 560 forearm-edge experiment on simulated sample logs.

`run_demo` estimates every sample session with the ruler-measured geometry and with the true
geometry, calibrates the ruler geometry over the sessions (with the reference session), and
compares every contact point with the truth file.  The CLI prints `format_demo` of the result.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from lcest import units

SAMPLES_PACKAGE = "lcest.sample_logs"


@dataclass(frozen=True)
class SessionComparison:
    """One sample log: its true point and the error of each estimate (metres)."""

    session: str
    log: str
    truth: np.ndarray
    ruler_error: float
    true_error: float
    ruler_std: float
    true_std: float
    calibrated_error: float | None = None
    # whether the residuals passed the misfit test (lcest.fit) with each geometry; None: not run
    ruler_fits: bool | None = None
    true_fits: bool | None = None
    calibrated_fits: bool | None = None


@dataclass(frozen=True)
class DemoResult:
    """What the demo found."""

    sessions: tuple[SessionComparison, ...]
    calibration_notes: tuple[str, ...] = ()
    outputs: tuple[str, ...] = ()


def samples_dir() -> Path:
    """The folder of the bundled sample logs (installed package data)."""
    return Path(str(resources.files(SAMPLES_PACKAGE)))


def _error(position: np.ndarray | None, truth: np.ndarray) -> float:
    return float("nan") if position is None else float(np.linalg.norm(position - truth))


def _fits(contact: Any) -> bool | None:
    """Whether the contact's residuals passed the misfit test (None: it was not run)."""
    return None if contact.fit is None else bool(contact.fit.consistent)


def run_demo(output_dir: str | os.PathLike[str] | None = None) -> DemoResult:
    """Run estimate (ruler and true geometry) and calibrate on the bundled samples.

    With ``output_dir`` the estimate reports, the calibrated geometry and the calibration report
    are written there (the folder is created if its parent exists).
    """
    from lcest.estimate import estimate_log
    from lcest.geometry import load_geometry
    from lcest.report import dumps, estimate_document
    from lcest.simulate import load_truth

    folder = samples_dir()
    truth = load_truth(folder / "puma_truth.yaml")
    ruler = load_geometry(folder / "puma_ruler.yaml")
    true = load_geometry(folder / "puma_true.yaml")
    logs: list[tuple[str, str, np.ndarray]] = []
    for session in truth.sessions:
        assert session.environment is not None and session.environment.point is not None
        for name in session.logs:
            logs.append((session.name, name, np.asarray(session.environment.point, dtype=float)))
    ruler_results = [estimate_log(folder / name, ruler) for _, name, _ in logs]
    true_results = [estimate_log(folder / name, true) for _, name, _ in logs]

    notes: list[str] = []
    outputs: list[str] = []
    if output_dir is not None:
        from lcest.atomic import check_output_folder

        check_output_folder(output_dir)
        Path(output_dir).mkdir(exist_ok=True)
    calibrated = _calibrate(folder, ruler, logs, output_dir, notes, outputs)
    # The calibrated geometry is a valid --geometry: estimate every log with it, as a user would.
    calibrated_results = [estimate_log(folder / name, calibrated) for _, name, _ in logs]

    comparisons = []
    for (session_name, name, point), r, t, c in zip(
        logs, ruler_results, true_results, calibrated_results
    ):
        rc, tc = r.contacts[0], t.contacts[0]
        after = c.contacts[0].position
        comparisons.append(
            SessionComparison(
                session=session_name,
                log=name,
                truth=point,
                ruler_error=_error(rc.position, point),
                true_error=_error(tc.position, point),
                ruler_std=float(np.max(rc.std)),
                true_std=float(np.max(tc.std)),
                calibrated_error=None if after is None else _error(after, point),
                ruler_fits=_fits(rc),
                true_fits=_fits(tc),
                calibrated_fits=_fits(c.contacts[0]),
            )
        )
    if output_dir is not None:
        from lcest.atomic import atomic_open

        out = Path(output_dir)
        for label, results in (("ruler", ruler_results), ("true", true_results),
                               ("calibrated", calibrated_results)):
            target = out / f"estimate_{label}.json"
            with atomic_open(target) as handle:
                handle.write(dumps(estimate_document(results)) + "\n")
            outputs.append(str(target))
    return DemoResult(sessions=tuple(comparisons), calibration_notes=tuple(notes),
                      outputs=tuple(outputs))


def _calibrate(
    folder: Path,
    ruler: Any,
    logs: list[tuple[str, str, np.ndarray]],
    output_dir: str | os.PathLike[str] | None,
    notes: list[str],
    outputs: list[str],
) -> Any:
    """Calibrate the ruler geometry over one log per session plus the reference file.

    Returns the calibrated `Geometry` (written to ``output_dir`` when given).
    """
    from lcest.calib.calibrate import CalibrationOptions, calibrate
    from lcest.calib.reference import load_references
    from lcest.calib.report import calibrated_geometry
    from lcest.calib.sessions import load_sessions
    from lcest.geometry import geometry_to_yaml

    seen: set[str] = set()
    chosen: list[str] = []
    for session_name, name, _ in logs:
        if session_name not in seen:
            seen.add(session_name)
            chosen.append(str(folder / name))
    sessions = load_sessions(chosen, ruler)
    reference_file = folder / "puma_reference.yaml"
    references = load_references(reference_file, chosen, [c.name for c in ruler.contacts])
    # Leave-one-out is a check for users' own data; the demo keeps to the main result.
    result = calibrate(list(ruler.contacts), sessions, references,
                       CalibrationOptions(leave_one_out=False), source=str(ruler.path))
    if not result.converged:
        notes.append(f"calibrate did not converge: {result.message}")
    for param in result.parameters:
        if param.held:
            notes.append(f"held at prior: {param.label}: {param.reason}")
    target = Path(output_dir or folder) / "puma_calibrated.yaml"
    calibrated = calibrated_geometry(ruler, result, output=target.resolve(), logs=chosen,
                                     references=str(reference_file))
    if output_dir is not None:
        from lcest.atomic import atomic_open

        with atomic_open(target) as handle:
            handle.write(geometry_to_yaml(calibrated, target.resolve(),
                                          comment="calibrated by lcest demo"))
        outputs.append(str(target))
    return calibrated


def format_demo(result: DemoResult) -> str:
    """The demo's table: error of every estimate against the truth."""
    lines = [
        "lcest demo: a PUMA 560 rests its forearm edge (link 3) on an arm rest and rolls it over",
        "the contact (simulated as in Petrovskaya et al., ICRA 2007). Contact point error against",
        "the truth, with the ruler-measured edge, the true edge, and after `lcest calibrate`:",
        "",
        f"  {'session':8} {'log':16} {'ruler geometry':>15} {'true geometry':>15} {'calibrated':>12}",
    ]
    for c in result.sessions:
        calibrated = "n/a" if c.calibrated_error is None else units.mm(c.calibrated_error, digits=1)
        lines.append(
            f"  {c.session:8} {c.log:16} {units.mm(c.ruler_error, digits=1):>15} "
            f"{units.mm(c.true_error):>15} {calibrated:>12}"
        )
    ruler_errors = [c.ruler_error for c in result.sessions]
    true_errors = [c.true_error for c in result.sessions]
    lines += [
        "",
        f"  ruler geometry: off by {min(ruler_errors) * 1000:.0f}-{max(ruler_errors) * 1000:.0f} mm "
        "(the paper measured 34 mm)",
        f"  true geometry:  within {max(true_errors) * 1000:.2f} mm; the reported std is "
        f"{max(c.true_std for c in result.sessions) * 1000:.3f} mm at most",
    ]
    after = [c.calibrated_error for c in result.sessions if c.calibrated_error is not None]
    if after:
        lines.append(f"  calibrated:     within {max(after) * 1000:.1f} mm (the paper reached 4 mm)")
    lines.extend(_fit_summary(result))
    lines.extend(f"  note: {n}" for n in result.calibration_notes)
    return "\n".join(lines)


def _fit_summary(result: DemoResult) -> list[str]:
    """The misfit test's count per geometry: what ``lcest estimate`` would gate on (exit 3)."""
    parts = []
    for label, fits in (
        ("ruler", [c.ruler_fits for c in result.sessions]),
        ("true", [c.true_fits for c in result.sessions]),
        ("calibrated", [c.calibrated_fits for c in result.sessions]),
    ):
        tested = [f for f in fits if f is not None]
        if tested:
            parts.append(f"{label} {sum(tested)} of {len(tested)}")
    if not parts:
        return []
    return [
        f"  misfit test:    residuals consistent with joint noise: {', '.join(parts)} logs "
        "(lcest estimate exits 3 on a log that fails; the demo itself exits 0)"
    ]
