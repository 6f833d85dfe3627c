"""Build and save the figure of a kind drawn from traces (sensing, residuals, observability)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from lcest.plots.common import (
    ContactTrace,
    FigureOptions,
    figure_format,
    new_figure,
    plot_style,
    save_figure,
)
from lcest.plots.kinds import kind as figure_kind

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def render(
    kind: str,
    traces: Sequence[ContactTrace],
    path: str | os.PathLike[str],
    *,
    options: FigureOptions | None = None,
) -> Path:
    """Build the ``kind`` figure of ``traces`` and save it to ``path`` (kinds drawn from traces)."""
    options = options or FigureOptions()
    if os.fspath(path) != "-":
        figure_format(path)
    with plot_style():
        figure = build_figure(kind, traces, options)
    return save_figure(figure, path, dpi=options.dpi, fmt=options.format)


def default_size(kind: str, rows: int) -> tuple[float, float]:
    """A legible figure size in inches for ``rows`` rows of ``kind`` panels."""
    size: tuple[float, float] = _trace_kind(kind).figure_size(rows)
    return size


def build_figure(kind: str, traces: Sequence[ContactTrace], options: FigureOptions) -> Figure:
    """The Figure of a kind drawn from traces (``sensing``, ``residuals``, ``observability``)."""
    module = _trace_kind(kind)
    figure = new_figure(options.size or module.figure_size(len(traces)), options.dpi)
    module.draw_figure(figure, traces)
    return figure


def _trace_kind(kind: str) -> Any:
    entry = figure_kind(kind)
    if not entry.from_traces:
        raise ValueError(f"kind {kind!r} is not drawn from estimate traces")
    return entry.load()
