"""Figures of lcest.plots, checked through their Axes (what is drawn where), not pixels.

The scene is a synthetic active-sensing sweep: a link edge rolls (+-20 deg about world y) and
slides over a fixed world point, with seeded angular noise on the link pose, like the PUMA
forearm edge on the arm rest.  The estimate is the closed-form edge-point solution with the
sandwich covariance (method.md), computed here independently of the solver module.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.patches import Ellipse

from lcest import plots
from lcest.errors import OutputError
from lcest.results import ContactEstimate
from lcest.shapes import ContactSpec, Edge, Face, Point

CONTACT = np.array([0.60, -0.20, 0.50])
EDGE = Edge(point=np.array([0.06, -0.045, 0.0]), direction=np.array([0.0, 0.0, 1.0]))


def rot_y(angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros((angle.size, 3, 3))
    R[:, 0, 0], R[:, 0, 2], R[:, 1, 1], R[:, 2, 0], R[:, 2, 2] = c, s, 1.0, -s, c
    return R


def small_rotations(rng: np.random.Generator, n: int, std_rad: float) -> np.ndarray:
    """Rotations by random vectors of per-axis std ``std_rad`` (Rodrigues)."""
    w = rng.normal(0.0, std_rad, size=(n, 3))
    theta = np.linalg.norm(w, axis=1)
    k = w / np.where(theta > 0, theta, 1.0)[:, None]
    K = np.zeros((n, 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K = K - K.transpose(0, 2, 1)
    s, c = np.sin(theta)[:, None, None], np.cos(theta)[:, None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def sensing_poses(n: int = 400, noise_deg: float = 0.05, seed: int = 7, contact=CONTACT,
                  sweep_deg: float = 20.0):
    """Link poses whose edge passes through ``contact`` while rolling and sliding, plus noise."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, n)
    angle = np.deg2rad(sweep_deg) * np.sin(2 * np.pi * t)
    slide = 0.15 + 0.15 * t
    R = rot_y(angle)
    U = R @ EDGE.direction
    T = contact - slide[:, None] * U - R @ EDGE.point
    # Noise turns the link about its own origin: lever-arm dependent, heteroscedastic errors.
    R = small_rotations(rng, n, np.deg2rad(noise_deg)) @ R
    return t * 10.0, R, T


def edge_point_estimate(R: np.ndarray, T: np.ndarray, spec: ContactSpec) -> ContactEstimate:
    """Closed-form edge/point estimate with the sandwich covariance (method.md)."""
    A = R @ spec.shape.point + T
    U = R @ spec.shape.direction
    P = np.eye(3) - U[:, :, None] * U[:, None, :]
    S = P.sum(axis=0)
    b = np.einsum("nij,nj->i", P, A)
    p = np.linalg.solve(S, b)
    r = np.einsum("nij,nj->ni", P, p - A)
    n = len(T)
    Si = np.linalg.inv(S)
    C = Si @ (r.T @ r) @ Si * n / (n - 3)
    values, vectors = np.linalg.eigh(S / n)
    dist = np.linalg.norm(r, axis=1)
    return ContactEstimate(
        name="forearm_edge", link="link3", environment="point", shape_type="edge",
        samples_used=n, covariance=C, std=np.sqrt(np.diag(C)), parameter_names=("x", "y", "z"),
        rms_residual=float(np.sqrt(np.mean(dist**2))), sigma=float(np.sqrt(np.mean(dist**2))),
        sigma_source="residuals", condition=float(values[-1] / values[0]), eigenvalues=values,
        weak_direction=vectors[:, 0], weak_std=float(np.sqrt(vectors[:, 0] @ C @ vectors[:, 0])),
        identifiable=bool(values[0] > 7.6e-5), identifiability="identifiable", position=p,
        residuals=dist,
    )


@pytest.fixture(scope="module")
def trace() -> plots.ContactTrace:
    spec = ContactSpec(name="forearm_edge", link="link3", shape=EDGE, environment="point")
    times, R, T = sensing_poses()
    estimate = edge_point_estimate(R, T, spec)
    return plots.make_trace("session_a.csv", spec, estimate, times_s=times, rotations=R,
                            translations=T, truth=CONTACT)


def test_estimate_scene_is_sane(trace):
    # The scene itself: the estimate is within 4 sigma of the truth on every axis.
    error = trace.estimate.position - CONTACT
    assert np.all(np.abs(error) < 4 * trace.estimate.std)


def test_sweep_segments_pass_through_the_contact(trace):
    sweep = plots.trace_sweep(trace, half_length=0.1)
    assert sweep.kind == "segments" and sweep.outline.shape == (400, 2, 3)
    lengths = np.linalg.norm(sweep.outline[:, 1] - sweep.outline[:, 0], axis=1)
    np.testing.assert_allclose(lengths, 0.2, rtol=1e-12)
    # Each segment is centred on the foot of the estimate: within a few residuals of it.
    midpoints = sweep.outline.mean(axis=1)
    np.testing.assert_allclose(midpoints, sweep.anchors, atol=1e-12)
    distance = np.linalg.norm(sweep.anchors - trace.estimate.position, axis=1)
    assert np.max(distance) < 10 * trace.estimate.rms_residual


def test_view_plane_is_the_plane_of_motion(trace):
    sweep = plots.trace_sweep(trace)
    view = plots.trace_view(trace, sweep)
    # The link rolls about world y: the plane of motion is x-z, so the view normal is +-y.
    assert abs(abs(view.normal[1]) - 1.0) < 1e-3
    np.testing.assert_allclose(view.basis.T @ view.basis, np.eye(2), atol=1e-12)
    np.testing.assert_allclose(view.origin, trace.estimate.position)
    assert view.spread[2] < 1e-3 * view.spread[0]


def test_projected_ellipse_follows_the_covariance():
    rng = np.random.default_rng(3)
    L = rng.normal(size=(3, 3))
    C = (L @ L.T) * 1e-6
    basis = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    view = plots.ViewPlane(origin=np.zeros(3), basis=basis[:, :2], normal=basis[:, 2],
                           spread=np.ones(3))
    center = np.array([0.01, 0.02, -0.03])
    ellipse = plots.projected_ellipse(C, view, center)
    assert ellipse is not None
    k = 7.814727903251178  # chi-square(3) 95 % quantile
    # Boundary points of the drawn ellipse satisfy y^T (B^T C B)^-1 y = k.
    M = basis[:, :2].T @ C @ basis[:, :2]
    a = math.radians(ellipse.angle_deg)
    major = np.array([math.cos(a), math.sin(a)])
    minor = np.array([-math.sin(a), math.cos(a)])
    Mi = np.linalg.inv(M)
    for axis, semi in ((major, ellipse.semi_axes[0]), (minor, ellipse.semi_axes[1])):
        y = semi * axis
        assert y @ Mi @ y == pytest.approx(k, rel=1e-9)
    assert ellipse.semi_axes[0] >= ellipse.semi_axes[1]
    np.testing.assert_allclose(ellipse.center, view.project(center))
    # The shadow contains the projection of every point of the 3-D ellipsoid boundary.
    w, V = np.linalg.eigh(C)
    dirs = rng.normal(size=(500, 3))
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    on_surface = (V @ (np.sqrt(k * w)[:, None] * dirs.T)).T
    y = on_surface @ basis[:, :2]
    assert np.max(np.einsum("ni,ij,nj->n", y, Mi, y)) <= k * (1 + 1e-9)
    # And it is tight: the boundary's extreme along the major axis is reached.
    assert np.max(y @ major) == pytest.approx(ellipse.semi_axes[0], rel=0.05)


def test_projected_ellipse_refuses_infinite_covariance():
    view = plots.ViewPlane(np.zeros(3), np.eye(3)[:, :2], np.array([0, 0, 1.0]), np.ones(3))
    C = np.diag([1e-6, np.inf, 1e-6])
    assert plots.projected_ellipse(C, view, np.zeros(3)) is None


def all_texts(figure) -> list[str]:
    """Every title and free text of a figure and its subfigures."""
    texts = [t.get_text() for ax in figure.axes for t in (*ax.texts, ax.title)]
    for sub in (figure, *figure.subfigs):
        if sub._suptitle is not None:
            texts.append(sub._suptitle.get_text())
    return texts


def titled(figure, start: str):
    """The one Axes of ``figure`` whose title starts with ``start``."""
    (ax,) = [ax for ax in figure.axes if ax.get_title().startswith(start)]
    return ax


def _figure(kind, traces, size=(12.0, 5.0)):
    with plots.plot_style():
        return plots.build_figure(kind, traces, plots.FigureOptions(size=size, dpi=60))


def test_sensing_figure_shows_the_estimate_and_its_ellipse(trace):
    figure = _figure("sensing", [trace])
    ax3, ax_plane, ax_zoom = (titled(figure, t) for t in ("3-D", "projected", "zoom"))
    view = plots.trace_view(trace, plots.trace_sweep(trace))
    # The estimate is drawn at the view origin (0, 0) in both 2-D panels, the truth where it is.
    for ax, scale in ((ax_plane, 1.0), (ax_zoom, 1000.0)):
        lines = {line.get_label(): line for line in ax.get_lines()}
        est = lines["estimated contact"]
        np.testing.assert_allclose(
            [est.get_xdata()[0], est.get_ydata()[0]],
            view.project(trace.estimate.position) * scale, atol=1e-12)
        truth = lines["true contact"]
        np.testing.assert_allclose([truth.get_xdata()[0], truth.get_ydata()[0]],
                                   view.project(CONTACT) * scale, atol=1e-12)
    # The ellipse patch in the zoom (mm) has the semi-axes of B^T C B at chi2(3) 95 %.
    (ellipse,) = [p for p in ax_zoom.patches if isinstance(p, Ellipse)]
    expected = plots.projected_ellipse(trace.estimate.covariance, view, trace.estimate.position)
    assert ellipse.width == pytest.approx(2000 * expected.semi_axes[0], rel=1e-12)
    assert ellipse.height == pytest.approx(2000 * expected.semi_axes[1], rel=1e-12)
    assert ellipse.angle == pytest.approx(expected.angle_deg)
    # The zoom is wide enough to show ellipse and truth; segments are drawn in both 2-D panels.
    half = ax_zoom.get_xlim()[1]
    assert half >= 1000 * expected.semi_axes[0]
    assert half >= 1000 * np.linalg.norm(view.project(CONTACT))
    for ax in (ax_plane, ax_zoom):
        (segments,) = [c for c in ax.collections if isinstance(c, LineCollection)]
        assert len(segments.get_segments()) == plots.MAX_DRAWN_POSES
    # Labels with units, a title naming log and contact.
    assert "(m)" in ax3.get_xlabel() and "(m)" in ax_plane.get_xlabel()
    assert "mm" in ax_zoom.get_xlabel()
    assert any("session_a.csv" in t and "forearm_edge" in t for t in all_texts(figure))


def test_unidentifiable_estimate_gets_no_ellipse_but_its_weak_direction():
    spec = ContactSpec(name="forearm_edge", link="link3", shape=EDGE, environment="point")
    times, R, T = sensing_poses(n=200, sweep_deg=0.0, noise_deg=0.02)
    estimate = edge_point_estimate(R, T, spec)
    from dataclasses import replace

    estimate = replace(estimate, identifiable=False, std=np.full(3, np.inf),
                       identifiability="not identifiable: the robot was at rest")
    trace = plots.make_trace("rest.csv", spec, estimate, times_s=times, rotations=R,
                             translations=T)
    figure = _figure("sensing", [trace])
    ax_zoom = titled(figure, "zoom")
    assert not [p for p in ax_zoom.patches if isinstance(p, Ellipse)]
    labels = [line.get_label() for line in ax_zoom.get_lines()]
    assert "undetermined direction" in labels
    assert any("not identifiable" in t for t in all_texts(figure))


def test_residual_figure_plots_the_residuals_and_marks_outliers(trace):
    from dataclasses import replace

    residuals = trace.residuals.copy()
    residuals[[10, 200]] = 0.05
    # The solver counted two down-weighted samples: the figure marks the two largest.
    estimate = replace(trace.estimate, downweighted=2, residuals=residuals)
    marked = plots.make_trace(trace.log, trace.contact, estimate, times_s=trace.times_s,
                              rotations=trace.rotations, translations=trace.translations)
    assert set(np.flatnonzero(marked.outliers)) == {10, 200}
    figure = _figure("residuals", [marked])
    ax_time, ax_hist = figure.axes[:2]
    lines = {line.get_label(): line for line in ax_time.get_lines()}
    drawn = lines["distance (unsigned)"]
    np.testing.assert_allclose(drawn.get_ydata(), residuals * 1000)
    np.testing.assert_allclose(drawn.get_xdata(), trace.times_s)
    flagged = next(v for k, v in lines.items() if k.startswith("down-weighted"))
    np.testing.assert_allclose(flagged.get_xdata(), trace.times_s[[10, 200]])
    # Edge against point: unsigned 2-component distances; the 68.3 % line is sigma * chi(2).
    bound = next(v for k, v in lines.items() if "model 68.3 % below" in k)
    assert bound.get_ydata()[0] == pytest.approx(
        trace.estimate.sigma * 1000 * math.sqrt(-2 * math.log(1 - 0.6827)), rel=1e-6)
    assert ax_time.get_ylabel() == "distance (mm)" and "(s)" in ax_time.get_xlabel()
    # The histogram's total area is one (a density).
    heights = np.array([p.get_width() for p in ax_hist.patches])
    widths = np.array([p.get_height() for p in ax_hist.patches])
    assert float(np.sum(heights * widths)) == pytest.approx(1.0, rel=1e-9)


def test_signed_residuals_get_symmetric_sigma_lines():
    bounds = plots.residual_bounds(0.002, 1)
    assert [(lo, hi) for _, lo, hi in bounds] == [(-0.002, 0.002), (-0.006, 0.006)]
    face = ContactSpec("pad", "link3", Face(np.zeros(3), np.array([0, 0, 1.0])), "point")
    assert plots.residual_components(face) == 1
    edge = ContactSpec("e", "link3", EDGE, "point")
    assert plots.residual_components(edge) == 2


def test_downweighted_mask_takes_the_largest_residuals():
    r = np.array([0.1, -0.9, 0.3, 0.8, -0.2])
    np.testing.assert_array_equal(plots.downweighted_mask(r, 0), False)
    np.testing.assert_array_equal(plots.downweighted_mask(r, 2), [False, True, False, True, False])
    assert plots.downweighted_mask(r, 10).all()


def test_observability_figure_draws_the_turning_angles_and_threshold_in_degrees(trace):
    """Edge against point: the bars are the rms turning angles asin(sqrt(eigenvalue of S / n))
    in degrees, the threshold the solver's 0.5 deg, as the verdict's words say (not rad^2)."""
    figure = _figure("observability", [trace], size=(8, 7))
    ax = figure.axes[0]
    heights = sorted(p.get_height() for p in ax.patches)
    want = np.degrees(np.arcsin(np.sqrt(np.clip(np.sort(trace.estimate.eigenvalues), 0, 1))))
    np.testing.assert_allclose(heights, want, rtol=1e-12)
    assert ax.get_yscale() == "log"
    assert ax.get_ylabel().endswith("(deg)") and "rad" not in ax.get_ylabel()
    dashed = [line for line in ax.get_lines() if "threshold" in str(line.get_label())]
    assert dashed and dashed[0].get_ydata()[0] == pytest.approx(0.5, rel=1e-3)
    assert dashed[0].get_label() == "identifiability threshold (0.5 deg)"
    # the same threshold the solver uses, in the same unit as its verdict text ("needs 0.5")
    from lcest import linear

    assert math.degrees(math.asin(math.sqrt(linear.MIN_DIRECTION_SPREAD))) == pytest.approx(
        dashed[0].get_ydata()[0])


def test_face_and_point_shapes_draw_as_patches_and_trails():
    rng = np.random.default_rng(11)
    n = 50
    R = small_rotations(rng, n, 0.3)
    T = rng.normal(0, 0.05, size=(n, 3))
    face = ContactSpec("pad", "link3", Face(np.array([0.0, 0.0, 0.1]), np.array([1.0, 0, 0])),
                       "point")
    sweep = plots.sweep_geometry(face, R, T, center=np.zeros(3), half_length=0.01)
    assert sweep.kind == "patches" and sweep.outline.shape == (n, 4, 3)
    normals = R @ np.array([1.0, 0, 0])
    # Corners lie in each pose's face plane, the anchor is the foot of the centre on it.
    faces = R @ np.array([0.0, 0.0, 0.1]) + T
    offsets = np.einsum("nkj,nj->nk", sweep.outline - faces[:, None, :], normals)
    np.testing.assert_allclose(offsets, 0.0, atol=1e-12)
    np.testing.assert_allclose(np.cross(sweep.anchors, normals), 0.0, atol=1e-12)
    tip = ContactSpec("tip", "link3", Point(np.array([0.0, 0.0, 0.2])), "plane")
    trail = plots.sweep_geometry(tip, R, T)
    assert trail.kind == "trail"
    np.testing.assert_allclose(trail.anchors, R @ np.array([0.0, 0.0, 0.2]) + T)
    fig = plots.new_figure((5, 4))
    ax = fig.add_subplot()
    view = plots.view_plane(sweep)
    plots.draw_sweep_plane(ax, sweep, view)
    assert any(isinstance(c, PolyCollection) for c in ax.collections)


@pytest.mark.parametrize("suffix", ["png", "svg", "pdf"])
def test_each_file_type_opens_and_is_deterministic(trace, tmp_path: Path, suffix):
    outputs = []
    for attempt in range(2):
        path = tmp_path / f"fig{attempt}.{suffix}"
        plots.render("residuals", [trace], path, options=plots.FigureOptions(size=(6, 3), dpi=50))
        outputs.append(path.read_bytes())
    data = outputs[0]
    if suffix == "png":
        assert data.startswith(b"\x89PNG\r\n\x1a\n")
    elif suffix == "svg":
        root = ET.fromstring(data)
        assert root.tag.endswith("svg")
        assert b"<dc:date>" not in data
    else:
        assert data.startswith(b"%PDF-")
        assert b"CreationDate" not in data
    assert outputs[0] == outputs[1]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_unknown_extension_is_refused(tmp_path: Path):
    with pytest.raises(OutputError, match=r"\.png, \.svg, \.pdf"):
        plots.figure_format(tmp_path / "fig.jpeg")


def test_plane_environment_is_seen_edge_on():
    """A probe tip swept over a table (z = 0.5): the view contains the normal, the plane is a
    horizontal line at the offset, and no ellipse is drawn for tangent-space parameters."""
    from dataclasses import replace

    rng = np.random.default_rng(5)
    n = 120
    R = np.repeat(np.eye(3)[None], n, axis=0)
    tip = np.array([0.0, 0.0, -0.1])
    T = np.column_stack([rng.uniform(0.3, 0.6, n), rng.uniform(-0.2, 0.2, n),
                         0.6 + rng.normal(0, 1e-4, n)])
    spec = ContactSpec("probe", "link6", Point(tip), "plane")
    _, R_edge, T_edge = sensing_poses(n=50)
    base = edge_point_estimate(R_edge, T_edge, ContactSpec("e", "l", EDGE, "point"))
    estimate = replace(base, name="probe", environment="plane", shape_type="point",
                       position=None, plane=(np.array([0.0, 0.0, 1.0]), 0.5), residuals=None,
                       parameter_names=("tilt_1", "tilt_2", "offset"), samples_used=n)
    trace = plots.ContactTrace("table.csv", spec, estimate, np.arange(n) / 100.0, R, T,
                               residuals=T[:, 2] - 0.6, outliers=np.zeros(n, dtype=bool))
    sweep = plots.trace_sweep(trace)
    view = plots.trace_view(trace, sweep)
    np.testing.assert_allclose(view.basis[:, 1], [0.0, 0.0, 1.0], atol=1e-12)
    figure = _figure("sensing", [trace])
    ax = titled(figure, "projected")
    (plane,) = [line for line in ax.get_lines() if line.get_label() == "estimated plane"]
    np.testing.assert_allclose(plane.get_ydata(), 0.5 - view.origin[2], atol=1e-12)
    assert not [p for p in ax.patches if isinstance(p, Ellipse)]
