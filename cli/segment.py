"""``lcest segment``: the contact episodes of a long log, each with its estimate."""

from __future__ import annotations

import click
from lcest.cli.examples import examples
from lcest.cli.options import POSITIVE_METRES, make_read_options, read_options


@click.command(
    epilog=examples("lcest segment puma_ref.csv --geometry puma_true.yaml --min-duration 2",
                    "lcest segment puma_e.mcap --geometry puma_true.yaml --json")
)
@click.argument("log_path", metavar="LOG")
@click.option("--geometry", "-g", required=True, metavar="G.yaml", help="Geometry file.")
@click.option("--contact", default=None, metavar="NAME", help="Only this contact.")
@click.option("--min-duration", type=click.FloatRange(min=0), default=None, metavar="S",
              help="Shortest episode in seconds (default 2; at least 10 samples).")
@click.option("--sigma", type=POSITIVE_METRES, default=None, metavar="M",
              help="Distance noise std in metres (default: the geometry file's, else from short "
                   "windows of the log).")
@click.option("--start", type=float, default=None, metavar="S",
              help="Only from S seconds after the log start.")
@click.option("--end", type=float, default=None, metavar="S",
              help="Only up to S seconds after the log start.")
@click.option("--json", "as_json", is_flag=True, help="One JSON document on stdout.")
@click.option("-o", "--output", default=None, metavar="SEGMENTS.json",
              help="Also write the JSON document ('-': to stdout).")
@read_options
def segment(log_path: str, geometry: str, contact: str | None, min_duration: float | None,
            sigma: float | None, start: float | None, end: float | None, as_json: bool,
            output: str | None, topic: str | None, time_source: str, angle_unit: str | None) -> None:
    """Split LOG into contact episodes and free motion, and estimate each episode.

    An episode is a stretch in which every sample fits one stationary contact of the contact's
    shape (rms distance residual within 2 sigma), whose motion determines it and whose
    residuals pass the misfit test (white in time); a stretch that fails only the last is
    contact-like free motion, named in a warning.  With a geometry whose contact has a prior:
    (a measured shape, before lcest calibrate) such stretches stay episodes, marked "not
    confirmed".  Each is estimated as `lcest estimate --start/--end` would for its window (the
    times printed are that window); episodes at the same environment point within 3 combined
    std share a group.
    """
    from lcest.atomic import atomic_open, check_output_path
    from lcest.estimate import EstimateOptions
    from lcest.geometry import load_geometry
    from lcest.report import dumps
    from lcest.segment import DEFAULT_MIN_DURATION_S, SegmentOptions, format_segmentations, segment_log

    if start is not None and end is not None and end < start:
        raise click.UsageError(f"--end {end:g} is before --start {start:g}")
    if output == "-" and as_json:
        raise click.UsageError("-o - already writes the JSON document to stdout; drop --json")
    if output is not None and output != "-":
        check_output_path(output, inputs=(log_path,))
    geo = load_geometry(geometry)
    if contact is not None:
        geo.contact(contact)  # fail early, listing the contacts
    options = SegmentOptions(
        estimate=EstimateOptions(read=make_read_options(topic, time_source, angle_unit, geo, contact),
                                 contact=contact, start_s=start, end_s=end, sigma=sigma),
        min_duration_s=DEFAULT_MIN_DURATION_S if min_duration is None else min_duration,
    )
    results = segment_log(log_path, geo, options)
    document = {"lcest": 1, "results": [r.to_json() for r in results]}
    if as_json or output == "-":
        click.echo(dumps(document))
    else:
        click.echo(format_segmentations(results))
    if output is not None and output != "-":
        with atomic_open(output, "w") as handle:
            handle.write(dumps(document) + "\n")
