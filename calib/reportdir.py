"""The report folder of an ``lcest calibrate`` run (report.md, report.html, report.json).

Calibration's report lives with calibration: the core `lcest.reportdir` (the document model, its
Markdown and HTML renderings, the folder writer and the estimate report) knows nothing of
`lcest.calib`; this module builds a calibration's sections from its `CalibrationResult` and
writes them through `lcest.reportdir.write_report_folder`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from lcest.calib.calibrate import CalibrationResult
from lcest.calib.report import (
    fit_lines,
    gauges,
    log_cells,
    loo_warnings,
    parameter_status,
    render_text,
    result_document,
)
from numpy.typing import NDArray

from lcest import units
from lcest.reportdir import (
    REPORT_DPI,
    Document,
    FigureRef,
    Section,
    Table,
    result_notes,
    text_output_section,
    write_report_folder,
)

FloatArray = NDArray[np.float64]


def calibration_sections(result: CalibrationResult) -> list[Section]:
    """Parameter and per-log tables, and the identifiability findings in words."""
    params = []
    for p in result.parameters:
        length = p.kind == "length"

        def fmt(value: float | None, length: bool = length) -> str:
            if value is None:
                return "n/a"  # no prior
            if length:
                return units.mm(value, significant=True)
            return units.deg(units.tilt_deg(value), significant=True)  # a tangent-space tilt

        params.append((p.label, fmt(p.offset), fmt(p.std), fmt(p.prior_std),
                       parameter_status(p, result), p.reason))
    # A plane's or line's change is a distance and a tilt, each with its unit (calib.report).

    logs = []
    for e in result.logs:
        cells = log_cells(e)
        logs.append(
            (
                Path(e.log).name,
                e.contact,
                cells["nominal"],
                cells["calibrated"],
                cells["std"],
                cells["moved"],
                cells["reference"],
                units.mm(e.rms_before, significant=True),
                units.mm(e.rms_after, significant=True),
            )
        )
    findings = [f"Warning: {w}" for w in loo_warnings(result)]
    findings += [f"{c.words} Recommendation: {c.recommendation}" for c in result.confounds]
    findings += [f"{Path(name).name}: {words}; left out of the calibration"
                 for name, words in result.motionless.items()]
    findings += [g.words for g in result.environment_gaps]  # the words name the log
    # Errors-in-variables bias corrections large against the std (weakly determined parameters).
    findings += [p.note for p in result.parameters if p.note]
    findings += [line for line in fit_lines(result) if line]
    if not findings:
        findings = ["Every shape parameter combination is determined by the logs."]
    verdict = "converged" if result.converged else f"did NOT converge: {result.message}"
    return [
        Section(
            "Shape parameters",
            paragraphs=[
                f"Joint refinement {verdict} ({result.nfev} evaluations). Offsets are changes from "
                "the nominal geometry; parameters held at their prior were not determined by the "
                "data and keep their nominal value."
            ],
            tables=[Table(("parameter", "change", "std", "prior std", "status", "why"), tuple(params))],
        ),
        Section(
            "Contact points per log",
            paragraphs=[
                "Environment feature (a point; a plane's normal and offset; a line's point and "
                "direction) with the nominal geometry and after calibration (world frame), its "
                "std, how far calibration moved it (a plane: offset change and normal tilt; a "
                "line: move across it and tilt), and a point's distance from an independent "
                "reference."
            ],
            tables=[
                Table(
                    (
                        "log",
                        "contact",
                        "nominal geometry",
                        "calibrated",
                        "std",
                        "moved by",
                        "from reference",
                        "rms residual before",
                        "rms residual after",
                    ),
                    tuple(logs),
                )
            ],
        ),
        Section("Identifiability", paragraphs=findings),
        Section("Verdicts, warnings and notes", paragraphs=calibration_notes(result)),
        text_output_section("lcest calibrate", render_text(result)),
    ]


def calibration_notes(result: CalibrationResult) -> list[str]:
    """The fit's verdict, then every warning, reason and note the result carries
    (`result_notes`: parameters held at their prior and why, bias notes, confounds, logs the
    motion does not determine, leave-one-out and misfit warnings, ...), and the gauges."""
    verdict = ("The joint refinement converged." if result.converged
               else f"The joint refinement did NOT converge: {result.message}")
    held = [p.label for p in result.parameters if p.held]
    if held:
        verdict += f" Held at their prior (not determined by the data): {', '.join(held)}."
    return [verdict, *result_notes(result), *(f"gauge: {g}" for g in gauges(result))]


def write_calibration_report(
    directory: str | os.PathLike[str],
    result: CalibrationResult,
    *,
    title: str = "lcest calibrate report",
    calibrated_yaml: str | None = None,
    truths: Mapping[tuple[str, str], FloatArray] | None = None,
    dpi: int = REPORT_DPI,
    output: str | None = None,
    reasons: Sequence[str] | None = None,
) -> Path:
    """The report folder of an ``lcest calibrate`` run from its `CalibrationResult`.

    report.json is the calibration document (`lcest.calib.report.result_document`, the same as
    ``lcest calibrate --json``); ``output`` is the calibrated geometry file it names.

    ``calibrated_yaml`` (the text of the written geometry file) is included verbatim;
    ``truths`` maps (log, contact) to true environment points for the figure.
    """
    from lcest import plots

    document = Document(
        title,
        [
            f"{len({e.log for e in result.logs})} log(s), {len(result.parameters)} shape "
            f"parameter(s), {sum(1 for p in result.parameters if p.held)} held at their prior. "
            "Positions are world-frame metres."
        ],
        calibration_sections(result),
    )
    if calibrated_yaml is not None:
        document.sections.append(Section("Calibrated geometry file", code=[calibrated_yaml]))

    def figures(folder: Path) -> tuple[list[Section], dict[str, bytes]]:
        name = "calibration.png"
        plots.render_calibration_data(
            plots.calibration_data(result, truths=truths),
            folder / name,
            options=plots.FigureOptions(dpi=dpi),
            title=title,
        )
        return (
            [
                Section(
                    "Figures",
                    figures=[
                        FigureRef(
                            name,
                            "Contact points per log relative to the calibrated estimate, parameter "
                            "changes with 95 % intervals (grey: held at prior), identifiability "
                            "spectrum.",
                        )
                    ],
                )
            ],
            {name: (folder / name).read_bytes()},
        )

    return write_report_folder(directory, document, result_document(result, output, reasons=reasons),
                               writer=figures)
