"""``lcest plot --kind segments``: a long log's contact episodes on the time axis.

Two panels per log and contact, sharing the time axis: the distance residual of every episode
sample to its own episode's estimate (mm, coloured by group, with the +-2 sigma band), and the
rms residual of each short window's own best single-contact fit in units of sigma, with the
`lcest.segment.FREE_RATIO` line above which a stretch is free motion.  Episodes are shaded in
both; contact-like stretches that are not episodes (`Segmentation.rejected`) are hatched.
The drawing functions take matplotlib Axes; the CLI picks the file and the backend.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from lcest.segment import Segmentation, WindowCosts

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from lcest.geometry import Geometry
    from lcest.jointlog import JointLog
    from lcest.plots import FigureOptions, PlotRequest
    from lcest.segment import SegmentOptions

FloatArray = NDArray[np.float64]

#: Most residual points drawn per panel (long logs are thinned evenly; the spans stay exact).
MAX_DRAWN_SAMPLES = 20_000
_FREE_COLOR = "0.85"


@dataclass(frozen=True)
class SegmentPlotData:
    """What the segments figure shows for one log and contact.

    ``times_s`` (n,) seconds from the log start; ``residuals`` (n,) metres, each episode sample's
    distance to its own episode's estimate (NaN outside episodes); ``window_times_s`` and
    ``window_ratios`` the centre and the rms residual over sigma of each short window's own best
    fit; ``segmentation`` the episodes and free stretches.
    """

    times_s: FloatArray
    residuals: FloatArray
    window_times_s: FloatArray
    window_ratios: FloatArray
    segmentation: Segmentation


def segment_plot_data(joint_log: JointLog, geometry: Geometry,
                      segmentation: Segmentation, *, origin_ns: int | None = None) -> SegmentPlotData:
    """Residuals and window fits of ``segmentation`` (made from ``joint_log``)."""
    from lcest.estimate import link_poses
    from lcest.solve import signed_distances

    spec = geometry.contact(segmentation.contact)
    rotations, translations = link_poses(joint_log, geometry, spec)
    origin = int(joint_log.stamps_ns[0]) if origin_ns is None else origin_ns
    times = (joint_log.stamps_ns - origin).astype(np.float64) * 1e-9
    residuals = np.full(len(times), np.nan)
    for episode in segmentation.episodes:
        span = slice(episode.start_index, episode.stop_index)
        residuals[span] = signed_distances(spec, rotations[span], translations[span],
                                           episode.estimate.contacts[0])
    costs = WindowCosts(spec, rotations, translations)
    window = segmentation.window
    starts = np.arange(0, max(len(times) - window, 0) + 1, max(window // 2, 1))
    fit = costs.fit(starts, starts + window, segmentation.sigma)
    ratios = np.sqrt(fit.sse / (costs.components * window)) / segmentation.sigma
    centres = times[np.minimum(starts + window // 2, len(times) - 1)]
    return SegmentPlotData(times, residuals, centres, ratios, segmentation)


def _group_color(group: int) -> str:
    return f"C{group % 10}"


def _shade_episodes(ax: Axes, segmentation: Segmentation, *, label: bool) -> None:
    for segment in segmentation.segments:
        if segment.episode is None:
            ax.axvspan(segment.start_s, segment.end_s, color=_FREE_COLOR, alpha=0.5, linewidth=0)
            continue
        group = segmentation.episodes[segment.episode].span.group
        ax.axvspan(segment.start_s, segment.end_s, color=_group_color(group), alpha=0.12,
                   linewidth=0)
        if label:
            ax.text(0.5 * (segment.start_s + segment.end_s), 1.0, f"E{segment.episode} g{group}",
                    transform=ax.get_xaxis_transform(), ha="center", va="bottom", fontsize=8)
    # contact-like stretches whose residuals failed the misfit test: free motion, hatched
    for stretch in segmentation.rejected:
        ax.axvspan(stretch.start_s, stretch.end_s, facecolor="none", edgecolor="0.45",
                   hatch="//", linewidth=0)
        if label:
            ax.text(0.5 * (stretch.start_s + stretch.end_s), 1.0, "not an episode",
                    transform=ax.get_xaxis_transform(), ha="center", va="bottom", fontsize=7,
                    color="0.35")


def draw_segment_residuals(ax: Axes, data: SegmentPlotData) -> None:
    """Each episode's samples: distance (mm) to its estimate against time, by group."""
    segmentation = data.segmentation
    step = max(1, len(data.times_s) // MAX_DRAWN_SAMPLES)
    _shade_episodes(ax, segmentation, label=True)
    for episode in segmentation.episodes:
        span = slice(episode.start_index, episode.stop_index, step)
        ax.plot(data.times_s[span], data.residuals[span] * 1e3, linestyle="none", marker=".",
                markersize=2, color=_group_color(episode.span.group))
    band = 2.0 * segmentation.sigma * 1e3
    ax.axhline(band, color="0.3", linestyle="--", linewidth=0.8,
               label=f"2 sigma ({band:.3g} mm)")
    if data.residuals.size and np.nanmin(data.residuals, initial=0.0) < 0:
        ax.axhline(-band, color="0.3", linestyle="--", linewidth=0.8)
    ax.set_ylabel("distance to episode estimate (mm)")
    ax.set_title(f"{os.path.basename(segmentation.log)}: contact {segmentation.contact}, "
                 f"{len(segmentation.episodes)} episodes in {len(segmentation.groups())} groups",
                 pad=14)
    ax.legend(loc="upper right", fontsize=8)


def draw_window_fit(ax: Axes, data: SegmentPlotData) -> None:
    """Rms residual over sigma of each short window's own best single-contact fit (log scale)."""
    segmentation = data.segmentation
    _shade_episodes(ax, segmentation, label=False)
    ratios = np.maximum(data.window_ratios, 1e-3)
    ax.plot(data.window_times_s, ratios, color="#1f77b4", linewidth=0.7,
            label=f"windows of {segmentation.window} samples")
    ax.axhline(segmentation.free_ratio, color="#d62728", linestyle="--", linewidth=0.9,
               label=f"free motion above {segmentation.free_ratio:g} sigma")
    ax.set_yscale("log")
    ax.set_xlabel("time since log start (s)")
    ax.set_ylabel("window fit: rms residual / sigma")
    ax.legend(loc="upper right", fontsize=8)


def segments_figure(figure: Figure, data: Sequence[SegmentPlotData]) -> None:
    """Two panels (residuals, window fits) per log and contact, stacked."""
    axes = figure.subplots(2 * len(data), 1, squeeze=False)[:, 0]
    for k, item in enumerate(data):
        top, bottom = axes[2 * k], axes[2 * k + 1]
        bottom.sharex(top)
        draw_segment_residuals(top, item)
        draw_window_fit(bottom, item)


def render_segments(
    logs: Sequence[str],
    geometry: Geometry,
    path: str | os.PathLike[str],
    *,
    options: SegmentOptions,
    figure_options: FigureOptions,
) -> None:
    """Segment every log (as `lcest segment`) and save the segments figure to ``path``."""
    from lcest.plots import figure_format, new_figure, plot_style, save_figure
    from lcest.segment import read_for_segmenting, segment_joint_log

    if os.fspath(path) != "-":
        figure_format(path)
    data = []
    for log_path in logs:
        joint_log, origin = read_for_segmenting(log_path, options)
        for segmentation in segment_joint_log(joint_log, geometry, options, origin_ns=origin):
            data.append(segment_plot_data(joint_log, geometry, segmentation, origin_ns=origin))
    size = figure_options.size or (12.0, 5.5 * len(data) + 0.5)
    with plot_style():
        figure = new_figure(size, figure_options.dpi)
        segments_figure(figure, data)
    save_figure(figure, path, dpi=figure_options.dpi, fmt=figure_options.format)


def plot(request: PlotRequest) -> Path:
    """``lcest plot --kind segments``: segment the request's logs with its reading, window and
    sigma options (the plain closed forms, whatever loss it names) and save the figure."""
    from dataclasses import replace

    from lcest.segment import SegmentOptions

    options = SegmentOptions(estimate=replace(request.options, keep_residuals=False,
                                              loss="linear"))
    render_segments(request.logs, request.geometry, request.output, options=options,
                    figure_options=request.figure)
    return Path(request.output)
