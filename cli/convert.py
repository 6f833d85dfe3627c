"""``lcest convert``: any supported log to the normalised wide CSV."""

from __future__ import annotations

import click
from lcest.cli.examples import examples
from lcest.cli.options import make_read_options, read_options
from lcest.cli.progress import wrote


@click.command(epilog=examples(
    "lcest convert puma_b.bag -o b.csv", "lcest convert puma_e.mcap -o - --joints joint2,joint3",
))
@click.argument("log", metavar="LOG")
@click.option("-o", "--output", required=True, metavar="OUT.csv", help="Output CSV (- for stdout).")
@click.option("--joints", default=None, metavar="a,b,..", help="Only these joints, in this order.")
@read_options
def convert(log: str, output: str, joints: str | None, topic: str | None, time_source: str,
            angle_unit: str | None) -> None:
    """Write LOG as wide CSV: time (s), then one column per joint (rad or m)."""
    from lcest.formats import read_log

    from lcest.atomic import check_output_path
    from lcest.csvout import write_wide_csv

    if output != "-":
        check_output_path(output, inputs=(log,))
    from dataclasses import replace

    selected = None if joints is None else tuple(j.strip() for j in joints.split(",") if j.strip())
    read = make_read_options(topic, time_source, angle_unit)
    if selected:  # a joint appearing partway through the log cuts only when it is selected
        read = replace(read, required_joints=frozenset(selected))
    joint_log = read_log(log, read)
    write_wide_csv(joint_log, output, selected, angle_unit=angle_unit)
    wrote([output])
