"""What a reviewer would circle on the sensing, observability and residual figures, checked
on their Axes: a sphere on a plane, a motionless robot, where the origin is, the colour bar,
units and thresholds, legends over 3-D panels, model against observed shares."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from lcest import linear, plots
from lcest.shapes import ContactSpec, Face, Sphere

from .test_plots import EDGE, edge_point_estimate, sensing_poses

TABLE = 0.5  # world z of the table plane, metres
RADIUS = 0.03


def titled(figure, start: str):
    (ax,) = [ax for ax in figure.axes if ax.get_title().startswith(start)]
    return ax


def _figure(kind, traces, size=(15.0, 5.5)):
    with plots.plot_style():
        figure = plots.build_figure(kind, traces, plots.FigureOptions(size=size, dpi=60))
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(figure).draw()  # layout done: extents are final
    return figure


def _plane_trace(shape, name: str, noise: float = 2e-4, seed: int = 3) -> plots.ContactTrace:
    """A ball (or probe tip) rolled over the table z = TABLE along a 40 cm arc, with seeded
    height noise; the estimate is the true plane (the figure is under test, not the solver)."""
    rng = np.random.default_rng(seed)
    n = 300
    t = np.linspace(0.0, 1.0, n)
    lift = RADIUS if isinstance(shape, Sphere) else 0.0
    heights = TABLE + lift + rng.normal(0.0, noise, n)
    T = np.column_stack([0.4 + 0.4 * t, 0.1 * np.sin(3 * t), heights]) - shape_point(shape)
    R = np.repeat(np.eye(3)[None], n, axis=0)
    spec = ContactSpec(name, "link6", shape, "plane")
    _, R_edge, T_edge = sensing_poses(n=50)
    base = edge_point_estimate(R_edge, T_edge, ContactSpec("e", "l", EDGE, "point"))
    residuals = heights - lift - TABLE
    estimate = replace(base, name=name, environment="plane", shape_type=shape.type,
                       position=None, plane=(np.array([0.0, 0.0, 1.0]), TABLE),
                       parameter_names=("tilt_1", "tilt_2", "offset"), samples_used=n,
                       weak_direction=np.array([0.0, 1.0, 0.0]), sigma=noise,
                       residuals=residuals, identifiable=True)
    return plots.make_trace("table.csv", spec, estimate, times_s=t * 5, rotations=R,
                            translations=T)


def shape_point(shape) -> np.ndarray:
    return np.asarray(shape.center if isinstance(shape, Sphere) else shape.point)


@pytest.fixture(scope="module")
def ball() -> plots.ContactTrace:
    return _plane_trace(Sphere(np.array([0.0, 0.0, 0.1]), RADIUS), "ball")


def test_a_sphere_on_a_plane_shows_the_plane_the_ball_and_each_distance(ball):
    figure = _figure("sensing", [ball])
    ax3 = titled(figure, "3-D")
    patches = [c for c in ax3.collections if isinstance(c, Poly3DCollection)
               and c.get_label() == "estimated plane"]
    assert len(patches) == 1
    ax_plane = titled(figure, "projected")
    # Seen edge-on with the origin on the plane: the plane is the line v = 0 ...
    (plane,) = [line for line in ax_plane.get_lines() if line.get_label() == "estimated plane"]
    np.testing.assert_allclose(plane.get_ydata(), 0.0, atol=1e-12)
    assert "origin: point of the estimated plane" in ax_plane.get_title()
    # ... and the ball's outline sits on it: circles of the radius, centres one radius above.
    circles = [p for p in ax_plane.patches if type(p).__name__ == "Circle"]
    assert circles and all(c.radius == pytest.approx(RADIUS) for c in circles)
    np.testing.assert_allclose([c.center[1] for c in circles], RADIUS, atol=1e-3)  # noise 0.2 mm
    # The zoom shows every drawn sample's distance from the plane (mm) against the noise band.
    ax_zoom = titled(figure, "distance of each sample from the estimated plane")
    (scatter,) = ax_zoom.collections[:1]
    offsets = scatter.get_offsets()
    drawn = plots.thin_indices(len(ball.times_s))
    np.testing.assert_allclose(offsets[:, 1], ball.residuals[drawn] * 1000, rtol=1e-12)
    assert ax_zoom.get_ylabel() == "signed distance from the estimated plane (mm)"
    low, high = ax_zoom.get_ylim()
    assert low == pytest.approx(-high)
    assert high >= np.max(np.abs(ball.residuals)) * 1000 and high < 5.0  # millimetres, not 30
    labels = [t.get_text() for t in ax_zoom.get_legend().get_texts()]
    assert any(label.startswith("±1 sigma (0.2 mm") for label in labels), labels


def test_a_motionless_robot_keeps_the_overview_at_the_scale_of_the_link():
    spec = ContactSpec(name="forearm_edge", link="link3", shape=EDGE, environment="point")
    times, R, T = sensing_poses(n=200, sweep_deg=0.0, noise_deg=0.02)
    estimate = replace(edge_point_estimate(R, T, spec), identifiable=False,
                       std=np.full(3, np.inf), identifiability="not identifiable: at rest")
    trace = plots.make_trace("rest.csv", spec, estimate, times_s=times, rotations=R,
                             translations=T)
    figure = _figure("sensing", [trace])
    ax_plane = titled(figure, "projected")
    sweep = plots.trace_sweep(trace)
    reach = float(np.max(np.abs(plots.trace_view(trace, sweep).project(sweep.points))))
    for low, high in (ax_plane.get_xlim(), ax_plane.get_ylim()):
        # the drawn edges (<= 0.3 m) set the scale, not the undetermined direction's line (10 m)
        assert -1.5 * reach - 0.05 < low and high < 1.5 * reach + 0.05 and reach < 0.35
    assert "undetermined direction" in [line.get_label() for line in ax_plane.get_lines()]
    assert ax_plane.get_title().endswith("origin: the estimate")


def test_the_colour_bar_sits_under_the_3d_panel_clear_of_the_2d_panels(ball):
    spec = ContactSpec(name="forearm_edge", link="link3", shape=EDGE, environment="point")
    times, R, T = sensing_poses()
    trace = plots.make_trace("a.csv", spec, edge_point_estimate(R, T, spec), times_s=times,
                             rotations=R, translations=T)
    for case in (trace, ball):
        figure = _figure("sensing", [case])
        (bar,) = [ax for ax in figure.axes if ax.get_xlabel() == "time (s)"]
        ax3 = titled(figure, "3-D")
        renderer = figure.canvas.get_renderer()
        box = bar.get_tightbbox(renderer)
        assert box.y1 <= ax3.get_window_extent(renderer).y0 + 1  # below the cube
        panels = [ax for ax in figure.axes if ax.name == "rectilinear" and ax is not bar]
        assert len(panels) == 2
        for ax in panels:
            assert not box.overlaps(ax.get_tightbbox(renderer))
        left, right = sorted(panels, key=lambda ax: ax.get_position().x0)
        # the middle panel's labels (with the old side bar: its label) stay clear of the zoom's
        assert left.get_tightbbox(renderer).x1 < right.get_tightbbox(renderer).x0


def test_a_face_is_seen_edge_on_so_its_poses_cross_at_the_contact():
    face = Face(point=np.array([0.06, 0.0, 0.0]), normal=np.array([1.0, 0.0, 0.0]))
    spec = ContactSpec("pad", "link3", face, "point")
    times, R, T = sensing_poses(n=200)
    normals = R @ face.normal
    trace = plots.make_trace("face.csv", spec, replace(
        edge_point_estimate(R, T, ContactSpec("e", "l", EDGE, "point")), shape_type="face"),
        times_s=times, rotations=R, translations=T)
    view = plots.trace_view(trace, plots.trace_sweep(trace))
    # the view contains the mean normal: every face's normal lies (nearly) in the view plane
    assert np.max(np.abs(normals @ view.normal)) < 0.05
    mean = normals.mean(axis=0) / np.linalg.norm(normals.mean(axis=0))
    assert abs(view.basis[:, 1] @ mean) == pytest.approx(1.0, abs=1e-9)


def test_observability_of_a_plane_is_the_spread_in_mm_against_the_solvers_floor(ball):
    figure = _figure("observability", [ball], size=(8, 8))
    (ax,) = [a for a in figure.axes if a.name == "rectilinear"]
    assert ax.get_ylabel() == "rms spread of the swept points (mm)"
    # the in-plane spread of the ball centres, computed here from the poses
    centres = ball.translations + ball.contact.shape.center
    flat = centres[:, :2] - centres[:, :2].mean(axis=0)
    want = np.sort(np.linalg.svd(flat, compute_uv=False) / math.sqrt(len(flat))) * 1000
    np.testing.assert_allclose(sorted(p.get_height() for p in ax.patches), want, rtol=1e-9)
    needed = max(linear.MIN_SPATIAL_SPREAD, linear.SPREAD_PER_SIGMA * ball.estimate.sigma) * 1000
    (dashed,) = [line for line in ax.get_lines() if "threshold" in str(line.get_label())]
    assert dashed.get_ydata()[0] == pytest.approx(needed)
    assert dashed.get_label() == f"identifiability threshold ({needed:.2g} mm)"
    (ax3,) = [a for a in figure.axes if a.name == "3d"]
    assert "world direction" not in ax3.get_title()
    assert "parameter combination: 1.00 tilt_2" in ax3.get_title()


def test_observability_legends_stay_off_the_3d_panels(ball):
    spec = ContactSpec(name="forearm_edge", link="link3", shape=EDGE, environment="point")
    times, R, T = sensing_poses()
    trace = plots.make_trace("a.csv", spec, edge_point_estimate(R, T, spec), times_s=times,
                             rotations=R, translations=T)
    figure = _figure("observability", [trace, ball], size=(10, 8.5))
    renderer = figure.canvas.get_renderer()
    cubes = [a for a in figure.axes if a.name == "3d"]
    assert len(cubes) == 2
    legends = [ax.get_legend() for ax in figure.axes if ax.get_legend()] + figure.legends
    assert len(legends) == 3  # one per bar panel, one for the 3-D row
    for legend in legends:
        box = legend.get_window_extent(renderer)
        for cube in cubes:
            assert not box.overlaps(cube.get_window_extent(renderer))
    (row,) = figure.legends
    labels = [t.get_text() for t in row.get_texts()]
    # the per-panel sample counts are not claimed for every panel
    assert "edge poses" in labels and "estimated plane" in labels and "weakest direction" in labels
    # one bar panel per unit: degrees for the edge, millimetres for the plane
    bars = {a.get_ylabel().rsplit(" ", 1)[-1] for a in figure.axes if a.name == "rectilinear"}
    assert bars == {"(deg)", "(mm)"}


@pytest.mark.parametrize("scale", [1.0, 2.0, 0.5])
def test_residual_legend_says_model_and_observed_shares(scale):
    """Observed shares are counted from the drawn residuals; the model's are its quantiles.
    Residuals twice (half) the model's sigma fall below the model share (above it)."""
    spec = ContactSpec(name="forearm_edge", link="link3", shape=EDGE, environment="point")
    times, R, T = sensing_poses()
    estimate = edge_point_estimate(R, T, spec)
    estimate = replace(estimate, residuals=estimate.residuals * scale)
    trace = plots.make_trace("a.csv", spec, estimate, times_s=times, rotations=R, translations=T)
    figure = _figure("residuals", [trace], size=(11, 4))
    ax_time = figure.axes[0]
    labels = [t.get_text() for t in ax_time.get_legend().get_texts()]
    sigma = estimate.sigma
    for share, label in zip((0.6827, 0.9973), [x for x in labels if "model" in x], strict=True):
        from scipy.stats import chi

        bound = chi.ppf(share, 2) * sigma
        seen = float(np.mean(estimate.residuals <= bound)) * 100
        assert label == (f"{bound * 1000:.3g} mm: model {share * 100:.1f} % below, "
                         f"observed {seen:.1f} %")
        if scale == 2.0:
            assert seen < share * 100 - 5 or share > 0.99
        if scale == 0.5:
            assert seen > share * 100 + 5 or share > 0.99
    hist_labels = [t.get_text() for t in figure.axes[1].get_legend().get_texts()]
    assert hist_labels[0] == "observed" and hist_labels[1].startswith("model: ")
