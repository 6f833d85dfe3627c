"""``lcest info``: what a log holds."""

from __future__ import annotations

import click
from lcest.cli.examples import examples
from lcest.cli.options import make_read_options, read_options


@click.command(epilog=examples(
    "lcest info puma_b.bag puma_c_ros2 puma_e.mcap", "lcest info puma_ref.csv --json",
))
@click.argument("logs", nargs=-1, required=True, metavar="LOG...")
@read_options
@click.option("--json", "as_json", is_flag=True, help="One JSON document on stdout.")
def info(logs: tuple[str, ...], topic: str | None, time_source: str, angle_unit: str | None,
         as_json: bool) -> None:
    """Format, storage, topics, joint names, samples, time span, rate and warnings of each LOG."""
    from lcest.loginfo import (
        NoJointStateError,
        format_summary,
        info_document,
        summarise,
        topic_lines,
    )
    from lcest.report import dumps

    options = make_read_options(topic, time_source, angle_unit)
    summaries = []
    for log in logs:
        try:
            summaries.append(summarise(log, options))
        except NoJointStateError as exc:
            heading = ("no sensor_msgs/JointState" if topic is None else f"no topic {topic}")
            # with --json stdout stays one JSON document: the listing goes to stderr, above the
            # error, which stays one short line
            click.echo("\n".join([f"{log}", f"  topics ({heading})",
                                   *topic_lines(exc.info.topics),
                                   *(f"  warning      {w}" for w in exc.info.warnings)]),
                       err=as_json)
            raise exc.listed() from None
    if as_json:
        click.echo(dumps(info_document(summaries)))
    else:
        click.echo("\n\n".join(format_summary(s) for s in summaries))
