"""``lcest schema``: the JSON Schema of a command's JSON output."""

from __future__ import annotations

import click
from lcest.cli.examples import examples

from lcest.schemas import SCHEMAS


@click.command(epilog=examples("lcest schema estimate > estimate.schema.json"))
@click.argument("command", type=click.Choice(SCHEMAS), metavar="|".join(SCHEMAS))
def schema(command: str) -> None:
    """Print the JSON Schema (draft 2020-12) of COMMAND's JSON output on stdout.

    estimate: --json, -o REPORT.json, report.json, --jsonl lines and --follow lines;
    calibrate: --json and report.json; info: --json.  The "lcest" key is the schema version.
    """
    from lcest.schemas import schema_text

    click.echo(schema_text(command), nl=False)
