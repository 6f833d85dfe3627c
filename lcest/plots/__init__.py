"""Figures of active sensing, one module per figure kind.

* `lcest.plots.kinds`: the registry of ``lcest plot --kind`` kinds (cheap to import);
* `lcest.plots.common`: data to draw, sweep geometry, style and files;
* `lcest.plots.sensing`, `residuals`, `observability`: figures drawn from estimate traces;
* `lcest.plots.calibration`: the figure of a `CalibrationResult`;
* `lcest.plots.traces`: logs and results to traces; `lcest.plots.build`: build and save.

Drawing functions take a matplotlib ``Axes`` (``draw_*``) or a ``Figure`` (``*_figure``); they
never pick a backend or open a window.  The names below stay importable from ``lcest.plots``
(loaded on first use, so importing the package does not import numpy or matplotlib).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from lcest.plots.build import (
        build_figure,
        default_size,
        render,
    )
    from lcest.plots.calibration import (
        CalibrationParameterBar,
        CalibrationPlotData,
        CalibrationPoint,
        LogResidual,
        build_calibration_figure,
        calibration_data,
        calibration_figure,
        calibration_options,
        calibration_title,
        draw_parameter_changes,
        draw_point_changes,
        draw_point_errors,
        draw_residual_change,
        draw_singular_values,
        plot_data,
        render_calibration,
        render_calibration_data,
    )
    from lcest.plots.common import (
        CONFIDENCE,
        FORMATS,
        MAX_DRAWN_POSES,
        STYLE,
        BoolArray,
        ContactTrace,
        EllipseSpec,
        FigureOptions,
        FloatArray,
        Sweep,
        ViewPlane,
        chi2_quantile,
        downweighted_mask,
        draw_sweep_3d,
        estimate_center,
        figure_format,
        fmt_vector,
        new_figure,
        plot_style,
        projected_ellipse,
        residual_components,
        save_figure,
        sweep_geometry,
        thin_indices,
        trace_sweep,
        trace_view,
        view_plane,
    )
    from lcest.plots.kinds import (
        KINDS,
        FigureKind,
        PlotRequest,
        kind,
        plot,
        register,
    )
    from lcest.plots.observability import (
        draw_directions_3d,
        draw_eigenvalues,
        identifiability_threshold,
        observability_figure,
        observability_ylabel,
    )
    from lcest.plots.residuals import (
        draw_residual_histogram,
        draw_residuals_time,
        residual_bounds,
        residuals_figure,
    )
    from lcest.plots.sensing import (
        draw_sweep_plane,
        sensing_figure,
        zoom_half_width,
    )
    from lcest.plots.traces import (
        environment_params,
        make_trace,
        traces_for_logs,
        traces_for_results,
        truth_points,
    )

__all__ = [
    "CONFIDENCE",
    "FORMATS",
    "KINDS",
    "MAX_DRAWN_POSES",
    "STYLE",
    "BoolArray",
    "CalibrationParameterBar",
    "CalibrationPlotData",
    "CalibrationPoint",
    "ContactTrace",
    "EllipseSpec",
    "FigureKind",
    "FigureOptions",
    "FloatArray",
    "LogResidual",
    "PlotRequest",
    "Sweep",
    "ViewPlane",
    "build_calibration_figure",
    "build_figure",
    "calibration_data",
    "calibration_figure",
    "calibration_options",
    "calibration_title",
    "chi2_quantile",
    "default_size",
    "downweighted_mask",
    "draw_directions_3d",
    "draw_eigenvalues",
    "draw_parameter_changes",
    "draw_point_changes",
    "draw_point_errors",
    "draw_residual_change",
    "draw_residual_histogram",
    "draw_residuals_time",
    "draw_singular_values",
    "draw_sweep_3d",
    "draw_sweep_plane",
    "environment_params",
    "estimate_center",
    "figure_format",
    "fmt_vector",
    "identifiability_threshold",
    "kind",
    "make_trace",
    "new_figure",
    "observability_figure",
    "observability_ylabel",
    "plot",
    "plot_data",
    "plot_style",
    "projected_ellipse",
    "register",
    "render",
    "render_calibration",
    "render_calibration_data",
    "residual_bounds",
    "residual_components",
    "residuals_figure",
    "save_figure",
    "sensing_figure",
    "sweep_geometry",
    "thin_indices",
    "trace_sweep",
    "trace_view",
    "traces_for_logs",
    "traces_for_results",
    "truth_points",
    "view_plane",
    "zoom_half_width",
]

_LAZY: dict[str, str] = {
    "FloatArray": "lcest.plots.common",
    "BoolArray": "lcest.plots.common",
    "FORMATS": "lcest.plots.common",
    "CONFIDENCE": "lcest.plots.common",
    "MAX_DRAWN_POSES": "lcest.plots.common",
    "STYLE": "lcest.plots.common",
    "Sweep": "lcest.plots.common",
    "ViewPlane": "lcest.plots.common",
    "EllipseSpec": "lcest.plots.common",
    "ContactTrace": "lcest.plots.common",
    "FigureOptions": "lcest.plots.common",
    "fmt_vector": "lcest.plots.common",
    "chi2_quantile": "lcest.plots.common",
    "estimate_center": "lcest.plots.common",
    "sweep_geometry": "lcest.plots.common",
    "view_plane": "lcest.plots.common",
    "projected_ellipse": "lcest.plots.common",
    "downweighted_mask": "lcest.plots.common",
    "residual_components": "lcest.plots.common",
    "thin_indices": "lcest.plots.common",
    "draw_sweep_3d": "lcest.plots.common",
    "trace_view": "lcest.plots.common",
    "trace_sweep": "lcest.plots.common",
    "figure_format": "lcest.plots.common",
    "plot_style": "lcest.plots.common",
    "new_figure": "lcest.plots.common",
    "save_figure": "lcest.plots.common",
    "draw_sweep_plane": "lcest.plots.sensing",
    "zoom_half_width": "lcest.plots.sensing",
    "sensing_figure": "lcest.plots.sensing",
    "residual_bounds": "lcest.plots.residuals",
    "draw_residuals_time": "lcest.plots.residuals",
    "draw_residual_histogram": "lcest.plots.residuals",
    "residuals_figure": "lcest.plots.residuals",
    "observability_ylabel": "lcest.plots.observability",
    "draw_eigenvalues": "lcest.plots.observability",
    "draw_directions_3d": "lcest.plots.observability",
    "observability_figure": "lcest.plots.observability",
    "identifiability_threshold": "lcest.plots.observability",
    "render": "lcest.plots.build",
    "default_size": "lcest.plots.build",
    "build_figure": "lcest.plots.build",
    "environment_params": "lcest.plots.traces",
    "make_trace": "lcest.plots.traces",
    "traces_for_results": "lcest.plots.traces",
    "traces_for_logs": "lcest.plots.traces",
    "truth_points": "lcest.plots.traces",
    "CalibrationPoint": "lcest.plots.calibration",
    "CalibrationParameterBar": "lcest.plots.calibration",
    "LogResidual": "lcest.plots.calibration",
    "CalibrationPlotData": "lcest.plots.calibration",
    "calibration_data": "lcest.plots.calibration",
    "draw_point_changes": "lcest.plots.calibration",
    "draw_point_errors": "lcest.plots.calibration",
    "draw_parameter_changes": "lcest.plots.calibration",
    "draw_residual_change": "lcest.plots.calibration",
    "draw_singular_values": "lcest.plots.calibration",
    "calibration_figure": "lcest.plots.calibration",
    "build_calibration_figure": "lcest.plots.calibration",
    "render_calibration_data": "lcest.plots.calibration",
    "calibration_options": "lcest.plots.calibration",
    "plot_data": "lcest.plots.calibration",
    "render_calibration": "lcest.plots.calibration",
    "calibration_title": "lcest.plots.calibration",
    "FigureKind": "lcest.plots.kinds",
    "PlotRequest": "lcest.plots.kinds",
    "KINDS": "lcest.plots.kinds",
    "register": "lcest.plots.kinds",
    "kind": "lcest.plots.kinds",
    "plot": "lcest.plots.kinds",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'lcest.plots' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
