"""The figure kinds of ``lcest plot --kind``, in one place.

Importing this module is cheap (no numpy, no matplotlib): the CLI reads the names and help text
from `KINDS` when it builds its options.  A kind is drawn by its module, imported only when that
kind is plotted.  Two ways to be a kind:

* ``from_traces=True``: the module defines ``draw_figure(figure, traces)`` (a
  `matplotlib.figure.Figure` and a sequence of `lcest.plots.common.ContactTrace`) and
  ``figure_size(rows) -> (width, height)`` in inches; the logs are estimated with the request's
  options and the traces drawn (`lcest.plots.build.render`), as for sensing and residuals;
* ``from_traces=False``: the module defines ``plot(request: PlotRequest) -> Path``, which does
  its own work (calibration runs the library calibration) and saves the figure.

Adding a kind is adding a module and one `register` call (or one entry below).
"""

from __future__ import annotations

import importlib
import os
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from lcest.calib.calibrate import CalibrationOptions
    from lcest.estimate import EstimateOptions
    from lcest.geometry import Geometry
    from lcest.plots.common import FigureOptions


@dataclass(frozen=True)
class FigureKind:
    """One ``--kind``: its name, the CLI help text, the module that draws it and how."""

    name: str
    help: str
    module: str
    from_traces: bool = True

    def load(self) -> ModuleType:
        return importlib.import_module(self.module)


@dataclass(frozen=True)
class PlotRequest:
    """Everything ``lcest plot`` was asked for, as library values.

    ``options`` reads and estimates the logs; ``calibration`` (calibration kind) holds the
    `lcest.calib.calibrate.CalibrationOptions`, None for `lcest calibrate`'s defaults;
    ``truth``, ``reference`` and ``calibrated`` are file paths or None.
    """

    logs: tuple[str, ...]
    geometry: Geometry
    options: EstimateOptions
    output: str | os.PathLike[str]
    figure: FigureOptions
    truth: str | None = None
    reference: str | None = None
    calibrated: str | None = None
    calibration: CalibrationOptions | None = None
    extra: dict[str, Any] | None = None  # kind-specific settings (none of the built-in kinds)


KINDS: dict[str, FigureKind] = {}


def register(kind: FigureKind) -> None:
    """Add (or replace) a figure kind."""
    KINDS[kind.name] = kind


for _kind in (
    FigureKind(
        "sensing",
        "poses of the contact shape and the estimate (the paper's Fig. 5)",
        "lcest.plots.sensing",
    ),
    FigureKind("residuals", "distances per sample against the noise model", "lcest.plots.residuals"),
    FigureKind(
        "calibration",
        "calibrates G.yaml on the logs exactly as lcest calibrate does and shows contacts "
        "before/after, parameter changes and identifiability",
        "lcest.plots.calibration",
        from_traces=False,
    ),
    FigureKind(
        "observability",
        "eigenvalues of the normal matrix against the threshold and the weakest direction",
        "lcest.plots.observability",
    ),
    FigureKind(
        "segments",
        "the contact episodes of a long log on the time axis, as lcest segment finds them, with "
        "their residuals and each short window's own fit",
        "lcest.plot_segments",
        from_traces=False,
    ),
):
    register(_kind)


def kind(name: str) -> FigureKind:
    """The registered kind ``name``; ValueError listing the kinds otherwise."""
    try:
        return KINDS[name]
    except KeyError:
        raise ValueError(f"unknown figure kind {name!r}; expected one of {', '.join(KINDS)}") from None


def plot(name: str, request: PlotRequest) -> Path:
    """Draw figure kind ``name`` for ``request`` and save it to ``request.output``."""
    entry = kind(name)
    if entry.from_traces:
        from lcest.plots.build import render
        from lcest.plots.traces import traces_for_logs, truth_points

        truths = (
            truth_points(request.truth, request.logs, request.geometry)
            if request.truth is not None
            else None
        )
        _, traces = traces_for_logs(request.logs, request.geometry, request.options, truths=truths)
        return render(name, traces, request.output, options=request.figure)
    result: Path = entry.load().plot(request)
    return result
