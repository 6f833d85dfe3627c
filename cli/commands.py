"""The list of subcommands; each lives in its own module and imports heavy libraries lazily."""

from __future__ import annotations

import click
from lcest.cli.calibrate import calibrate
from lcest.cli.convert import convert
from lcest.cli.demo import demo
from lcest.cli.estimate import estimate
from lcest.cli.impact import impact
from lcest.cli.info import info
from lcest.cli.plot import plot
from lcest.cli.schema import schema
from lcest.cli.segment import segment
from lcest.cli.simulate import simulate

ALL: tuple[click.Command, ...] = (
    info,
    convert,
    estimate,
    simulate,
    plot,
    demo,
    calibrate,
    impact,
    segment,
    schema,
)
