"""What every figure kind shares: the data to draw, the geometry of the sweep, style and files.

* pure numpy helpers that turn poses and results into things to draw -- `sweep_geometry`
  (world-frame poses of the contact shape), `view_plane` (the best plane of motion, from a PCA of
  the swept geometry), `projected_ellipse` (the 95 % covariance ellipsoid seen in that plane) and
  `downweighted_mask`;
* `draw_sweep_3d`, used by the sensing and observability figures;
* `plot_style`, `new_figure` and `save_figure`: a bare `matplotlib.figure.Figure` (no pyplot
  state, so always headless), saved in the format of the file name without timestamps so the
  same input gives the same bytes.

All positions are world frame.  Figures show metres in the overview panels and millimetres
relative to the estimate in the zoom panels, and say so on their axes.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
from collections.abc import Iterator, Mapping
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
    ``origin_words`` names the origin in panel titles ("the estimate", ...).
    """

    origin: FloatArray
    basis: FloatArray  # (3, 2), world frame
    normal: FloatArray
    spread: FloatArray
    origin_words: str = "the sweep's centre"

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
    along: FloatArray | None = None,
    origin_words: str | None = None,
) -> ViewPlane:
    """The best plane of motion: PCA of the swept geometry (largest two variances span the view).

    With ``edge_on_normal`` (an estimated environment plane's normal) the view instead contains
    that normal and the main direction of motion within the plane, so the plane is seen edge-on
    and the distances to it are visible; ``along`` (with ``edge_on_normal``) picks the first view
    axis instead of the main direction of motion.  ``origin`` defaults to the centroid of the
    sweep; ``origin_words`` names it in panel titles.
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
        first = vectors[:, 0] if along is None else np.asarray(along, dtype=np.float64)
        in_plane = first - (first @ n) * n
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
    words = origin_words or ("the sweep's centre" if origin is None else "the estimate")
    return ViewPlane(origin=o, basis=basis, normal=normal, spread=spread, origin_words=words)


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
    shown = [sweep.points]
    if estimate is not None and estimate.plane is not None:
        patch = plane_patch(estimate.plane, sweep.points)
        ax.add_collection3d(Poly3DCollection(  # type: ignore[attr-defined]
            [patch], facecolors=_EST_COLOR, alpha=0.15, edgecolors=_EST_COLOR, linewidths=0.8,
            label="estimated plane"))
        shown.append(patch)
    if center is not None:
        ax.scatter(*center, color=_EST_COLOR, marker="*", s=120, depthshade=False,  # type: ignore[misc]
                   label="estimated contact", zorder=5)
    if truth is not None:
        ax.scatter(*np.asarray(truth), color=_TRUTH_COLOR, marker="X", s=70,  # type: ignore[misc]
                   depthshade=False, label="true contact", zorder=6)
    if center is not None:
        shown.append(center[None, :])
    _equal_3d(ax, np.vstack(shown))
    ax.set_xlabel("world x (m)")
    ax.set_ylabel("world y (m)")
    ax.set_zlabel("world z (m)")  # type: ignore[attr-defined]
    return artist


def plane_patch(plane: tuple[FloatArray, float], points: FloatArray) -> FloatArray:
    """(4, 3) corners of the square of ``plane`` (unit normal n, offset h: n.x = h) under the
    ``points`` (world, metres): centred below their centroid, as wide as their spread."""
    normal = np.asarray(plane[0], dtype=np.float64)
    normal = normal / np.linalg.norm(normal)
    centre = points.mean(axis=0)
    foot = centre - (normal @ centre - float(plane[1])) * normal
    t1, t2 = perpendicular_basis(normal)
    flat = points - centre
    half = max(float(np.max(np.abs(flat @ t1))), float(np.max(np.abs(flat @ t2))), 0.01) * 1.1
    return np.array([foot + half * (a * t1 + b * t2)
                     for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))])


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



def trace_view(trace: ContactTrace, sweep: Sweep) -> ViewPlane:
    """The view plane for a trace: the plane of motion, centred on the estimate.

    An environment plane is seen edge-on, with the origin on it below the sweep's centre (the
    plane is then the line v = 0).  A robot face is seen edge-on too (the view contains its mean
    normal and the direction the normal turned), so its poses are lines crossing at the contact
    rather than overlapping squares.
    """
    estimate = trace.estimate
    if estimate.plane is not None:
        normal = np.asarray(estimate.plane[0], dtype=np.float64)
        normal = normal / np.linalg.norm(normal)
        centre = sweep.anchors.mean(axis=0)
        foot = centre - (normal @ centre - float(estimate.plane[1])) * normal
        return view_plane(sweep, origin=foot, edge_on_normal=normal,
                          origin_words="point of the estimated plane below the sweep")
    origin = estimate_center(estimate)
    words = "point of the estimated line" if estimate.position is None else None
    if isinstance(trace.contact.shape, Face) and len(sweep) > 2:
        normals = np.einsum("nij,j->ni", trace.rotations, trace.contact.shape.normal)
        mean = normals.mean(axis=0)
        if np.linalg.norm(mean) > 1e-9:
            mean = mean / np.linalg.norm(mean)
            turned = normals - mean
            _, _, rows = np.linalg.svd(turned - turned.mean(axis=0), full_matrices=False)
            return view_plane(sweep, origin=origin, edge_on_normal=mean, along=rows[0],
                              origin_words=words)
    return view_plane(sweep, origin=origin, origin_words=words)


def trace_sweep(trace: ContactTrace, *, half_length: float | None = None) -> Sweep:
    """`sweep_geometry` of a trace, centred on its estimate."""
    return sweep_geometry(trace.contact, trace.rotations, trace.translations,
                          times_s=trace.times_s, center=estimate_center(trace.estimate),
                          half_length=half_length)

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


