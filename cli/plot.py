"""``lcest plot``: figures of an estimate (or a calibration), written headless to PNG, SVG or PDF."""

from __future__ import annotations

import re

import click
from lcest.cli.examples import examples
from lcest.cli.options import (
    check_window,
    make_read_options,
    read_options,
    solve_options,
    warn_unused,
)
from lcest.cli.progress import on_terminal, wrote

from lcest.plots.kinds import KINDS

KIND_CHOICES = tuple(KINDS)


def _parse_size(
    ctx: click.Context, param: click.Parameter, value: str | None
) -> tuple[float, float] | None:
    """``WxH`` in inches (``12x5``, ``6.5x4``) -> (width, height)."""
    if value is None:
        return None
    match = re.fullmatch(r"\s*(\d+(?:\.\d*)?)\s*[xX]\s*(\d+(?:\.\d*)?)\s*", value)
    if not match:
        raise click.BadParameter(f"expected WxH in inches, e.g. 12x5; got {value!r}")
    width, height = float(match.group(1)), float(match.group(2))
    if not (0.5 <= width <= 100 and 0.5 <= height <= 100):
        raise click.BadParameter(f"width and height must be 0.5 to 100 inches; got {value!r}")
    return width, height


@click.command(
    epilog=examples(
        "lcest plot puma_e.mcap --geometry puma_true.yaml --kind sensing -o sensing.png",
        "lcest plot puma_ref.csv --geometry puma_ruler.yaml --kind residuals -o residuals.svg",
    )
)
@click.argument("logs", nargs=-1, required=True, metavar="LOG...")
@click.option("--geometry", "-g", required=True, metavar="G.yaml", help="Geometry file.")
@click.option("--kind", type=click.Choice(KIND_CHOICES), default="sensing", show_default=True,
              help="; ".join(f"{k.name}: {k.help}" for k in KINDS.values()) + ".")
@click.option("-o", "--output", required=True, metavar="FIG.png|svg|pdf",
              help="Figure file; the format follows the extension ('-': PNG on stdout).")
@click.option("--contact", default=None, metavar="NAME", help="Only this contact.")
@click.option("--truth", default=None, metavar="TRUTH.yaml",
              help="Truth file of `lcest simulate`: draw the true contact points.")
@click.option("--calibrated", default=None, metavar="C.yaml",
              help="--kind calibration: also show each log's estimate with this calibrated "
                   "geometry (a check that it reproduces the calibrated points).")
@click.option("--reference", default=None, metavar="REF.yaml",
              help="--kind calibration: reference points (as for lcest calibrate).")
@click.option("--dpi", type=click.IntRange(20, 1200), default=150, show_default=True,
              help="Resolution of PNG output (dots per inch).")
@click.option("--size", callback=_parse_size, default=None, metavar="WxH",
              help="Figure size in inches, e.g. 12x5 (default: fits the panels).")
@click.option("--format", "stdout_format", type=click.Choice(["png", "svg", "pdf"]),
              default=None, help="Format when writing to stdout (-o -).")
@solve_options(loss_help="Robust loss; down-weighted samples are marked.")
@read_options
def plot(logs: tuple[str, ...], geometry: str, kind: str, output: str, contact: str | None,
         truth: str | None, calibrated: str | None, reference: str | None, dpi: int,
         size: tuple[float, float] | None, stdout_format: str | None, start: float | None,
         end: float | None, sigma: float | None, loss: str, f_scale: float | None,
         topic: str | None, time_source: str, angle_unit: str | None) -> None:
    """Draw a figure of the contact estimate of each LOG with the geometry G.yaml.

    The figure is written headless (no display needed) and deterministically: the same inputs
    give the same bytes for SVG and PDF.
    """
    import matplotlib

    matplotlib.use("Agg")

    from lcest.atomic import check_output_path
    from lcest.estimate import EstimateOptions
    from lcest.geometry import load_geometry
    from lcest.plots import FigureOptions, PlotRequest, figure_format
    from lcest.plots import plot as draw

    check_window(start, end)
    if kind != "calibration":
        warn_unused(f"only --kind calibration reads it (this is --kind {kind})",
                    {"--calibrated": calibrated, "--reference": reference})
    if kind not in ("sensing", "calibration"):
        warn_unused(f"--kind {kind} draws no true points (sensing and calibration do)",
                    {"--truth": truth})
    if output != "-":
        check_output_path(output, inputs=logs)
        figure_format(output)
    elif stdout_format is None:
        stdout_format = "png"
    geo = load_geometry(geometry)
    if contact is not None:
        geo.contact(contact)  # fail early, listing the contacts
    options = EstimateOptions(
        read=make_read_options(topic, time_source, angle_unit, geo, contact),
        contact=contact, start_s=start, end_s=end, sigma=sigma, loss=loss,  # type: ignore[arg-type]
        f_scale=f_scale, keep_residuals=True,
    )
    with on_terminal():
        draw(kind, PlotRequest(
            logs=logs, geometry=geo, options=options, output=output,
            figure=FigureOptions(size=size, dpi=dpi, format=stdout_format),
            truth=truth, reference=reference, calibrated=calibrated,
        ))
    wrote([output])
