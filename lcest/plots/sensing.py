"""The sensing figure (the paper's Fig. 5): the swept contact shape, its projection onto the
plane of motion and a zoom on the estimate with its 95 % ellipse."""

from __future__ import annotations

import textwrap
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from lcest.plots.common import (
    _EST_COLOR,
    _TRUTH_COLOR,
    _WEAK_COLOR,
    CONFIDENCE,
    MAX_DRAWN_POSES,
    ContactTrace,
    FloatArray,
    Sweep,
    ViewPlane,
    _cmap,
    _drawn_label,
    _time_norm,
    draw_sweep_3d,
    estimate_center,
    fmt_vector,
    projected_ellipse,
    thin_indices,
    trace_sweep,
    trace_view,
)
from lcest.results import ContactEstimate

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure


def draw_sweep_plane(
    ax: Axes,
    sweep: Sweep,
    view: ViewPlane,
    *,
    estimate: ContactEstimate | None = None,
    truth: FloatArray | None = None,
    zoom: float | None = None,
    max_drawn: int = MAX_DRAWN_POSES,
    confidence: float = CONFIDENCE,
) -> Any:
    """Draw the sweep projected onto ``view`` in a 2-D ``ax``, with estimate, ellipse and truth.

    Overview (``zoom=None``): metres in view coordinates.  Zoom (``zoom`` = half-width in metres):
    millimetres relative to the view origin (put the estimate there), so the 95 % ellipse and the
    truth are legible.  Returns the pose collection.
    """
    from matplotlib.collections import LineCollection, PolyCollection
    from matplotlib.patches import Ellipse

    scale = 1000.0 if zoom is not None else 1.0
    unit = "mm from the estimate" if zoom is not None else "m"
    idx = thin_indices(len(sweep), max_drawn)
    norm = _time_norm(sweep.times_s)
    colours = _cmap()(norm(sweep.times_s[idx]))
    flat = view.project(sweep.outline[idx]) * scale
    artist: Any
    if sweep.kind == "segments":
        artist = LineCollection(list(flat), colors=colours, linewidths=0.8, alpha=0.7,
                                label=_drawn_label(sweep, len(idx)))
        ax.add_collection(artist)
    elif sweep.kind == "patches":
        artist = PolyCollection(list(flat), facecolors=colours, edgecolors=colours,
                                linewidths=0.3, alpha=0.3, label=_drawn_label(sweep, len(idx)))
        ax.add_collection(artist)
    else:
        pts = flat[:, 0]
        ax.plot(pts[:, 0], pts[:, 1], color="0.6", linewidth=0.6)
        artist = ax.scatter(pts[:, 0], pts[:, 1], c=sweep.times_s[idx], cmap=_cmap(), norm=norm,
                            s=6, label=_drawn_label(sweep, len(idx)))
    if estimate is not None and estimate.plane is not None:
        _draw_plane_trace(ax, estimate, view, scale, flat)
    center = None if estimate is None else estimate_center(estimate)
    if center is not None and estimate is not None:
        c2 = view.project(center) * scale
        ax.plot(*c2, linestyle="none", marker="*", markersize=12, color=_EST_COLOR,
                label="estimated contact", zorder=5)
        ellipse = (
            projected_ellipse(estimate.covariance, view, center, confidence=confidence)
            if estimate.position is not None and estimate.identifiable
            else None
        )
        if ellipse is not None:
            ax.add_patch(Ellipse(
                tuple(ellipse.center * scale), 2 * ellipse.semi_axes[0] * scale,
                2 * ellipse.semi_axes[1] * scale, angle=ellipse.angle_deg, fill=False,
                edgecolor=_EST_COLOR, linewidth=1.4, zorder=4,
                label=f"{confidence:.0%} ellipsoid (projected)".replace("%", " %"),
            ))
        elif estimate.position is not None:
            _draw_weak_line(ax, estimate, view, scale, zoom)
    if truth is not None:
        t2 = view.project(np.asarray(truth)) * scale
        ax.plot(*t2, linestyle="none", marker="X", markersize=9, color=_TRUTH_COLOR,
                label="true contact", zorder=6)
    if zoom is not None:
        half = zoom * scale
        ax.set_xlim(-half, half)
        ax.set_ylim(-half, half)
    else:
        ax.autoscale_view()
    ax.set_aspect("equal", adjustable="datalim" if zoom is None else "box")
    ax.set_xlabel(f"view u {view.axis_words(0)} ({unit})")
    ax.set_ylabel(f"view v {view.axis_words(1)} ({unit})")
    return artist


def _draw_plane_trace(
    ax: Axes, estimate: ContactEstimate, view: ViewPlane, scale: float, flat: FloatArray
) -> None:
    """An environment plane as the line where it cuts the view plane."""
    assert estimate.plane is not None
    normal, offset = np.asarray(estimate.plane[0], float), float(estimate.plane[1])
    # Points x = o + a u + b v with n.x = offset: n.u a + n.v b = offset - n.o.
    nu, nv = normal @ view.basis[:, 0], normal @ view.basis[:, 1]
    rhs = offset - normal @ view.origin
    lo, hi = flat.reshape(-1, 2).min(axis=0) / scale, flat.reshape(-1, 2).max(axis=0) / scale
    if abs(nv) >= abs(nu):
        a = np.array([lo[0], hi[0]])
        b = (rhs - nu * a) / nv
    else:
        b = np.array([lo[1], hi[1]])
        a = (rhs - nv * b) / nu
    ax.plot(a * scale, b * scale, color=_EST_COLOR, linewidth=1.4, label="estimated plane")


def _draw_weak_line(
    ax: Axes, estimate: ContactEstimate, view: ViewPlane, scale: float, zoom: float | None
) -> None:
    """No ellipse for an unidentifiable estimate: a dashed line along its undetermined direction."""
    assert estimate.position is not None
    d = view.basis.T @ np.asarray(estimate.weak_direction, dtype=np.float64)
    if np.linalg.norm(d) < 1e-6:
        return
    c = view.project(estimate.position) * scale
    reach = (zoom if zoom is not None else 1.0) * scale * 10
    ends = np.array([c - reach * d, c + reach * d])
    ax.plot(ends[:, 0], ends[:, 1], linestyle="--", color=_WEAK_COLOR, linewidth=1.2,
            label="undetermined direction", scalex=False, scaley=False)

# --------------------------------------------------------------------------------------------
# Multi-panel figures
# --------------------------------------------------------------------------------------------


def zoom_half_width(trace: ContactTrace, view: ViewPlane) -> float:
    """Half-width (m) of the zoom panel: room for the ellipse, the truth and the line scatter."""
    estimate = trace.estimate
    candidates = [5e-5]
    center = estimate_center(estimate)
    if center is not None:
        ellipse = projected_ellipse(estimate.covariance, view, center)
        if ellipse is not None and estimate.identifiable:
            candidates.append(4.0 * float(ellipse.semi_axes[0]))
        if trace.truth is not None:
            offset = view.project(trace.truth) - view.project(center)
            candidates.append(1.5 * float(np.max(np.abs(offset))))
        if trace.residuals.size:
            candidates.append(float(np.sqrt(np.mean(trace.residuals**2))))
    elif trace.residuals.size:
        # A plane or line seen edge-on through the sweep's centre: show the scatter about it.
        candidates.append(4.0 * float(np.sqrt(np.mean(trace.residuals**2))))
    return float(np.clip(max(candidates), 5e-5, 0.5))
def _summary(estimate: ContactEstimate, width: int = 130) -> str:
    """One or two lines: the estimate with its std, and the identifiability verdict if negative."""

    if estimate.position is not None:
        std = ", ".join("∞" if not np.isfinite(s) else f"{s * 1000:.2g}" for s in estimate.std)
        text = f"estimate {fmt_vector(estimate.position, 4)} m, std ({std}) mm per world axis"
    elif estimate.plane is not None:
        n, h = estimate.plane
        text = f"plane normal {fmt_vector(n, 3)}, offset {h:+.4f} m"
    elif estimate.line is not None:
        p, d = estimate.line
        text = f"line through {fmt_vector(p, 3)} m along {fmt_vector(d, 2)}"
    else:
        text = "no estimate"
    if not estimate.identifiable:
        text += "\n" + textwrap.fill(estimate.identifiability, width)
    return text


def sensing_figure(figure: Figure, traces: Sequence[ContactTrace]) -> None:
    """The paper's Fig. 5 for every trace: one row of three panels per (log, contact).

    Left: the poses of the contact shape in 3-D (world metres, coloured by time).  Middle: the
    same projected onto the best plane of motion.  Right: a zoom on the estimate (mm) with its
    95 % ellipsoid projected onto that plane, and the truth when known.  Each row is a subfigure
    titled with its log, contact and estimate.
    """
    rows: list[Any] = list(figure.subfigures(len(traces), 1, squeeze=False)[:, 0]) if traces else []
    for subfigure, trace in zip(rows, traces, strict=True):
        sweep = trace_sweep(trace)
        view = trace_view(trace, sweep)
        ax3 = subfigure.add_subplot(1, 3, 1, projection="3d")
        draw_sweep_3d(ax3, sweep, estimate=trace.estimate, truth=trace.truth)
        ax3.set_title("3-D, world frame")
        ax_plane = subfigure.add_subplot(1, 3, 2)
        draw_sweep_plane(ax_plane, sweep, view, estimate=trace.estimate, truth=trace.truth)
        ax_plane.set_title("projected onto the plane of motion")
        subfigure.colorbar(_scalar_mappable(sweep), ax=ax_plane, label="time (s)",
                           shrink=0.8, pad=0.02)
        ax_zoom = subfigure.add_subplot(1, 3, 3)
        draw_sweep_plane(ax_zoom, sweep, view, estimate=trace.estimate, truth=trace.truth,
                         zoom=zoom_half_width(trace, view))
        ax_zoom.set_title("zoom on the contact")
        ax_zoom.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), framealpha=0.9)
        subfigure.suptitle(f"{trace.title}\n{_summary(trace.estimate)}", fontsize=9)
    figure.suptitle("Active sensing: poses of the contact shape and the estimated contact",
                    fontweight="bold")


def _scalar_mappable(sweep: Sweep) -> Any:
    from matplotlib.cm import ScalarMappable

    return ScalarMappable(norm=_time_norm(sweep.times_s), cmap=_cmap())



def figure_size(rows: int) -> tuple[float, float]:
    """Inches for ``rows`` rows of sensing panels."""
    return (15.0, 4.8 * rows + 0.5)


draw_figure = sensing_figure
