"""The observability figure: eigenvalues of each log's normal matrix against the
identifiability threshold, and the least constrained direction in 3-D."""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from lcest.plots.common import (
    _WEAK_COLOR,
    ContactTrace,
    FloatArray,
    Sweep,
    draw_sweep_3d,
    estimate_center,
    fmt_vector,
    trace_sweep,
)
from lcest.results import ContactEstimate

if TYPE_CHECKING:
    from matplotlib.artist import Artist
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure


_ORDINALS = ("1st", "2nd", "3rd", "4th", "5th", "6th")
#: Shapes whose identifiability against a point is how far the motion turned them.
_TURNED = ("edge", "face", "capsule")


@dataclass(frozen=True)
class Observability:
    """What one trace's identifiability verdict measures, in the verdict's own units.

    ``values`` ascending (weakest first); ``threshold`` the solver's floor in the same unit (None:
    no motion requirement for this pair); ``unit`` ("deg", "mm" or "" for unitless).
    """

    measure: str  # "turning angle" | "spread" | "eigenvalue"
    values: FloatArray
    threshold: float | None
    unit: str
    axis_label: str


def observability_measure(trace: ContactTrace) -> Observability:
    """The quantity the solver compares with its floor, for the figure.

    * Edges, faces and capsules against a point: the rms angle the motion turned the shape in
      each world direction, asin(sqrt(eigenvalue of S / n)) in degrees, against 0.5 deg
      (`lcest.linear.MIN_DIRECTION_SPREAD`), as the verdict's words say.
    * Points and spheres against a plane: the rms spread of the swept points along the two
      in-plane directions (mm); against a line: along the line (mm); against the spread the
      verdict required (`swept_spread_needed`).
    * Anything else: the eigenvalues of the normal matrix / n, relative to the largest
      (unitless), with no threshold (a robot point pins a point directly; nonlinear pairs are
      judged by their solver).
    """
    estimate = trace.estimate
    from lcest import linear

    if estimate.environment == "point" and estimate.shape_type in _TURNED:
        # S / n is a mean of sin^2 of the turning angles: asin(sqrt) reads it as an rms angle
        # (90 deg: a direction fully across the shape), the floor likewise.
        values = np.degrees(np.arcsin(np.sqrt(np.clip(np.sort(estimate.eigenvalues), 0.0, 1.0))))
        floor = math.degrees(math.asin(math.sqrt(linear.MIN_DIRECTION_SPREAD)))
        return Observability("turning angle", values, floor, "deg",
                             "rms turning angle, asin √(eigenvalue of S / n) (deg)")
    if estimate.environment in ("plane", "line") and estimate.shape_type in ("point", "sphere"):
        points = trace_sweep(trace).anchors
        centred = points - points.mean(axis=0)
        if estimate.plane is not None:
            normal = np.asarray(estimate.plane[0], dtype=np.float64)
            flat = centred - np.outer(centred @ normal, normal)
            spreads = np.linalg.svd(flat, compute_uv=False)[:2] / math.sqrt(max(len(points), 1))
        else:
            assert estimate.line is not None
            along = centred @ np.asarray(estimate.line[1], dtype=np.float64)
            spreads = np.array([math.sqrt(float(np.mean(along**2)))])
        needed = swept_spread_needed(estimate)
        return Observability("spread", np.sort(spreads) * 1000.0, needed * 1000.0, "mm",
                             "rms spread of the swept points (mm)")
    values = np.clip(np.sort(np.asarray(estimate.eigenvalues, dtype=np.float64)), 0.0, None)
    top = float(values[-1]) if values.size and values[-1] > 0 else 1.0
    return Observability("eigenvalue", values / top, None, "",
                         "eigenvalue / largest (unitless)")


def draw_observability_bars(
    ax: Axes,
    labels: Sequence[str],
    measures: Sequence[Observability],
) -> None:
    """Grouped bars of each group's values (weakest first) on a log scale, with its threshold.

    All ``measures`` must share one measure (one unit per axis).  The threshold of each group is
    a dashed line across it, labelled with its value and unit; bars below it are hatched: those
    directions were not explored enough.  Non-positive values are drawn at the bottom.
    """
    units = {m.unit for m in measures}
    if len(units) > 1:
        raise ValueError(f"one unit per axis; got {sorted(units)}")
    unit = units.pop() if units else ""
    count = max((m.values.size for m in measures), default=0)
    width = 0.8 / max(count, 1)
    floors = [m.threshold for m in measures if m.threshold is not None]
    positive = [float(x) for m in measures for x in m.values if np.isfinite(x) and x > 0]
    bottom = min(positive + floors) / 10 if positive or floors else 1e-12
    colours = ["#d62728", "#ff7f0e", "#1f77b4", "#2ca02c", "#8c564b", "#e377c2"]
    groups = np.arange(len(labels), dtype=np.float64)
    for j in range(count):
        xs = groups + (j - (count - 1) / 2) * width
        ys = np.array([float(m.values[j]) if j < m.values.size else np.nan for m in measures])
        ys = np.where(np.isfinite(ys) & (ys > 0), ys, bottom)
        name = "weakest" if j == 0 else ("strongest" if j == count - 1 else _ORDINALS[j])
        bars = ax.bar(xs, ys, width=width * 0.95, color=colours[j % len(colours)], label=name)
        for bar, y, m in zip(bars, ys, measures, strict=True):
            if m.threshold is not None and y < m.threshold:
                bar.set_hatch("//")
    labelled: set[float] = set()
    for x, m in zip(groups, measures, strict=True):
        if m.threshold is None:
            continue
        text = f"identifiability threshold ({m.threshold:.2g} {unit})".replace(" )", ")")
        ax.plot([x - 0.45, x + 0.45], [m.threshold, m.threshold], color="black", linestyle="--",
                linewidth=1.2, label=None if m.threshold in labelled else text)
        labelled.add(m.threshold)
    ax.set_yscale("log")
    top = max(positive + floors) if positive or floors else 1.0
    ax.set_ylim(bottom, top * (30 if unit != "deg" else 60))  # head room for the legend
    ax.set_xticks(groups, labels=list(labels))
    if measures:
        ax.set_ylabel(measures[0].axis_label)


def draw_directions_3d(
    ax: Axes,
    sweep: Sweep,
    estimate: ContactEstimate,
    *,
    length: float | None = None,
) -> None:
    """The sweep with the weakest world direction through the estimate as a double arrow.

    ``length`` defaults to half the sweep's extent (metres).  Only for point environments: for
    planes and lines the weak direction is a parameter combination, named in the title, and the
    estimated plane is drawn instead.
    """
    draw_sweep_3d(ax, sweep, estimate=estimate, alpha=0.25)
    # Draw in call order: mplot3d's depth sorting would hide the arrow behind the edges.
    ax.computed_zorder = False  # type: ignore[attr-defined]
    center = estimate_center(estimate)
    if center is None:
        center = sweep.anchors.mean(axis=0)
    extent = float(np.max(np.ptp(sweep.points, axis=0))) if len(sweep) else 0.1
    reach = extent / 2 if length is None else length
    weak = np.asarray(estimate.weak_direction, dtype=np.float64)
    if estimate.environment == "point" and weak.shape == (3,) and np.linalg.norm(weak) > 0:
        for sign in (1.0, -1.0):
            ax.quiver(*center, *(sign * reach * weak), color=_WEAK_COLOR, linewidth=2.5,  # type: ignore[misc]
                      arrow_length_ratio=0.15, zorder=10,
                      label="weakest direction" if sign > 0 else None)


def weakest_words(estimate: ContactEstimate) -> str:
    """The least determined direction in words: a world direction for point environments, the
    leading parameters of the combination for planes and lines (``0.98 tilt_2 + 0.17 offset``)."""
    weak = np.asarray(estimate.weak_direction, dtype=np.float64)
    if estimate.environment == "point":
        return f"weakest world direction {fmt_vector(weak)}"
    names = estimate.parameter_names
    order = np.argsort(-np.abs(weak))
    terms = [f"{weak[i]:+.2f} {names[i]}" for i in order if abs(weak[i]) >= 0.1 and i < len(names)]
    return "least determined parameter combination: " + " ".join(terms).lstrip("+")


def observability_figure(figure: Figure, traces: Sequence[ContactTrace]) -> None:
    """Per kind of measure, bars of what the verdict measures (turning angle in deg, spread in mm,
    relative eigenvalues) against the threshold in the same unit; below, one 3-D panel per trace
    with the sweep and the least constrained direction (legend under the panel)."""
    count = len(traces)
    measures = [observability_measure(t) for t in traces]
    kinds = list(dict.fromkeys(m.measure for m in measures))
    grid = figure.add_gridspec(2, max(count, len(kinds), 1), height_ratios=[1.0, 1.3])
    columns = max(count, len(kinds), 1)
    edges = np.linspace(0, columns, len(kinds) + 1).round().astype(int) if kinds else []
    for k, measure in enumerate(kinds):
        ax = figure.add_subplot(grid[0, edges[k]:edges[k + 1]])
        chosen = [(t, m) for t, m in zip(traces, measures, strict=True) if m.measure == measure]
        draw_observability_bars(ax, [f"{Path(t.log).name}\n{t.contact.name}" for t, _ in chosen],
                                [m for _, m in chosen])
        ax.legend(loc="upper left", ncols=4, framealpha=0.85, fontsize=7)
        ax.set_title(
            {"turning angle": "How far the motion turned the shape in each world direction",
             "spread": "How far the contact point moved over the environment",
             "eigenvalue": "Eigenvalues of the normal matrix (no motion threshold for this pair)",
             }[measure] + ("\n(hatched bars below the dashed line: not identifiable)"
                           if measure != "eigenvalue" else ""),
            fontsize=9,
        )
    for col, trace in enumerate(traces):
        ax3 = figure.add_subplot(grid[1, col], projection="3d")
        draw_directions_3d(ax3, trace_sweep(trace), trace.estimate)
        verdict = "identifiable" if trace.estimate.identifiable else "NOT identifiable"
        ax3.set_title(f"{Path(trace.log).name}: {trace.contact.name}, {verdict}\n"
                      f"{weakest_words(trace.estimate)}", fontsize=8)
    # One legend for the 3-D row, under it: a legend inside a cube hides the sweep.
    entries: dict[str, Artist] = {}
    for ax3 in (a for a in figure.axes if a.name == "3d"):
        for handle, label in zip(*ax3.get_legend_handles_labels(), strict=True):
            # "edge poses (1200 samples), 150 drawn": the counts belong to one panel only
            entries.setdefault(re.sub(r" \(\d+.*$", "", label) if count > 1 else label, handle)
    if entries:
        figure.legend(list(entries.values()), list(entries), loc="outside lower center",
                      ncols=min(len(entries), 4), fontsize=7, framealpha=0.85)
    figure.suptitle("Observability of the contact from the logged motion")


def identifiability_threshold(estimate: ContactEstimate) -> float | None:
    """The solvers' floor on the eigenvalues of S / n for this kind of contact (None if none).

    Edges and faces against a point: the angular spread `lcest.linear.MIN_DIRECTION_SPREAD`
    (rad^2).  Points against a plane or line: the squared rms spread of the swept points the
    solver requires, ``spread_needed^2`` (m^2, from the residuals' white jitter).  A robot
    point against a point has no motion requirement.  The figure shows these in the verdict's
    units instead (`observability_measure`).
    """
    from lcest import linear

    if estimate.environment == "point":
        if estimate.shape_type in _TURNED:
            return float(linear.MIN_DIRECTION_SPREAD)
        return None
    return swept_spread_needed(estimate) ** 2


def swept_spread_needed(estimate: ContactEstimate) -> float:
    """The rms spread (m) of the swept points the solver's plane/line verdict required (the
    estimate's ``spread_needed``; older results: ten sigma, floored)."""
    if estimate.spread_needed is not None:
        return float(estimate.spread_needed)
    from lcest import linear

    return max(float(linear.MIN_SPATIAL_SPREAD), float(linear.SPREAD_PER_SIGMA) * estimate.sigma)


def figure_size(rows: int) -> tuple[float, float]:
    """Inches for an observability figure of ``rows`` traces (one 3-D panel each)."""
    return (max(8.0, 4.2 * rows), 8.5)


draw_figure = observability_figure
