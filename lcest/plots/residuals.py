"""The residuals figure: distance per sample over time and its distribution against the
noise model."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from lcest import units
from lcest.plots.common import _EST_COLOR, BoolArray, ContactTrace, FloatArray
from lcest.residuals import residual_components

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure


def _mm(metres: float) -> str:
    """Three significant digits in mm, never in exponent form (`lcest.units.mm`)."""
    return units.mm(metres, significant=True)


def residual_bounds(sigma: float, components: int) -> list[tuple[str, float, float]]:
    """Reference lines (label, low, high) in metres for residuals of ``components`` components.

    Signed residuals: +-sigma and +-3 sigma.  Unsigned distances (k > 1): the chi(k) * sigma
    quantiles holding the same share of samples (68.3 % and 99.7 %), from zero.  The labels say
    what the noise model predicts; `observed_share` counts what the log did.
    """
    if components <= 1:
        return [(f"±1 sigma ({_mm(sigma)}): model 68.3 % within", -sigma, sigma),
                (f"±3 sigma ({_mm(3 * sigma)}): model 99.7 % within",
                 -3 * sigma, 3 * sigma)]
    from scipy.stats import chi

    bounds = []
    for share in (0.6827, 0.9973):
        high = float(chi.ppf(share, components)) * sigma
        bounds.append((f"{_mm(high)}: model {share:.1%} below".replace("%", " %"),
                       0.0, high))
    return bounds


def observed_share(residuals: FloatArray, low: float, high: float) -> float:
    """Share of ``residuals`` inside [low, high] (fraction, 0-1): what the log did."""
    r = np.asarray(residuals, dtype=np.float64)
    return float(np.mean((r >= low) & (r <= high))) if r.size else math.nan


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
    for (model, low, high), style in zip(residual_bounds(sigma, components), ("--", ":"),
                                         strict=True):
        seen = observed_share(residuals, low, high)
        label = f"{model}, observed {seen * 100:.1f} %"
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
            color="#1f77b4", alpha=0.6, label="observed")
    if s_mm > 0:
        y = np.linspace(low, reach, 200)
        if components == 1:
            density, law = norm.pdf(y, scale=s_mm), f"N(0, {s_mm:.3g} mm)"
        else:
            density = chi.pdf(y, components, scale=s_mm)
            law = f"{s_mm:.3g} mm × chi({components})"
        ax.plot(density, y, color="0.2", linewidth=1.0, label=f"model: {law}")
    ax.set_xlabel("density (1/mm)")
    ax.set_ylabel("signed distance (mm)" if components == 1 else "distance (mm)")

def residuals_figure(figure: Figure, traces: Sequence[ContactTrace]) -> None:
    """Residuals per sample over time and as a histogram, one row per (log, contact)."""
    grid = figure.add_gridspec(len(traces), 2, width_ratios=[3.0, 1.0])
    for row, trace in enumerate(traces):
        est = trace.estimate
        ax_t = figure.add_subplot(grid[row, 0])
        k = residual_components(trace.contact)
        draw_residuals_time(ax_t, trace.times_s, trace.residuals, est.sigma, components=k,
                            outliers=trace.outliers)
        ax_t.set_title(f"{trace.title}\nrms {_mm(est.rms_residual)}, sigma "
                       f"{_mm(est.sigma)} ({est.sigma_source}), "
                       f"{est.samples_used} samples", fontsize=9)
        ax_t.legend(loc="upper right", framealpha=0.85)
        ax_h = figure.add_subplot(grid[row, 1], sharey=ax_t)
        draw_residual_histogram(ax_h, trace.residuals, est.sigma, components=k,
                                outliers=trace.outliers)
        ax_h.set_title("distribution", fontsize=9)
        ax_h.legend(loc="upper right", framealpha=0.85, fontsize=7)
    figure.suptitle("Distance between robot shape and environment at the estimate, per sample")



def figure_size(rows: int) -> tuple[float, float]:
    """Inches for ``rows`` rows of residual panels."""
    return (11.0, 3.4 * rows + 0.4)


draw_figure = residuals_figure
