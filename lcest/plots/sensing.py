"""The sensing figure (the paper's Fig. 5): the swept contact shape, its projection onto the
plane of motion and a zoom on the estimate with its 95 % ellipse."""

from __future__ import annotations

import textwrap
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from lcest import units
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
from lcest.shapes import Sphere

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
    radius: float | None = None,
) -> Any:
    """Draw the sweep projected onto ``view`` in a 2-D ``ax``, with estimate, ellipse and truth.

    Overview (``zoom=None``): metres from the view origin (the estimate, or a point of the
    estimated plane), limits set by what is drawn, never by an undetermined direction's line.
    Zoom (``zoom`` = half-width in metres): millimetres from the origin, so the 95 % ellipse and
    the truth are legible.  ``radius`` (a sphere's, m) draws the sphere's outline at a few poses
    in the overview.  Returns the pose collection.
    """
    from matplotlib.collections import LineCollection, PolyCollection
    from matplotlib.patches import Circle, Ellipse

    scale = 1000.0 if zoom is not None else 1.0
    # The origin is named in the panel title (`origin_title`); the zoom is about the estimate.
    unit = "mm from the estimate" if zoom is not None else "m"
    idx = thin_indices(len(sweep), max_drawn)
    norm = _time_norm(sweep.times_s)
    colours = _cmap()(norm(sweep.times_s[idx]))
    flat = view.project(sweep.outline[idx]) * scale
    shown = [flat.reshape(-1, 2)]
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
        if radius is not None and zoom is None:
            for k, centre in enumerate(pts[thin_indices(len(pts), 7)]):
                ax.add_patch(Circle(tuple(centre), radius, fill=False, edgecolor="0.45",
                                    linewidth=0.7, label="sphere outline" if k == 0 else None))
                shown.append(np.array([centre - radius, centre + radius]))
    if estimate is not None and estimate.plane is not None:
        _draw_plane_trace(ax, estimate, view, scale, np.vstack(shown))
    center = None if estimate is None else estimate_center(estimate)
    if center is not None and estimate is not None:
        c2 = view.project(center) * scale
        shown.append(c2[None, :])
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
    if truth is not None:
        t2 = view.project(np.asarray(truth)) * scale
        shown.append(t2[None, :])
        ax.plot(*t2, linestyle="none", marker="X", markersize=9, color=_TRUTH_COLOR,
                label="true contact", zorder=6)
    if zoom is not None:
        half = zoom * scale
        limits = np.array([[-half, half], [-half, half]])
    else:
        limits = _limits(np.vstack(shown))
    if (center is not None and estimate is not None and estimate.position is not None
            and not estimate.identifiable):
        _draw_weak_line(ax, estimate, view, scale, limits)
    if zoom is not None:
        ax.set_xlim(*limits[0])
        ax.set_ylim(*limits[1])
        ax.set_aspect("equal", adjustable="box")
    else:
        # Only what is drawn sets the scale (an undetermined direction's line spans 10 m).
        ax.ignore_existing_data_limits = True
        ax.update_datalim(limits.T)
        ax.autoscale_view(tight=True)
        ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(f"view u {view.axis_words(0)} ({unit})")
    ax.set_ylabel(f"view v {view.axis_words(1)} ({unit})")
    return artist


def _limits(points: FloatArray, margin: float = 0.08) -> FloatArray:
    """[[x0, x1], [y0, y1]] around ``points`` (n, 2) with a ``margin`` share of the larger span."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    pad = max(float(np.max(hi - lo)), 1e-6) * margin
    return np.array([[lo[0] - pad, hi[0] + pad], [lo[1] - pad, hi[1] + pad]])


def _draw_plane_trace(
    ax: Axes, estimate: ContactEstimate, view: ViewPlane, scale: float, flat: FloatArray
) -> None:
    """An environment plane as the line where it cuts the view plane, across the drawn points."""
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
    ax: Axes, estimate: ContactEstimate, view: ViewPlane, scale: float, limits: FloatArray
) -> None:
    """No ellipse for an unidentifiable estimate: a dashed line along its undetermined direction,
    across the panel (``limits``) and no further, so it never sets the scale."""
    assert estimate.position is not None
    d = view.basis.T @ np.asarray(estimate.weak_direction, dtype=np.float64)
    if np.linalg.norm(d) < 1e-6:
        return
    c = view.project(estimate.position) * scale
    reach = float(np.hypot(*(limits[:, 1] - limits[:, 0])))
    ends = np.array([c - reach * d, c + reach * d])
    ax.plot(ends[:, 0], ends[:, 1], linestyle="--", color=_WEAK_COLOR, linewidth=1.2,
            label="undetermined direction", scalex=False, scaley=False)


def draw_plane_distances(
    ax: Axes, trace: ContactTrace, view: ViewPlane, *, max_drawn: int = MAX_DRAWN_POSES
) -> Any:
    """The zoom of a plane (or line) environment: each sample's signed distance from the estimate
    (mm) against its position along the view's u axis (m), the estimate as the line at zero and
    the +-sigma band of the noise model.  Returns the sample scatter."""
    idx = thin_indices(len(trace.times_s), max_drawn)
    sweep = trace_sweep(trace)
    along = view.project(sweep.anchors[idx])[:, 0]
    distance_mm = np.asarray(trace.residuals, dtype=np.float64)[idx] * 1000.0
    norm = _time_norm(sweep.times_s)
    artist = ax.scatter(along, distance_mm, c=sweep.times_s[idx], cmap=_cmap(), norm=norm, s=7,
                        label=f"samples ({len(idx)} of {len(sweep)} drawn)")
    what = "plane" if trace.estimate.plane is not None else "line"
    ax.axhline(0.0, color=_EST_COLOR, linewidth=1.4, label=f"estimated {what}")
    sigma_mm = trace.estimate.sigma * 1000.0
    if sigma_mm > 0:
        ax.axhspan(-sigma_mm, sigma_mm, color="0.5", alpha=0.15,
                   label=f"±1 sigma ({sigma_mm:.3g} mm, noise model)")
    reach = max(float(np.max(np.abs(distance_mm))) if distance_mm.size else 0.0, 3 * sigma_mm,
                1e-3)
    ax.set_ylim(-1.15 * reach, 1.15 * reach)
    ax.set_xlabel(f"view u {view.axis_words(0)} (m)")
    ax.set_ylabel(f"signed distance from the estimated {what} (mm)")
    return artist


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
        candidates.append(4.0 * float(np.sqrt(np.mean(trace.residuals**2))))
    return float(np.clip(max(candidates), 5e-5, 0.5))


def _summary(estimate: ContactEstimate, width: int = 130) -> str:
    """One or two lines: the estimate with its std, and the identifiability verdict if negative."""
    if estimate.position is not None:
        std = ", ".join(units.mm(s, digits=2, unit=False, significant=True) for s in estimate.std)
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

    Left: the poses of the contact shape in 3-D (world metres, coloured by time; the time colour
    bar below it).  Middle: the same projected onto the best plane of motion, in metres from the
    estimate (from the estimated plane for plane environments, seen edge-on).  Right: a zoom on
    the estimate (mm) with its 95 % ellipsoid projected onto that plane and the truth when known;
    for a plane or line environment, each sample's distance from it against the noise model.
    Each row is a subfigure titled with its log, contact and estimate.
    """
    rows: list[Any] = list(figure.subfigures(len(traces), 1, squeeze=False)[:, 0]) if traces else []
    for subfigure, trace in zip(rows, traces, strict=True):
        sweep = trace_sweep(trace)
        view = trace_view(trace, sweep)
        radius = trace.contact.shape.radius if isinstance(trace.contact.shape, Sphere) else None
        ax3 = subfigure.add_subplot(1, 3, 1, projection="3d")
        draw_sweep_3d(ax3, sweep, estimate=trace.estimate, truth=trace.truth)
        ax3.set_title("3-D, world frame")
        # The time colour bar sits under the 3-D panel, away from the 2-D panels' labels.
        subfigure.colorbar(_scalar_mappable(sweep), ax=ax3, label="time (s)", location="bottom",
                           shrink=0.7, pad=0.02, aspect=30)
        ax_plane = subfigure.add_subplot(1, 3, 2)
        draw_sweep_plane(ax_plane, sweep, view, estimate=trace.estimate, truth=trace.truth,
                         radius=radius)
        ax_plane.set_title(f"projected onto the plane of motion\n{origin_title(view)}")
        ax_plane.legend(loc="best", framealpha=0.85, fontsize=7)
        ax_zoom = subfigure.add_subplot(1, 3, 3)
        if trace.estimate.position is None:
            draw_plane_distances(ax_zoom, trace, view)
            what = "plane" if trace.estimate.plane is not None else "line"
            ax_zoom.set_title(f"distance of each sample from the estimated {what}")
        else:
            draw_sweep_plane(ax_zoom, sweep, view, estimate=trace.estimate, truth=trace.truth,
                             zoom=zoom_half_width(trace, view))
            ax_zoom.set_title("zoom on the contact")
        ax_zoom.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), framealpha=0.9)
        subfigure.suptitle(f"{trace.title}\n{_summary(trace.estimate)}", fontsize=9)
    figure.suptitle("Active sensing: poses of the contact shape and the estimated contact",
                    fontweight="bold")


def origin_title(view: ViewPlane) -> str:
    """``origin: the estimate`` -- what the view's coordinates are measured from."""
    return f"origin: {view.origin_words}"


def _scalar_mappable(sweep: Sweep) -> Any:
    from matplotlib.cm import ScalarMappable

    return ScalarMappable(norm=_time_norm(sweep.times_s), cmap=_cmap())


def figure_size(rows: int) -> tuple[float, float]:
    """Inches for ``rows`` rows of sensing panels."""
    return (15.0, 5.2 * rows + 0.5)


draw_figure = sensing_figure
