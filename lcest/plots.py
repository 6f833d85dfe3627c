"""Figures of active sensing: the swept contact shape, residuals, observability, calibration.

Two layers, as in evo:

* pure numpy helpers that turn poses and results into things to draw -- `sweep_geometry`
  (world-frame poses of the contact shape), `view_plane` (the best plane of motion, from a PCA of
  the swept geometry), `projected_ellipse` (the 95 % covariance ellipsoid seen in that plane) and
  `downweighted_mask`;
* drawing functions that take a matplotlib ``Axes`` (``draw_*``) or a ``Figure`` for multi-panel
  layouts (``*_figure``).  They never create windows or pick a backend: the CLI and the report
  writer build a bare `matplotlib.figure.Figure` (no pyplot state, so always headless) and save it
  with `save_figure`, which derives the format from the file name and strips timestamps so the
  same input gives the same bytes.

All positions are world frame.  Figures show metres in the overview panels and millimetres
relative to the estimate in the zoom panels, and say so on their axes.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import NDArray

from lcest.errors import OutputError
from lcest.results import ContactEstimate
from lcest.shapes import (
    Box,
    Capsule,
    ContactSpec,
    Edge,
    Face,
    Mesh,
    Point,
    Sphere,
    canonical_sign,
    perpendicular_basis,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

KINDS: tuple[str, ...] = ("sensing", "residuals", "calibration", "observability")
FORMATS: tuple[str, ...] = ("png", "svg", "pdf")

#: Probability mass inside the drawn uncertainty ellipses.
CONFIDENCE = 0.95
#: At most this many poses are drawn per panel (evenly spaced in time): a 2000-sample log drawn
#: in full is a solid blot; 150 lines still show the sweep.
MAX_DRAWN_POSES = 150
#: Fixed rc settings so output does not depend on the user's matplotlibrc and is byte-stable:
#: the DejaVu Sans font matplotlib bundles, glyphs as paths in SVG, a fixed SVG id salt.
STYLE: Mapping[str, Any] = {
    "font.family": "DejaVu Sans",
    "font.size": 9.0,
    "axes.titlesize": 10.0,
    "figure.titlesize": 11.0,
    "legend.fontsize": 8.0,
    "svg.hashsalt": "lcest",
    "svg.fonttype": "path",
    "pdf.fonttype": 42,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "image.cmap": "viridis",
}

_EST_COLOR = "#d62728"
_TRUTH_COLOR = "#2ca02c"
_WEAK_COLOR = "#9467bd"


# --------------------------------------------------------------------------------------------
# Data: what to draw
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Sweep:
    """World-frame poses of one contact shape over a log (metres), ready to draw.

    ``kind`` says how a pose is drawn: ``"segments"`` (edges, capsule axes; ``outline`` is (n, 2, 3)
    endpoints), ``"patches"`` (faces; ``outline`` is (n, 4, 3) corners of a small square) or
    ``"trail"`` (points, sphere centres, box centres, mesh link origins; ``outline`` is (n, 1, 3)).
    ``anchors`` (n, 3) is the point of each pose nearest the contact (the foot of the estimate on
    an edge or face, the robot point itself for a trail).
    """

    kind: Literal["segments", "patches", "trail"]
    times_s: FloatArray
    anchors: FloatArray
    outline: FloatArray
    label: str

    def __len__(self) -> int:
        return int(self.anchors.shape[0])

    @property
    def points(self) -> FloatArray:
        """Every drawn world point, (m, 3): the cloud the view plane is fitted to."""
        return np.concatenate([self.outline.reshape(-1, 3), self.anchors])


@dataclass(frozen=True)
class ViewPlane:
    """An orthonormal 2-D view of world space: ``u = (x - origin) . basis[:, 0]``, likewise v.

    ``normal`` is the viewing direction (the direction the motion explored least).
    ``spread`` holds the PCA variances (m^2) along basis u, v and the normal.
    """

    origin: FloatArray
    basis: FloatArray  # (3, 2), world frame
    normal: FloatArray
    spread: FloatArray

    def project(self, points: FloatArray) -> FloatArray:
        """World points (..., 3) -> view coordinates (..., 2), metres."""
        return np.asarray((np.asarray(points) - self.origin) @ self.basis, dtype=np.float64)

    def axis_words(self, index: int) -> str:
        """The world direction of view axis ``index`` in words, e.g. ``(+0.71, +0.00, +0.71)``."""
        return fmt_vector(self.basis[:, index], 2)


@dataclass(frozen=True)
class EllipseSpec:
    """An uncertainty ellipse in view coordinates: centre (2,), semi-axes (2,, major first, m),
    the angle of the major axis from view axis u (degrees) and the axis directions (2, 2, columns).
    """

    center: FloatArray
    semi_axes: FloatArray
    angle_deg: float
    axes: FloatArray


@dataclass(frozen=True)
class ContactTrace:
    """Everything the figures need about one contact in one log.

    ``rotations``/``translations`` are the world pose of the contact link per sample (from
    `lcest.estimate.link_poses`), ``residuals`` the signed distances (m) at the estimate, and
    ``outliers`` the samples a robust loss down-weighted.  ``truth`` is the true environment
    feature when known: a point (3,) for point environments.
    """

    log: str
    contact: ContactSpec
    estimate: ContactEstimate
    times_s: FloatArray
    rotations: FloatArray
    translations: FloatArray
    residuals: FloatArray
    outliers: BoolArray
    truth: FloatArray | None = None

    @property
    def title(self) -> str:
        return (
            f"{Path(self.log).name}: {self.contact.name} ({self.estimate.shape_type} on "
            f"{self.contact.link} against an environment {self.estimate.environment})"
        )


@dataclass(frozen=True)
class FigureOptions:
    """Output settings: size in inches (width, height) or None for a layout default, dots per
    inch, and the format when writing to stdout (files take it from their extension)."""

    size: tuple[float, float] | None = None
    dpi: int = 150
    format: str | None = None


def fmt_vector(vector: Any, digits: int = 2) -> str:
    """``(+0.71, +0.00, -0.71)``: rounded first, so no ``-0.00`` appears (`lcest.units`)."""
    from lcest import units

    return units.vector(vector, digits=digits)


def chi2_quantile(confidence: float, dof: int) -> float:
    """The ``confidence`` quantile of the chi-square distribution with ``dof`` degrees of freedom.
    """
    from scipy.stats import chi2

    return float(chi2.ppf(confidence, dof))


def estimate_center(estimate: ContactEstimate) -> FloatArray | None:
    """The world point to centre views on: the estimated position, or a point of the plane/line."""
    if estimate.position is not None and np.all(np.isfinite(estimate.position)):
        return np.asarray(estimate.position, dtype=np.float64)
    if estimate.line is not None:
        return np.asarray(estimate.line[0], dtype=np.float64)
    return None


def sweep_geometry(
    spec: ContactSpec,
    rotations: FloatArray,
    translations: FloatArray,
    *,
    times_s: FloatArray | None = None,
    center: FloatArray | None = None,
    half_length: float | None = None,
) -> Sweep:
    """World-frame poses of ``spec``'s robot shape for every sample.

    ``rotations`` (n, 3, 3) and ``translations`` (n, 3) are the link poses in the world.
    Infinite edges are cut to segments of ``2 * half_length`` metres centred on the foot of
    ``center`` (the contact estimate) on each edge; faces become squares of side
    ``2 * half_length`` about the foot of ``center``.  Without ``half_length`` it is half the
    median distance from the contact to the link origin, within 2-30 cm, which shows the lines
    meeting at the contact at the scale of the link.
    """
    R = np.asarray(rotations, dtype=np.float64)
    T = np.asarray(translations, dtype=np.float64)
    n = T.shape[0]
    times = np.arange(n, dtype=np.float64) if times_s is None else np.asarray(times_s, float)
    shape = spec.shape
    if isinstance(shape, (Edge, Capsule)):
        A = np.einsum("nij,j->ni", R, shape.point) + T
        U = np.einsum("nij,j->ni", R, shape.direction)
        if isinstance(shape, Capsule):
            # A capsule has a real length: draw its axis, anchor at the nearest axis point.
            ends = np.stack([A, A + shape.length * U], axis=1)
            c = _centre(center, A)
            s = np.clip(np.einsum("ni,ni->n", c - A, U), 0.0, shape.length)
            anchors = A + s[:, None] * U
            return Sweep("segments", times, anchors, ends, f"capsule axis ({n} poses)")
        c = _centre(center, A)
        anchors = A + np.einsum("ni,ni->n", c - A, U)[:, None] * U
        h = _default_half_length(c, T) if half_length is None else float(half_length)
        ends = np.stack([anchors - h * U, anchors + h * U], axis=1)
        return Sweep("segments", times, anchors, ends, f"edge poses ({n} samples)")
    if isinstance(shape, Face):
        F = np.einsum("nij,j->ni", R, shape.point) + T
        N = np.einsum("nij,j->ni", R, shape.normal)
        c = _centre(center, F)
        anchors = c - np.einsum("ni,ni->n", c - F, N)[:, None] * N
        h = _default_half_length(c, T) if half_length is None else float(half_length)
        # Tangent axes fixed in the link frame, so the patches turn with the link.
        t1, t2 = perpendicular_basis(shape.normal)
        e1 = np.einsum("nij,j->ni", R, t1) * h
        e2 = np.einsum("nij,j->ni", R, t2) * h
        corners = np.stack(
            [anchors - e1 - e2, anchors + e1 - e2, anchors + e1 + e2, anchors - e1 + e2], axis=1
        )
        return Sweep("patches", times, anchors, corners, f"face poses ({n} samples)")
    if isinstance(shape, Point):
        X = np.einsum("nij,j->ni", R, shape.point) + T
        return Sweep("trail", times, X, X[:, None, :], f"robot point ({n} samples)")
    if isinstance(shape, Sphere):
        X = np.einsum("nij,j->ni", R, shape.center) + T
        return Sweep("trail", times, X, X[:, None, :], f"sphere centre ({n} samples)")
    if isinstance(shape, Box):
        X = np.einsum("nij,j->ni", R, shape.translation) + T
        return Sweep("trail", times, X, X[:, None, :], f"box centre ({n} samples)")
    if isinstance(shape, Mesh):
        return Sweep("trail", times, T.copy(), T[:, None, :].copy(), f"mesh link origin ({n})")
    raise TypeError(f"unknown shape {type(shape).__name__}")


def _centre(center: FloatArray | None, fallback: FloatArray) -> FloatArray:
    if center is not None and np.all(np.isfinite(center)):
        return np.asarray(center, dtype=np.float64)
    return np.asarray(fallback.mean(axis=0), dtype=np.float64)


def _default_half_length(center: FloatArray, link_origins: FloatArray) -> float:
    distance = float(np.median(np.linalg.norm(link_origins - center, axis=1)))
    return float(np.clip(0.5 * distance, 0.02, 0.3))


def view_plane(
    sweep: Sweep,
    *,
    origin: FloatArray | None = None,
    edge_on_normal: FloatArray | None = None,
) -> ViewPlane:
    """The best plane of motion: PCA of the swept geometry (largest two variances span the view).

    With ``edge_on_normal`` (an estimated environment plane's normal) the view instead contains
    that normal and the main direction of motion within the plane, so the plane is seen edge-on
    and the distances to it are visible.  ``origin`` defaults to the centroid of the sweep.
    """
    points = sweep.points
    centroid = points.mean(axis=0)
    o = centroid if origin is None else np.asarray(origin, dtype=np.float64)
    scatter = np.cov((points - centroid).T, bias=True) if len(points) > 1 else np.zeros((3, 3))
    values, vectors = np.linalg.eigh(scatter)
    order = np.argsort(values)[::-1]
    values, vectors = values[order], vectors[:, order]
    if edge_on_normal is not None:
        n = np.asarray(edge_on_normal, dtype=np.float64)
        n = n / np.linalg.norm(n)
        in_plane = vectors[:, 0] - (vectors[:, 0] @ n) * n
        if np.linalg.norm(in_plane) < 1e-9:
            in_plane = vectors[:, 1] - (vectors[:, 1] @ n) * n
        u = in_plane / np.linalg.norm(in_plane)
        basis = np.column_stack([u, n])
        normal = np.cross(u, n)
    else:
        u, v = canonical_sign(vectors[:, 0]), canonical_sign(vectors[:, 1])
        basis = np.column_stack([u, v])
        normal = np.cross(u, v)
    spread = np.array([basis[:, 0] @ scatter @ basis[:, 0], basis[:, 1] @ scatter @ basis[:, 1],
                       normal @ scatter @ normal])
    return ViewPlane(origin=o, basis=basis, normal=normal, spread=spread)


def projected_ellipse(
    covariance: FloatArray,
    view: ViewPlane,
    center: FloatArray,
    *,
    confidence: float = CONFIDENCE,
) -> EllipseSpec | None:
    """The shadow of the ``confidence`` covariance ellipsoid of a world point on the view plane.

    The 3-D region ``(x - c)^T C^-1 (x - c) <= k`` with ``k`` the chi-square(3) quantile projects
    onto the plane spanned by ``B`` as the ellipse ``y^T (B^T C B)^-1 y <= k``: the projection of
    an ellipsoid is the ellipse of the projected (marginal) covariance with the same ``k``.  So
    the truth lies inside the drawn ellipse whenever it lies inside the 3-D ellipsoid.
    Returns None when the covariance is not finite (an unidentifiable direction).
    """
    C = np.asarray(covariance, dtype=np.float64)
    if C.shape != (3, 3) or not np.all(np.isfinite(C)):
        return None
    M = view.basis.T @ C @ view.basis
    M = 0.5 * (M + M.T)
    values, vectors = np.linalg.eigh(M)
    order = np.argsort(values)[::-1]
    values, vectors = np.clip(values[order], 0.0, None), vectors[:, order]
    k = chi2_quantile(confidence, 3)
    semi = np.sqrt(k * values)
    angle = math.degrees(math.atan2(vectors[1, 0], vectors[0, 0]))
    return EllipseSpec(view.project(center), semi, angle, vectors)


def downweighted_mask(residuals: FloatArray, count: int) -> BoolArray:
    """The ``count`` samples with the largest absolute residuals.

    Robust-loss weights fall monotonically with the residual, so the samples the solver counted
    as down-weighted (`ContactEstimate.downweighted`) are exactly the ``count`` largest ones;
    taking the solver's count keeps the figure in step with its scale and weight threshold.
    """
    r = np.abs(np.asarray(residuals, dtype=np.float64))
    mask = np.zeros(r.shape, dtype=bool)
    if count > 0:
        mask[np.argsort(-r, kind="stable")[: min(count, r.size)]] = True
    return mask


def residual_components(spec: ContactSpec) -> int:
    """Residual components per sample (k): the distance of a k-D Gaussian error vector.

    An edge against a point misses it in the 2-D normal plane of the edge, a robot point misses
    an environment point in 3-D and a line in 2-D; those distances are unsigned and follow a chi
    distribution with k degrees of freedom scaled by sigma (sigma is per component).  Every other
    pair has one signed component.
    """
    if spec.environment == "point":
        return {"edge": 2, "point": 3}.get(spec.shape.type, 1)
    if spec.environment == "line" and spec.shape.type == "point":
        return 2
    return 1


def thin_indices(n: int, limit: int = MAX_DRAWN_POSES) -> NDArray[np.intp]:
    """At most ``limit`` sample indices evenly spread over ``range(n)`` (first and last kept)."""
    if n <= limit:
        return np.arange(n)
    return np.unique(np.round(np.linspace(0, n - 1, limit)).astype(np.intp))


# --------------------------------------------------------------------------------------------
# Drawing into Axes
# --------------------------------------------------------------------------------------------


def _drawn_label(sweep: Sweep, drawn: int) -> str:
    return sweep.label if drawn == len(sweep) else f"{sweep.label}, {drawn} drawn"


def _time_norm(times: FloatArray) -> Any:
    from matplotlib.colors import Normalize

    lo, hi = (float(times.min()), float(times.max())) if times.size else (0.0, 1.0)
    return Normalize(vmin=lo, vmax=hi if hi > lo else lo + 1.0)


def draw_sweep_3d(
    ax: Axes,
    sweep: Sweep,
    *,
    estimate: ContactEstimate | None = None,
    truth: FloatArray | None = None,
    max_drawn: int = MAX_DRAWN_POSES,
    alpha: float = 0.7,
) -> Any:
    """Draw every (thinned) pose of the contact shape in a 3-D ``ax``, coloured by time.

    Returns the collection (for a colorbar).  The estimate is a red star, the truth a green
    cross; axes are world metres with equal scale.
    """
    from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

    idx = thin_indices(len(sweep), max_drawn)
    norm = _time_norm(sweep.times_s)
    colours = _cmap()(norm(sweep.times_s[idx]))
    artist: Any
    if sweep.kind == "segments":
        artist = Line3DCollection(sweep.outline[idx], colors=colours, linewidths=0.8, alpha=alpha,
                                  label=_drawn_label(sweep, len(idx)))
        ax.add_collection3d(artist)  # type: ignore[attr-defined]
    elif sweep.kind == "patches":
        artist = Poly3DCollection(sweep.outline[idx], facecolors=colours, edgecolors=colours,
                                  linewidths=0.3, alpha=alpha / 2,
                                  label=_drawn_label(sweep, len(idx)))
        ax.add_collection3d(artist)  # type: ignore[attr-defined]
    else:
        pts = sweep.outline[idx, 0]
        ax.plot(pts[:, 0], pts[:, 1], pts[:, 2], color="0.6", linewidth=0.6)
        artist = ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=sweep.times_s[idx],  # type: ignore[misc]
                            cmap=_cmap(), norm=norm, s=6, label=_drawn_label(sweep, len(idx)))
    center = None if estimate is None else estimate_center(estimate)
    if center is not None:
        ax.scatter(*center, color=_EST_COLOR, marker="*", s=120, depthshade=False,  # type: ignore[misc]
                   label="estimated contact", zorder=5)
    if truth is not None:
        ax.scatter(*np.asarray(truth), color=_TRUTH_COLOR, marker="X", s=70,  # type: ignore[misc]
                   depthshade=False, label="true contact", zorder=6)
    _equal_3d(ax, sweep.points if center is None else np.vstack([sweep.points, center]))
    ax.set_xlabel("world x (m)")
    ax.set_ylabel("world y (m)")
    ax.set_zlabel("world z (m)")  # type: ignore[attr-defined]
    return artist


def _equal_3d(ax: Axes, points: FloatArray) -> None:
    lo, hi = points.min(axis=0), points.max(axis=0)
    mid, half = (lo + hi) / 2, max(float(np.max(hi - lo)) / 2, 1e-3) * 1.05
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)  # type: ignore[attr-defined]
    from matplotlib.ticker import MaxNLocator

    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):  # type: ignore[attr-defined]
        axis.set_major_locator(MaxNLocator(4))
    # Shrink the cube a little: a 3-D axes' z label otherwise spills into its neighbour.
    ax.set_box_aspect((1, 1, 1), zoom=0.85)  # type: ignore[arg-type, call-arg]


def _cmap() -> Any:
    from matplotlib import colormaps

    return colormaps["viridis"]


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


def residual_bounds(sigma: float, components: int) -> list[tuple[str, float, float]]:
    """Reference lines (label, low, high) in metres for residuals of ``components`` components.

    Signed residuals: +-sigma and +-3 sigma.  Unsigned distances (k > 1): the chi(k) * sigma
    quantiles holding the same share of samples (68.3 % and 99.7 %), from zero.
    """
    if components <= 1:
        return [(f"±1 sigma ({sigma * 1000:.3g} mm)", -sigma, sigma),
                (f"±3 sigma ({3 * sigma * 1000:.3g} mm)", -3 * sigma, 3 * sigma)]
    from scipy.stats import chi

    bounds = []
    for share in (0.6827, 0.9973):
        high = float(chi.ppf(share, components)) * sigma
        bounds.append((f"{share:.1%} of samples below ({high * 1000:.3g} mm)".replace("%", " %"),
                       0.0, high))
    return bounds


def draw_residuals_time(
    ax: Axes,
    times_s: FloatArray,
    residuals: FloatArray,
    sigma: float,
    *,
    components: int = 1,
    outliers: BoolArray | None = None,
) -> None:
    """Distance (mm) per sample against time (s), with the sigma reference lines.

    ``components`` > 1 means unsigned distances (see `residual_components`).
    """
    r_mm = np.asarray(residuals, dtype=np.float64) * 1000.0
    ax.plot(times_s, r_mm, color="#1f77b4", linewidth=0.5, marker=".", markersize=2,
            label="signed distance" if components == 1 else "distance (unsigned)")
    for (label, low, high), style in zip(residual_bounds(sigma, components), ("--", ":"),
                                         strict=True):
        ax.axhline(high * 1000, color="0.3", linestyle=style, linewidth=0.9, label=label)
        if low < 0:
            ax.axhline(low * 1000, color="0.3", linestyle=style, linewidth=0.9)
    if outliers is not None and np.any(outliers):
        ax.plot(np.asarray(times_s)[outliers], r_mm[outliers], linestyle="none", marker="x",
                color=_EST_COLOR, markersize=5,
                label=f"down-weighted by the robust loss ({int(np.count_nonzero(outliers))})")
    ax.set_xlabel("time since log start (s)")
    ax.set_ylabel("signed distance (mm)" if components == 1 else "distance (mm)")


def draw_residual_histogram(
    ax: Axes,
    residuals: FloatArray,
    sigma: float,
    *,
    components: int = 1,
    outliers: BoolArray | None = None,
) -> None:
    """Horizontal histogram (density, 1/mm) of the residuals with the law they should follow.

    Signed residuals: N(0, sigma).  Unsigned distances of k components: sigma * chi(k).
    Residuals beyond the axis range are piled into the outermost bins.
    """
    from scipy.stats import chi, norm

    r_mm = np.asarray(residuals, dtype=np.float64) * 1000.0
    s_mm = sigma * 1000.0
    inliers = r_mm if outliers is None else r_mm[~outliers]
    reach = max(4 * s_mm * math.sqrt(components), float(np.max(np.abs(inliers)))
                if inliers.size else 0.0, 1e-6)
    low = -reach if components == 1 else 0.0
    bins = [float(b) for b in np.linspace(low, reach, 41)]
    ax.hist(np.clip(r_mm, low, reach), bins=bins, orientation="horizontal", density=True,
            color="#1f77b4", alpha=0.6, label="residuals")
    if s_mm > 0:
        y = np.linspace(low, reach, 200)
        if components == 1:
            density, law = norm.pdf(y, scale=s_mm), f"N(0, {s_mm:.3g} mm)"
        else:
            density = chi.pdf(y, components, scale=s_mm)
            law = f"{s_mm:.3g} mm × chi({components}) (isotropic noise)"
        ax.plot(density, y, color="0.2", linewidth=1.0, label=law)
    ax.set_xlabel("density (1/mm)")
    ax.set_ylabel("signed distance (mm)" if components == 1 else "distance (mm)")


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


def trace_view(trace: ContactTrace, sweep: Sweep) -> ViewPlane:
    """The view plane for a trace: the plane of motion, edge-on for plane environments."""
    estimate = trace.estimate
    origin = estimate_center(estimate)
    normal = np.asarray(estimate.plane[0]) if estimate.plane is not None else None
    return view_plane(sweep, origin=origin, edge_on_normal=normal)


def trace_sweep(trace: ContactTrace, *, half_length: float | None = None) -> Sweep:
    """`sweep_geometry` of a trace, centred on its estimate."""
    return sweep_geometry(trace.contact, trace.rotations, trace.translations,
                          times_s=trace.times_s, center=estimate_center(trace.estimate),
                          half_length=half_length)


def _summary(estimate: ContactEstimate, width: int = 130) -> str:
    """One or two lines: the estimate with its std, and the identifiability verdict if negative."""
    import textwrap

    from lcest import units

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


def residuals_figure(figure: Figure, traces: Sequence[ContactTrace]) -> None:
    """Residuals per sample over time and as a histogram, one row per (log, contact)."""
    grid = figure.add_gridspec(len(traces), 2, width_ratios=[3.0, 1.0])
    for row, trace in enumerate(traces):
        est = trace.estimate
        ax_t = figure.add_subplot(grid[row, 0])
        k = residual_components(trace.contact)
        draw_residuals_time(ax_t, trace.times_s, trace.residuals, est.sigma, components=k,
                            outliers=trace.outliers)
        ax_t.set_title(f"{trace.title}\nrms {est.rms_residual * 1000:.3g} mm, sigma "
                       f"{est.sigma * 1000:.3g} mm ({est.sigma_source}), "
                       f"{est.samples_used} samples", fontsize=9)
        ax_t.legend(loc="upper right", framealpha=0.85)
        ax_h = figure.add_subplot(grid[row, 1], sharey=ax_t)
        draw_residual_histogram(ax_h, trace.residuals, est.sigma, components=k,
                                outliers=trace.outliers)
        ax_h.set_title("distribution", fontsize=9)
        ax_h.legend(loc="upper right", framealpha=0.85)
    figure.suptitle("Distance between robot shape and environment at the estimate, per sample")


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


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------


def figure_format(path: str | os.PathLike[str]) -> str:
    """The output format from the file name's extension; OutputError for anything else."""
    suffix = Path(path).suffix.lower().lstrip(".")
    if suffix not in FORMATS:
        raise OutputError(
            path, f"unknown figure format {suffix or '(no extension)'!r}; use one of .{', .'.join(FORMATS)}"
        )
    return suffix


@contextlib.contextmanager
def plot_style() -> Iterator[None]:
    """Matplotlib's defaults plus `STYLE`, whatever the user's matplotlibrc says."""
    import matplotlib as mpl
    import matplotlib.style

    with matplotlib.style.context("default"), mpl.rc_context(dict(STYLE)):  # type: ignore[arg-type]
        yield


def new_figure(size: tuple[float, float], dpi: int = 150) -> Figure:
    """A bare Figure (no pyplot, no window): headless whatever the backend."""
    from matplotlib.figure import Figure

    return Figure(figsize=size, dpi=dpi, layout="constrained")


def _metadata(fmt: str) -> dict[str, Any]:
    # No dates, no version strings: the same figure gives the same bytes in CI.
    if fmt == "svg":
        return {"Date": None, "Creator": "lcest"}
    if fmt == "pdf":
        return {"CreationDate": None, "ModDate": None, "Creator": "lcest", "Producer": "lcest"}
    return {"Software": "lcest"}


def save_figure(
    figure: Figure,
    path: str | os.PathLike[str],
    *,
    dpi: int | None = None,
    fmt: str | None = None,
) -> Path:
    """Write ``figure`` to ``path`` atomically, format from the extension, without timestamps.

    ``path == "-"`` writes to stdout in ``fmt`` (default png).
    """
    from lcest.atomic import atomic_open, atomic_path

    if os.fspath(path) == "-":
        fmt = fmt or "png"
        if fmt not in FORMATS:
            raise OutputError("-", f"unknown figure format {fmt!r}; use one of {', '.join(FORMATS)}")
        with atomic_open("-", "wb") as handle, plot_style():
            figure.savefig(handle, format=fmt, dpi=dpi or figure.dpi, metadata=_metadata(fmt))
        return Path("-")
    fmt = figure_format(path)
    with atomic_path(path) as tmp, plot_style():
        figure.savefig(tmp, format=fmt, dpi=dpi or figure.dpi, metadata=_metadata(fmt))
    return Path(path)


def render(
    kind: str,
    traces: Sequence[ContactTrace],
    path: str | os.PathLike[str],
    *,
    options: FigureOptions | None = None,
) -> Path:
    """Build the ``kind`` figure of ``traces`` and save it to ``path`` (estimate kinds)."""
    options = options or FigureOptions()
    if os.fspath(path) != "-":
        figure_format(path)
    with plot_style():
        figure = build_figure(kind, traces, options)
    return save_figure(figure, path, dpi=options.dpi, fmt=options.format)


def default_size(kind: str, rows: int) -> tuple[float, float]:
    """A legible figure size in inches for ``rows`` rows of ``kind`` panels."""
    if kind == "sensing":
        return (14.0, 4.6 * rows + 0.4)
    if kind == "residuals":
        return (11.0, 3.4 * rows + 0.4)
    if kind == "observability":
        return (max(8.0, 4.0 * rows), 8.0)
    return (11.0, 7.0)


def build_figure(kind: str, traces: Sequence[ContactTrace], options: FigureOptions) -> Figure:
    """The Figure for one of the estimate kinds (``sensing``, ``residuals``, ``observability``)."""
    size = options.size or default_size(kind, len(traces))
    figure = new_figure(size, options.dpi)
    if kind == "sensing":
        sensing_figure(figure, traces)
    elif kind == "residuals":
        residuals_figure(figure, traces)
    elif kind == "observability":
        observability_figure(figure, traces)
    else:
        raise ValueError(
            f"kind {kind!r} is not an estimate figure; expected sensing, residuals or observability"
        )
    return figure


# --------------------------------------------------------------------------------------------
# From logs to traces
# --------------------------------------------------------------------------------------------


def environment_params(estimate: ContactEstimate) -> Any:
    """The estimated environment feature in the form `lcest.solve.signed_distances` takes."""
    if estimate.position is not None:
        return np.asarray(estimate.position, dtype=np.float64)
    if estimate.plane is not None:
        return estimate.plane
    if estimate.line is not None:
        return estimate.line
    raise ValueError(f"contact {estimate.name} has no estimated environment feature")


def make_trace(
    log_path: str,
    spec: ContactSpec,
    estimate: ContactEstimate,
    *,
    times_s: FloatArray,
    rotations: FloatArray,
    translations: FloatArray,
    truth: FloatArray | None = None,
) -> ContactTrace:
    """A `ContactTrace`, taking residuals from the estimate or recomputing them from the poses."""
    if estimate.residuals is not None and len(estimate.residuals) == len(times_s):
        residuals = np.asarray(estimate.residuals, dtype=np.float64)
    else:
        from lcest.solve import signed_distances

        residuals = np.asarray(
            signed_distances(spec, rotations, translations, environment_params(estimate)),
            dtype=np.float64,
        )
    outliers = downweighted_mask(residuals, estimate.downweighted)
    return ContactTrace(log=log_path, contact=spec, estimate=estimate, times_s=times_s,
                        rotations=rotations, translations=translations, residuals=residuals,
                        outliers=outliers, truth=truth)


def traces_for_results(
    results: Sequence[Any],
    geometry: Any,
    options: Any,
    *,
    truths: Mapping[tuple[str, str], FloatArray] | None = None,
) -> list[ContactTrace]:
    """Re-read each estimated log and rebuild its poses and residuals for the figures.

    ``results`` are `LogEstimate` objects (failed logs, with ``error`` set, are skipped),
    ``options`` the `EstimateOptions` they were made with, ``truths`` maps (log, contact name)
    to a true environment point.
    """
    from lcest.estimate import link_poses, load_window

    traces: list[ContactTrace] = []
    from lcest.progress import tracked

    for result in tracked(results, len(results), "re-reading logs for figures"):
        if result.error is not None or not result.contacts:
            continue
        joint_log = load_window(result.log, options)
        for estimate in result.contacts:
            spec = geometry.contact(estimate.name)
            rotations, translations = link_poses(joint_log, geometry, spec)
            truth = None if truths is None else truths.get((result.log, estimate.name))
            traces.append(make_trace(result.log, spec, estimate, times_s=joint_log.times_s,
                                     rotations=rotations, translations=translations, truth=truth))
    return traces


def traces_for_logs(
    logs: Sequence[str],
    geometry: Any,
    options: Any,
    *,
    truths: Mapping[tuple[str, str], FloatArray] | None = None,
) -> tuple[list[Any], list[ContactTrace]]:
    """Estimate each log (residuals kept) and build its traces: (log estimates, traces)."""
    from dataclasses import replace

    from lcest.estimate import estimate_joint_log, link_poses, load_window
    from lcest.progress import tracked
    from lcest.results import LogEstimate

    options = replace(options, keep_residuals=True)
    results: list[Any] = []
    traces: list[ContactTrace] = []
    for path in tracked(logs, len(logs), "reading logs"):
        joint_log = load_window(path, options)
        result = estimate_joint_log(joint_log, geometry, options)
        result = LogEstimate(log=path, topic=result.topic, samples_used=result.samples_used,
                             contacts=result.contacts, warnings=result.warnings)
        results.append(result)
        for estimate in result.contacts:
            spec = geometry.contact(estimate.name)
            rotations, translations = link_poses(joint_log, geometry, spec)
            truth = None if truths is None else truths.get((path, estimate.name))
            traces.append(make_trace(path, spec, estimate, times_s=joint_log.times_s,
                                     rotations=rotations, translations=translations, truth=truth))
    return results, traces


def truth_points(
    truth_path: str | os.PathLike[str], logs: Sequence[str], geometry: Any
) -> dict[tuple[str, str], FloatArray]:
    """True environment points per (log, contact) from a `lcest simulate` truth file.

    A log gets the session that lists its file name under ``logs:``, else the session named like
    its file (``armrest_a.csv`` -> session ``armrest_a``); a truth file with a single session
    applies to every log.  Sessions whose feature is a
    ``touch`` (placed at the start configuration) are resolved by simulating two noise-free
    samples.  Plane and line truths are not drawn (only points have a marker).
    """
    from lcest.simulate import SimulationOptions, load_truth, simulate

    truth = load_truth(truth_path)
    by_name = {s.name: s for s in truth.sessions}
    by_file = {Path(f).name.rstrip("/"): s for s in truth.sessions for f in s.logs}
    found: dict[tuple[str, str], FloatArray] = {}
    for log_path in logs:
        file_name = Path(log_path).name
        stem = file_name.split(".")[0]
        session = by_file.get(file_name) or by_name.get(stem)
        if session is None and len(truth.sessions) == 1:
            session = truth.sessions[0]
        if session is None:
            log.warning("%s: no session named %r in %s (sessions: %s); no truth drawn",
                        log_path, stem, truth_path, ", ".join(by_name))
            continue
        contact = session.contact or geometry.contacts[0].name
        environment = session.environment
        if environment is None:
            environment = simulate(geometry, truth, SimulationOptions(samples=2, noise_deg=0.0),
                                   session=session.name).environment
        if environment.kind == "point" and environment.point is not None:
            found[(log_path, contact)] = np.asarray(environment.point, dtype=np.float64)
    return found


# --------------------------------------------------------------------------------------------
# Calibration
# --------------------------------------------------------------------------------------------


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


def calibration_data(
    result: Any,
    *,
    truths: Mapping[tuple[str, str], FloatArray] | None = None,
    checks: Mapping[tuple[str, str], FloatArray] | None = None,
) -> CalibrationPlotData:
    """Plot data from a `lcest.calib.calibrate.CalibrationResult` (point environments drawn)."""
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
    )


def draw_point_shifts(ax: Axes, points: Sequence[CalibrationPoint]) -> None:
    """Per log and world axis: the nominal-geometry point, the reference and the truth relative
    to the calibrated point (mm), with the calibrated point's 95 % interval as an error bar."""
    k95 = 1.959963984540054
    offsets = np.array([-0.27, 0.0, 0.27])
    labels = []
    for i, point in enumerate(points):
        labels.append(f"{Path(point.log).name}\n{point.contact}")
        xs = i + offsets
        ax.errorbar(
            xs,
            np.zeros(3),
            yerr=k95 * point.after_std * 1000,
            fmt="*",
            color=_EST_COLOR,
            markersize=9,
            capsize=3,
            label="calibrated ± 95 %" if i == 0 else None,
        )
        ax.plot(
            xs,
            (point.before - point.after) * 1000,
            "o",
            color="0.45",
            markersize=6,
            label="with nominal (ruler) geometry" if i == 0 else None,
        )
        for value, marker, colour, label in (
            (point.reference, "X", _TRUTH_COLOR, "reference point"),
            (point.truth, "P", "#17becf", "truth"),
            (point.check, "d", "#ff7f0e", "estimate with the calibrated file"),
        ):
            if value is not None:
                ax.plot(
                    xs,
                    (value - point.after) * 1000,
                    marker,
                    color=colour,
                    markersize=7,
                    linestyle="none",
                    label=label if not ax.get_legend_handles_labels()[1].count(label) else None,
                )
    ax.axhline(0.0, color="0.6", linewidth=0.8)
    # Major ticks name the world axis of each marker column, minor ticks (lower) the log.
    ax.set_xticks(
        (np.arange(len(points))[:, None] + offsets[None, :]).ravel(), labels=list("xyz") * len(points)
    )
    ax.set_xticks(np.arange(len(points)), labels=labels, minor=True)
    ax.tick_params(axis="x", which="minor", length=0, pad=16)
    ax.xaxis.remove_overlapping_locs = False  # the log label sits at the middle (y) column
    ax.grid(False, axis="x", which="both")
    ax.set_ylabel("offset from the calibrated point (mm), per world axis")


def draw_parameter_changes(ax: Axes, parameters: Sequence[CalibrationParameterBar]) -> None:
    """Change of each shape parameter from nominal (mm or deg) with 95 % bars; the prior's 95 %
    range as a light band; parameters held at their prior greyed out with the reason."""
    k95 = 1.959963984540054
    rows = list(parameters)[::-1]  # first parameter at the top
    for y, p in enumerate(rows):
        scale = 1000.0 if p.kind == "length" else 180.0 / math.pi
        colour = "0.7" if p.held else "#1f77b4"
        if p.prior_std is not None and math.isfinite(p.prior_std):
            ax.barh(
                y,
                2 * k95 * p.prior_std * scale,
                left=-k95 * p.prior_std * scale,
                height=0.6,
                color="0.92",
                edgecolor="0.85",
                label="prior 95 %" if y == 0 else None,
            )
        err = k95 * p.std * scale if math.isfinite(p.std) else 0.0
        ax.errorbar(
            p.offset * scale,
            y,
            xerr=err,
            fmt="o",
            color=colour,
            capsize=3,
            label=("held at prior" if p.held else "calibrated ± 95 %")
            if not ax.get_legend_handles_labels()[1].count("held at prior" if p.held else "calibrated ± 95 %")
            else None,
        )
        if p.held:
            # The reason is a sentence (named in the figure title); keep the label short.
            ax.annotate(
                "held at prior",
                (p.offset * scale, y),
                xytext=(6, 5),
                textcoords="offset points",
                fontsize=7,
                color="0.4",
            )
    ax.set_yticks(np.arange(len(rows)))
    ax.set_yticklabels([f"{p.label} ({'mm' if p.kind == 'length' else 'deg'})" for p in rows])
    ax.axvline(0.0, color="0.5", linewidth=0.8)
    ax.set_xlabel("change from nominal (mm for lengths, deg for angles)")


def draw_singular_values(
    ax: Axes, values: FloatArray, threshold: float, *, label: str, colour: str = "#1f77b4"
) -> None:
    """Values (descending) on a log scale as markers with the threshold below which the
    direction counts as undetermined; values below it are drawn hollow."""
    v = np.asarray(values, dtype=np.float64)
    x = np.arange(1, v.size + 1)
    positive = np.where(v > 0, v, np.nan)
    good = positive >= threshold
    ax.plot(x[good], positive[good], "o", color=colour, label=label)
    ax.plot(
        x[~good],
        positive[~good],
        "o",
        markerfacecolor="none",
        color=colour,
        label=f"{label}: below threshold" if np.any(~good) else None,
    )
    ax.axhline(threshold, color=colour, linestyle="--", linewidth=1.0, label=f"threshold ({threshold:.2g})")
    ax.set_yscale("log")
    ax.set_xlabel("combination (strongest first)")


def calibration_figure(figure: Figure, data: CalibrationPlotData, *, title: str = "") -> None:
    """Three panels: contact points per log, parameter changes, identifiability spectrum."""
    grid = figure.add_gridspec(2, 2, height_ratios=[1.0, 1.0])
    ax_points = figure.add_subplot(grid[0, :])
    if data.points:
        draw_point_shifts(ax_points, data.points)
        ax_points.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), framealpha=0.9)
    ax_points.set_title(
        "Contact point of each log: nominal geometry, reference and truth relative to the calibrated estimate"
    )
    ax_params = figure.add_subplot(grid[1, 0])
    draw_parameter_changes(ax_params, data.parameters)
    ax_params.legend(loc="best", framealpha=0.9)
    ax_params.set_title("Shape parameters: change from nominal")
    ax_sv = figure.add_subplot(grid[1, 1])
    draw_singular_values(
        ax_sv,
        data.singular_values,
        data.singular_threshold,
        label="singular values (prior-whitened Jacobian)",
    )
    if data.motion_information.size:
        draw_singular_values(
            ax_sv,
            data.motion_information,
            data.motion_threshold,
            label="information per sample",
            colour="#ff7f0e",
        )
    ax_sv.set_ylabel("value (1 = as informative as the prior)")
    ax_sv.legend(loc="best", framealpha=0.9, fontsize=7)
    ax_sv.set_title("Identifiability of the shape parameters")
    words = "converged" if data.converged else "DID NOT CONVERGE"
    head = title or "Calibration"
    if data.confounds:
        import textwrap

        head += "\n" + textwrap.shorten("; ".join(data.confounds), 220)
    figure.suptitle(f"{head} ({words})", fontsize=10)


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
        figure = new_figure(options.size or (12.0, 9.0), options.dpi)
        calibration_figure(figure, data, title=title)
    return save_figure(figure, path, dpi=options.dpi, fmt=options.format)


def render_calibration(
    logs: Sequence[str],
    geometry: Any,
    path: str | os.PathLike[str],
    *,
    options: Any,
    figure_options: FigureOptions | None = None,
    reference: str | None = None,
    calibrated: str | None = None,
    truths: Mapping[tuple[str, str], FloatArray] | None = None,
) -> Path:
    """Calibrate ``logs`` from the nominal ``geometry`` (as ``lcest calibrate`` does) and draw it.

    ``reference`` adds the reference points of a reference file, checked and matched to logs by
    path or file name as for ``lcest calibrate`` (`lcest.calib.reference.load_references`);
    ``calibrated`` (a geometry file from ``lcest calibrate``) adds each log's estimate with that
    geometry, a check that the file reproduces the calibrated points.
    """
    from lcest.calib.calibrate import CalibrationOptions, calibrate
    from lcest.calib.problem import Session
    from lcest.calib.reference import load_references
    from lcest.estimate import estimate_log, link_poses, load_window, selected_contacts
    from lcest.geometry import load_geometry

    specs = selected_contacts(geometry, options.contact)
    sessions = []
    for log_path in logs:
        joint_log = load_window(log_path, options)
        sessions.append(Session(log_path, {s.name: link_poses(joint_log, geometry, s) for s in specs}))
    # the same checks as `lcest calibrate --reference`: every entry must name one of these logs
    # and contacts, unknown keys are refused
    references = (
        load_references(reference, list(logs), [s.name for s in specs]) if reference is not None else []
    )
    result = calibrate(
        specs,
        sessions,
        references,
        # leave-one-log-out is not drawn: skip its refits
        CalibrationOptions(loss=options.loss, sigma=options.sigma, leave_one_out=False),
        source=str(geometry.path),
    )
    checks: dict[tuple[str, str], FloatArray] = {}
    if calibrated is not None:
        refined = load_geometry(calibrated)
        for log_path in logs:
            for estimate in estimate_log(log_path, refined, options).contacts:
                if estimate.position is not None:
                    checks[(log_path, estimate.name)] = estimate.position
    data = calibration_data(result, truths=truths, checks=checks)
    title = f"Calibration of {Path(str(geometry.path)).name} from {len(logs)} log(s)"
    return render_calibration_data(data, path, options=figure_options, title=title)
