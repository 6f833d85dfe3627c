"""``lcest demo``: the bundled PUMA 560 example, from any folder."""

from __future__ import annotations

import click
from lcest.cli.examples import examples


@click.command(epilog=examples("lcest demo -o demo-out"))
@click.option("-o", "--output", "output_dir", default=None, metavar="DIR",
              help="Also write the reports and the calibrated geometry into DIR.")
def demo(output_dir: str | None) -> None:
    """Estimate and calibrate on the bundled sample logs and compare with the truth."""
    from lcest.cli.progress import on_terminal, wrote

    from lcest.atomic import atomic_outputs
    from lcest.demo import format_demo, run_demo

    with on_terminal(), atomic_outputs():  # the files in DIR appear together or not at all
        demo_result = run_demo(output_dir)
    click.echo(format_demo(demo_result))
    wrote(list(demo_result.outputs))
