"""The observability figure: eigenvalues of each log's normal matrix against the
identifiability threshold, and the least constrained direction in 3-D."""

from __future__ import annotations

from collections.abc import Sequence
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
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure


def observability_ylabel(estimates: Sequence[ContactEstimate]) -> str:
    """Axis label for the normal-matrix eigenvalues of these contacts, with their unit."""
    kinds = {
        "angle" if e.environment == "point" and e.shape_type in ("edge", "face", "capsule")
        else "space" if e.environment == "point" else "mixed"
        for e in estimates
    }
    if kinds == {"angle"}:
        return "eigenvalue of S / n (rad², squared angular spread)"
    if kinds == {"space"}:
        return "eigenvalue of S / n (m²)"
    return "eigenvalue of S / n (rad² for edges and faces, m² for swept points)"


def draw_eigenvalues(
    ax: Axes,
    labels: Sequence[str],
    eigenvalues: Sequence[FloatArray],
    *,
    thresholds: Sequence[float | None] | None = None,
    ylabel: str = "eigenvalue",
    names: Sequence[str] = ("λ1 (weakest)", "λ2", "λ3", "λ4"),
) -> None:
    """Grouped bars of each group's eigenvalues (ascending) on a log scale, with its threshold.

    One group per label; ``thresholds`` gives each group's identifiability floor, drawn as a
    dashed line across the group.  Bars below it are hatched: those directions were not
    explored enough.  Non-positive eigenvalues are drawn at the bottom of the axis.
    """
    count = max((len(v) for v in eigenvalues), default=0)
    width = 0.8 / max(count, 1)
    floors = [t for t in (thresholds or ()) if t is not None]
    positive = [float(x) for v in eigenvalues for x in v if np.isfinite(x) and x > 0]
    bottom = min(positive + floors) / 10 if positive else 1e-12
    colours = ["#d62728", "#ff7f0e", "#1f77b4", "#2ca02c", "#8c564b", "#e377c2"]
    groups = np.arange(len(labels), dtype=np.float64)
    per_group = list(thresholds) if thresholds is not None else [None] * len(labels)
    for j in range(count):
        xs = groups + (j - (count - 1) / 2) * width
        ys = np.array([float(v[j]) if j < len(v) else np.nan for v in eigenvalues])
        ys = np.where(np.isfinite(ys) & (ys > 0), ys, bottom)
        bars = ax.bar(xs, ys, width=width * 0.95, color=colours[j % len(colours)],
                      label=names[j] if j < len(names) else f"λ{j + 1}")
        for bar, y, floor in zip(bars, ys, per_group, strict=True):
            if floor is not None and y < floor:
                bar.set_hatch("//")
    labelled = False
    for x, floor in zip(groups, per_group, strict=True):
        if floor is None:
            continue
        ax.plot([x - 0.45, x + 0.45], [floor, floor], color="black", linestyle="--",
            linewidth=1.2,
            label=None if labelled else f"identifiability threshold ({floor:.2g})",
        )
        labelled = True
    ax.set_yscale("log")
    # Head room above the tallest bar so the legend (drawn by the caller) does not hide bars.
    top = max(positive + floors) if positive or floors else 1.0
    ax.set_ylim(bottom, top * 30)
    ax.set_xticks(groups)
    ax.set_xticklabels(list(labels))
    ax.set_ylabel(ylabel)


def draw_directions_3d(
    ax: Axes,
    sweep: Sweep,
    estimate: ContactEstimate,
    *,
    length: float | None = None,
) -> None:
    """The sweep with the weakest world direction through the estimate as a double arrow.

    ``length`` defaults to a third of the sweep's extent (metres).  Only for point environments:
    for planes and lines the weak direction is a parameter combination, named in the title.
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
    # For planes and lines the weak direction lives in parameter space, not in the world.
    if estimate.environment == "point" and weak.shape == (3,) and np.linalg.norm(weak) > 0:
        for sign in (1.0, -1.0):
            ax.quiver(*center, *(sign * reach * weak), color=_WEAK_COLOR, linewidth=2.5,  # type: ignore[misc]
                      arrow_length_ratio=0.15, zorder=10,
                      label="weakest direction" if sign > 0 else None)

def observability_figure(figure: Figure, traces: Sequence[ContactTrace]) -> None:
    """Eigenvalues of each trace's normal matrix (log scale, threshold) and the weak direction.

    Top: grouped bars per (log, contact).  Below: one 3-D panel per trace with the sweep and the
    least-constrained world direction through the estimate.
    """
    count = len(traces)
    grid = figure.add_gridspec(2, max(count, 1), height_ratios=[1.0, 1.2])
    ax = figure.add_subplot(grid[0, :])
    labels = [f"{Path(t.log).name}\n{t.contact.name}" for t in traces]
    estimates = [t.estimate for t in traces]
    draw_eigenvalues(ax, labels, [e.eigenvalues for e in estimates],
                     thresholds=[identifiability_threshold(e) for e in estimates],
                     ylabel=observability_ylabel(estimates))
    ax.legend(loc="upper left", ncols=4, framealpha=0.85, fontsize=8)
    ax.set_title(
        "How well the motion constrains each world direction (bars below the dashed line: not identifiable)",
        fontsize=9,
    )
    for col, trace in enumerate(traces):
        ax3 = figure.add_subplot(grid[1, col], projection="3d")
        draw_directions_3d(ax3, trace_sweep(trace), trace.estimate)
        verdict = "identifiable" if trace.estimate.identifiable else "NOT identifiable"
        weak = fmt_vector(trace.estimate.weak_direction)
        what = (
            "world direction"
            if trace.estimate.environment == "point"
            else ("parameters " + ", ".join(trace.estimate.parameter_names))
        )
        ax3.set_title(
            f"{Path(trace.log).name}: {trace.contact.name}, {verdict}\nweakest {what} {weak}", fontsize=8
        )
        ax3.legend(loc="upper left", fontsize=7, framealpha=0.85)
    figure.suptitle("Observability of the contact from the logged motion")


def identifiability_threshold(estimate: ContactEstimate) -> float | None:
    """The solvers' floor on the eigenvalues of S / n for this kind of contact (None if none).

    Edges and faces against a point: the angular spread `lcest.linear.MIN_DIRECTION_SPREAD`
    (rad^2).  Points against a plane or line: the squared rms spread of the swept points the
    solver requires, ``max(MIN_SPATIAL_SPREAD, SPREAD_PER_SIGMA * sigma)^2`` (m^2), which the tilt
    eigenvalues are compared with.  A robot point against a point has no motion requirement.
    """
    try:
        from lcest import linear
    except ImportError:
        return None
    if estimate.environment == "point":
        if estimate.shape_type in ("edge", "face", "capsule"):
            return float(linear.MIN_DIRECTION_SPREAD)
        return None
    needed = max(float(linear.MIN_SPATIAL_SPREAD), float(linear.SPREAD_PER_SIGMA) * estimate.sigma)
    return needed**2




def figure_size(rows: int) -> tuple[float, float]:
    """Inches for an observability figure of ``rows`` traces (one 3-D panel each)."""
    return (max(8.0, 4.0 * rows), 8.0)


draw_figure = observability_figure
