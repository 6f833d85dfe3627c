"""The calibration figure, drawn from the `CalibrationResult` of the library calibration that
``lcest calibrate`` runs (`lcest.calib.run.calibrate_logs`): one code path for both."""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from lcest.plots.common import (
    _EST_COLOR,
    _TRUTH_COLOR,
    FigureOptions,
    FloatArray,
    figure_format,
    new_figure,
    plot_style,
    save_figure,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from lcest.calib.calibrate import CalibrationOptions, CalibrationResult
    from lcest.estimate import EstimateOptions
    from lcest.geometry import Geometry
    from lcest.plots.kinds import PlotRequest


#: Two-sided 95 % normal quantile: the error bars drawn are +- this many std.
K95 = 1.959963984540054
_AXIS_OFFSETS = np.array([-0.25, 0.0, 0.25])  # x, y, z markers of one log
_CHECK_STYLES: tuple[tuple[str, str, str, str], ...] = (
    # (attribute, marker, colour, legend label)
    ("reference", "X", _TRUTH_COLOR, "reference point"),
    ("truth", "P", "#17becf", "truth (simulation)"),
    ("check", "d", "#ff7f0e", "re-estimate with the calibrated file"),
)


@dataclass(frozen=True)
class CalibrationPoint:
    """One contact in one log: environment point with the nominal (``before``) and calibrated
    (``after``, with per-axis ``after_std``) geometry, plus an independent reference, the truth,
    and the estimate from a calibrated geometry file (``check``) when known.  World, metres."""

    log: str
    contact: str
    before: FloatArray
    after: FloatArray
    after_std: FloatArray
    reference: FloatArray | None = None
    truth: FloatArray | None = None
    check: FloatArray | None = None


@dataclass(frozen=True)
class CalibrationParameterBar:
    """One shared parameter: change from nominal (m or rad), its std, prior std, held or not."""

    label: str
    kind: str  # "length" | "angle"
    offset: float
    std: float
    prior_std: float | None
    held: bool
    reason: str = ""


@dataclass(frozen=True)
class LogResidual:
    """rms distance (m) of one contact in one log with the nominal and the calibrated geometry."""

    log: str
    contact: str
    before: float
    after: float


@dataclass(frozen=True)
class CalibrationPlotData:
    """What the calibration figure shows (built from a `CalibrationResult`)."""

    points: tuple[CalibrationPoint, ...]
    parameters: tuple[CalibrationParameterBar, ...]
    singular_values: FloatArray
    singular_threshold: float
    motion_information: FloatArray
    motion_threshold: float
    converged: bool
    confounds: tuple[str, ...]
    residuals: tuple[LogResidual, ...] = ()


def calibration_data(
    result: CalibrationResult,
    *,
    truths: Mapping[tuple[str, str], FloatArray] | None = None,
    checks: Mapping[tuple[str, str], FloatArray] | None = None,
) -> CalibrationPlotData:
    """Plot data from a `lcest.calib.calibrate.CalibrationResult` (point environments drawn).

    Every number is the result's own: nothing is re-estimated here.
    """
    from lcest.calib import identifiability

    points = []
    for entry in result.logs:
        if entry.environment != "point":
            continue
        key = (entry.log, entry.contact)
        points.append(
            CalibrationPoint(
                log=entry.log,
                contact=entry.contact,
                before=np.asarray(entry.before, dtype=np.float64)[:3],
                after=np.asarray(entry.after, dtype=np.float64)[:3],
                after_std=np.asarray(entry.after_std, dtype=np.float64)[:3],
                reference=None if entry.reference is None else np.asarray(entry.reference)[:3],
                truth=None if truths is None else truths.get(key),
                check=None if checks is None else checks.get(key),
            )
        )
    parameters = tuple(
        CalibrationParameterBar(
            p.label,
            p.kind,
            float(p.offset),
            float(p.std),
            None if p.prior_std is None else float(p.prior_std),
            bool(p.held),
            p.reason,
        )
        for p in result.parameters
        if p.free
    )
    ident = result.identifiability
    return CalibrationPlotData(
        points=tuple(points),
        parameters=parameters,
        singular_values=np.asarray(ident.singular_values, dtype=np.float64),
        singular_threshold=math.sqrt(float(identifiability.DETERMINED)),
        motion_information=np.asarray(ident.motion_information, dtype=np.float64),
        motion_threshold=float(identifiability.MOTION_FLOOR),
        converged=bool(result.converged),
        confounds=tuple(c.words for c in result.confounds),
        residuals=tuple(
            LogResidual(e.log, e.contact, float(e.rms_before), float(e.rms_after))
            for e in result.logs
        ),
    )


def _log_label(log: str, contact: str, contacts: int) -> str:
    return Path(log).name if contacts <= 1 else f"{Path(log).name}\n{contact}"


def _per_log_axis_ticks(ax: Axes, labels: Sequence[str]) -> None:
    """Major ticks name the world axis of each marker, minor ticks (below) the log."""
    count = len(labels)
    ax.set_xticks(
        (np.arange(count)[:, None] + _AXIS_OFFSETS[None, :]).ravel(), labels=list("xyz") * count
    )
    ax.set_xticks(np.arange(count), labels=list(labels), minor=True)
    ax.tick_params(axis="x", which="minor", length=0, pad=16)
    ax.xaxis.remove_overlapping_locs = False  # the log label sits under the middle (y) column
    ax.grid(False, axis="x", which="both")
    ax.set_xlim(-0.6, count - 0.4)


def draw_point_changes(ax: Axes, points: Sequence[CalibrationPoint]) -> None:
    """How far calibration moved each log's contact point: calibrated minus nominal-geometry
    point per world axis (mm), as bars.  This is the ruler error's effect: centimetres."""
    contacts = len({p.contact for p in points})
    colours = ("#1f77b4", "#ff7f0e", "#2ca02c")
    for i, point in enumerate(points):
        change_mm = (point.after - point.before) * 1000.0
        for axis in range(3):
            ax.bar(
                i + _AXIS_OFFSETS[axis],
                change_mm[axis],
                width=0.22,
                color=colours[axis],
                label=f"world {'xyz'[axis]}" if i == 0 else None,
            )
    ax.axhline(0.0, color="0.4", linewidth=0.8)
    _per_log_axis_ticks(ax, [_log_label(p.log, p.contact, contacts) for p in points])
    ax.set_ylabel("calibrated − nominal-geometry point (mm)")


def draw_point_errors(ax: Axes, points: Sequence[CalibrationPoint]) -> list[str]:
    """The calibrated point's 95 % interval per world axis (mm, centred on zero) and, where
    known, the reference, the truth and the re-estimate with the calibrated file relative to it.

    Returns the names of the comparisons drawn (``"reference"``, ``"truth"``, ``"check"``), so
    the caller's title promises only what is there.
    """
    contacts = len({p.contact for p in points})
    drawn: list[str] = []
    for i, point in enumerate(points):
        xs = i + _AXIS_OFFSETS
        ax.errorbar(
            xs,
            np.zeros(3),
            yerr=K95 * point.after_std * 1000.0,
            fmt="*",
            color=_EST_COLOR,
            markersize=8,
            capsize=3,
            zorder=2,
            label="calibrated point ± 95 %" if i == 0 else None,
        )
        for attribute, marker, colour, label in _CHECK_STYLES:
            value = getattr(point, attribute)
            if value is None:
                continue
            ax.plot(
                xs,
                (np.asarray(value, dtype=np.float64)[:3] - point.after) * 1000.0,
                marker,
                color=colour,
                markersize=6,
                markeredgecolor="black",
                markeredgewidth=0.5,
                linestyle="none",
                zorder=3,
                label=None if attribute in drawn else label,
            )
            if attribute not in drawn:
                drawn.append(attribute)
    ax.axhline(0.0, color="0.6", linewidth=0.8)
    _per_log_axis_ticks(ax, [_log_label(p.log, p.contact, contacts) for p in points])
    ax.set_ylabel("relative to the calibrated point (mm)")
    return drawn


def parameter_in_units(value: float, kind: str) -> float:
    """A shape parameter's change (or std) in the unit the figure and ``lcest calibrate``'s text
    show: mm for lengths; deg for angles, whose values are tangents of the tilt
    (`lcest.calib.report` prints ``degrees(atan(offset))`` too)."""
    if not math.isfinite(value):
        return value
    return value * 1000.0 if kind == "length" else math.degrees(math.atan(value))


def draw_parameter_changes(
    ax: Axes, parameters: Sequence[CalibrationParameterBar], *, kind: str
) -> None:
    """Change from nominal of the ``kind`` parameters ("length": mm, "angle": deg) with 95 %
    bars; the prior's 95 % range as a light band; parameters held at their prior in grey."""
    unit = "mm" if kind == "length" else "deg"
    rows = [p for p in parameters if p.kind == kind][::-1]  # first parameter at the top
    held_seen = free_seen = prior_seen = False
    for y, p in enumerate(rows):
        if p.prior_std is not None and math.isfinite(p.prior_std):
            half = K95 * parameter_in_units(p.prior_std, kind)
            ax.barh(y, 2 * half, left=-half, height=0.6, color="0.92", edgecolor="0.8",
                    label=None if prior_seen else "prior 95 %")
            prior_seen = True
        err = K95 * parameter_in_units(p.std, kind) if math.isfinite(p.std) else 0.0
        label = None
        if p.held and not held_seen:
            label, held_seen = "held at prior (not determined)", True
        elif not p.held and not free_seen:
            label, free_seen = "calibrated ± 95 %", True
        ax.errorbar(parameter_in_units(p.offset, kind), y, xerr=err, fmt="o",
                    color="0.6" if p.held else "#1f77b4", capsize=3, label=label)
    ax.set_yticks(np.arange(len(rows)), labels=[p.label for p in rows])
    ax.set_ylim(-0.6, len(rows) - 0.4)
    ax.axvline(0.0, color="0.5", linewidth=0.8)
    ax.set_xlabel(f"change from nominal ({unit})")
    if not rows:
        ax.text(0.5, 0.5, f"no {kind} parameters calibrated", transform=ax.transAxes,
                ha="center", va="center", color="0.4")
        ax.set_yticks([])


def draw_residual_change(ax: Axes, residuals: Sequence[LogResidual]) -> None:
    """rms distance per log with the nominal and with the calibrated geometry (mm)."""
    contacts = len({r.contact for r in residuals})
    xs = np.arange(len(residuals), dtype=np.float64)
    before = np.array([r.before for r in residuals]) * 1000.0
    after = np.array([r.after for r in residuals]) * 1000.0
    ax.bar(xs - 0.2, before, width=0.38, color="0.65", label="nominal (ruler) geometry")
    ax.bar(xs + 0.2, after, width=0.38, color="#1f77b4", label="calibrated geometry")
    ax.set_xticks(xs, labels=[_log_label(r.log, r.contact, contacts) for r in residuals])
    ax.grid(False, axis="x")
    ax.set_ylabel("rms residual distance (mm)")


def draw_singular_values(
    ax: Axes, values: FloatArray, threshold: float, *, label: str, colour: str = "#1f77b4"
) -> None:
    """Values (descending) on a log scale as markers against their 1-based index (integer
    ticks), with the threshold below which a combination counts as undetermined; values below
    it are drawn hollow.  The threshold is unitless like the values."""
    from matplotlib.ticker import MaxNLocator

    v = np.asarray(values, dtype=np.float64)
    x = np.arange(1, v.size + 1)
    positive = np.where(v > 0, v, np.nan)
    good = positive >= threshold
    ax.plot(x[good], positive[good], "o", color=colour, label=label)
    if np.any(~good):
        ax.plot(x[~good], positive[~good], "o", markerfacecolor="none", color=colour,
                label=f"{label}: below threshold")
    ax.axhline(threshold, color=colour, linestyle="--", linewidth=1.0,
               label=f"threshold for {label} ({threshold:.2g})")
    ax.set_yscale("log")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("combination of parameters (strongest first)")


def calibration_figure(figure: Figure, data: CalibrationPlotData, *, title: str = "") -> None:
    """Six panels, each on the scale of what it shows.

    Top: how far calibration moved each log's point (centimetres with ruler geometry) and the
    calibrated point against its checks (millimetres: reference, truth, re-estimate), so the
    large change does not squash the small remaining error.  Middle: length parameters (mm) and
    angle parameters (deg), each on its own axis.  Bottom: rms residual per log before and
    after, and the identifiability spectrum.
    """
    grid = figure.add_gridspec(3, 2, height_ratios=[1.15, 1.0, 1.0])
    if data.points:
        ax_change = figure.add_subplot(grid[0, 0])
        draw_point_changes(ax_change, data.points)
        ax_change.set_title("Contact point moved by calibration, per log and world axis")
        ax_change.margins(y=0.2)
        ax_change.legend(loc="best", ncols=3, framealpha=0.9, fontsize=7)
        ax_error = figure.add_subplot(grid[0, 1])
        drawn = draw_point_errors(ax_error, data.points)
        names = {"reference": "references", "truth": "truth", "check": "re-estimate"}
        against = ", ".join(names[d] for d in drawn)
        ax_error.set_title(
            f"Calibrated point against {against} (mm)" if drawn
            else "Calibrated point: 95 % interval per world axis (no reference or truth given)"
        )
        ax_error.margins(y=0.3)  # head room: the legend sits above the markers
        ax_error.legend(loc="upper center", ncols=2, framealpha=0.9, fontsize=7)
    ax_len = figure.add_subplot(grid[1, 0])
    draw_parameter_changes(ax_len, data.parameters, kind="length")
    ax_len.set_title("Length parameters: change from nominal (mm)")
    ax_ang = figure.add_subplot(grid[1, 1])
    draw_parameter_changes(ax_ang, data.parameters, kind="angle")
    ax_ang.set_title("Angle parameters: change from nominal (deg)")
    for ax in (ax_len, ax_ang):
        if ax.get_legend_handles_labels()[1]:
            ax.legend(loc="best", framealpha=0.9, fontsize=7)
    ax_rms = figure.add_subplot(grid[2, 0])
    draw_residual_change(ax_rms, data.residuals)
    ax_rms.set_title("Residual distance per log")
    ax_rms.legend(loc="best", framealpha=0.9, fontsize=7)
    ax_sv = figure.add_subplot(grid[2, 1])
    draw_singular_values(ax_sv, data.singular_values, data.singular_threshold,
                         label="singular values (prior-whitened Jacobian)")
    if data.motion_information.size:
        draw_singular_values(ax_sv, data.motion_information, data.motion_threshold,
                             label="information per sample", colour="#ff7f0e")
    ax_sv.set_ylabel("unitless (1 = as informative as the prior)")
    ax_sv.legend(loc="best", framealpha=0.9, fontsize=7)
    ax_sv.set_title("Identifiability of the shape parameters")
    words = "converged" if data.converged else "DID NOT CONVERGE"
    head = title or "Calibration"
    if data.confounds:
        import textwrap

        head += "\n" + textwrap.shorten("Not determined: " + "; ".join(data.confounds), 220)
    figure.suptitle(f"{head} ({words})", fontsize=10)


def build_calibration_figure(
    data: CalibrationPlotData, options: FigureOptions | None = None, *, title: str = ""
) -> Figure:
    """The calibration Figure (not saved)."""
    options = options or FigureOptions()
    figure = new_figure(options.size or (13.0, 11.0), options.dpi)
    calibration_figure(figure, data, title=title)
    return figure


def render_calibration_data(
    data: CalibrationPlotData,
    path: str | os.PathLike[str],
    *,
    options: FigureOptions | None = None,
    title: str = "",
) -> Path:
    """Draw and save the calibration figure."""
    options = options or FigureOptions()
    if os.fspath(path) != "-":
        figure_format(path)
    with plot_style():
        figure = build_calibration_figure(data, options, title=title)
    return save_figure(figure, path, dpi=options.dpi, fmt=options.format)


def calibration_options(options: EstimateOptions) -> CalibrationOptions:
    """The `CalibrationOptions` of ``lcest calibrate`` for a plot's estimate ``options``: the
    calibrate defaults, with the plot's loss, robust scale (metres in both) and sigma.
    Leave-one-out is skipped (not drawn; it does not change the calibrated values)."""
    from dataclasses import replace

    from lcest.calib.calibrate import CalibrationOptions

    return replace(CalibrationOptions(), loss=options.loss, f_scale=options.f_scale,
                   sigma=options.sigma, leave_one_out=False)


def plot_data(
    logs: Sequence[str],
    geometry: Geometry,
    *,
    options: EstimateOptions,
    calibration: CalibrationOptions | None = None,
    reference: str | None = None,
    calibrated: str | None = None,
    truths: Mapping[tuple[str, str], FloatArray] | None = None,
) -> tuple[CalibrationResult, CalibrationPlotData]:
    """Run the calibration ``lcest calibrate`` runs and collect what the figure shows.

    `lcest.calib.run.calibrate_logs` reads ``logs`` with ``options`` (topic, window), loads the
    ``reference`` file with the same checks and calibrates with ``calibration`` (a
    `CalibrationOptions`; None: `calibration_options` of ``options``).  ``calibrated`` (a geometry
    file from ``lcest calibrate``) adds each log's estimate with that file, a check that it
    reproduces the calibrated points.  Returns (the `CalibrationResult`, the plot data).
    """
    from lcest.calib.run import calibrate_logs
    from lcest.estimate import estimate_log
    from lcest.geometry import load_geometry

    result = calibrate_logs(
        logs, geometry, reference=reference, output=None,
        options=calibration if calibration is not None else calibration_options(options),
        read=options, contact=options.contact,
    )
    checks: dict[tuple[str, str], FloatArray] = {}
    if calibrated is not None:
        refined = load_geometry(calibrated)
        for log_path in logs:
            for estimate in estimate_log(log_path, refined, options).contacts:
                if estimate.position is not None:
                    checks[(log_path, estimate.name)] = estimate.position
    return result, calibration_data(result, truths=truths, checks=checks)


def render_calibration(
    logs: Sequence[str],
    geometry: Geometry,
    path: str | os.PathLike[str],
    *,
    options: EstimateOptions,
    figure_options: FigureOptions | None = None,
    calibration: CalibrationOptions | None = None,
    reference: str | None = None,
    calibrated: str | None = None,
    truths: Mapping[tuple[str, str], FloatArray] | None = None,
) -> Path:
    """Calibrate ``logs`` from the nominal ``geometry`` exactly as ``lcest calibrate`` does
    (`plot_data`) and draw the result."""
    _, data = plot_data(logs, geometry, options=options, calibration=calibration,
                        reference=reference, calibrated=calibrated, truths=truths)
    return render_calibration_data(data, path, options=figure_options,
                                   title=calibration_title(geometry, logs))


def calibration_title(geometry: Geometry, logs: Sequence[str]) -> str:
    return f"Calibration of {Path(str(geometry.path)).name} from {len(logs)} log(s)"


def plot(request: PlotRequest) -> Path:
    """``lcest plot --kind calibration``."""
    from lcest.plots.traces import truth_points

    truths = (
        truth_points(request.truth, request.logs, request.geometry)
        if request.truth is not None
        else None
    )
    return render_calibration(
        request.logs, request.geometry, request.output, options=request.options,
        figure_options=request.figure, calibration=request.calibration,
        reference=request.reference, calibrated=request.calibrated, truths=truths,
    )
