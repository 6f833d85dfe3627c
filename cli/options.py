"""Click options shared by several commands."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

import click

F = TypeVar("F", bound=Callable[..., Any])


def read_options(func: F) -> F:
    """``--topic``, ``--time-source`` and ``--angle-unit``: how to read a log."""
    func = click.option(
        "--angle-unit",
        type=click.Choice(["rad", "deg"]),
        default="rad",
        show_default=True,
        help="Unit of joint angles in CSV logs.",
    )(func)
    func = click.option(
        "--time-source",
        type=click.Choice(["auto", "header", "log"]),
        default="auto",
        show_default=True,
        help="Header stamps (log time where they are zero) or the recorder's log time.",
    )(func)
    return click.option(
        "--topic", metavar="TOPIC", default=None, help="JointState topic (default: the only one)."
    )(func)


def make_read_options(topic: str | None, time_source: str, angle_unit: str) -> Any:
    from lcest.formats import ReadOptions

    return ReadOptions(topic=topic, time_source=time_source, angle_unit=angle_unit)  # type: ignore[arg-type]
