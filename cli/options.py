"""Click options shared by several commands."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, TypeVar

import click
from lcest.cli.progress import progress

from lcest.errors import Setting
from lcest.losses import LOSSES

F = TypeVar("F", bound=Callable[..., Any])

__all__ = ["POSITIVE_METRES", "make_read_options", "progress", "read_options", "solve_options"]


class PositiveMetres(click.FloatRange):
    """A distance in metres that must be finite and > 0 (noise std, robust loss scale).

    A plain ``FloatRange(min=0, min_open=True)`` lets ``nan`` (every comparison is false) and
    ``inf`` through to the solver; here they are usage errors (exit 2) like any other bad value.
    The range is kept so ``--help`` still shows ``[x>0]``.
    """

    def __init__(self) -> None:
        super().__init__(min=0, min_open=True)

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        metres = super().convert(value, param, ctx)
        if not math.isfinite(metres):
            self.fail(f"{value!r} is not a finite number of metres.", param, ctx)
        return metres


#: Parameter type of options given in metres that must be finite and positive.
POSITIVE_METRES = PositiveMetres()


def read_options(func: F) -> F:
    """``--topic``, ``--time-source`` and ``--angle-unit``: how to read a log.

    The command receives ``angle_unit`` as "rad", "deg" or None (not given: the geometry file's
    ``angle_unit:``, else radians).
    """
    func = click.option(
        "--angle-unit",
        type=click.Choice(["rad", "deg"]),
        default=None,
        help="Unit of revolute joint positions in the log, every format (default: the geometry "
        "file's angle_unit:, else rad). Prismatic joints stay in metres.",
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


def solve_options(loss_help: str = "Robust loss against outliers.") -> Callable[[F], F]:
    """``--start``, ``--end``, ``--sigma``, ``--loss`` and ``--f-scale``: how to solve a log.

    The command receives ``start`` and ``end`` (s from log start, float or None), ``sigma`` and
    ``f_scale`` (m, finite and > 0, or None) and ``loss`` ("linear", "huber" or "cauchy").
    ``loss_help`` is the help text of ``--loss`` (a command may say what it does with the
    down-weighted samples).
    """

    def decorate(func: F) -> F:
        func = click.option(
            "--f-scale",
            type=POSITIVE_METRES,
            default=None,
            metavar="M",
            help="Robust loss scale in metres (default: 3 sigma).",
        )(func)
        func = click.option(
            "--loss",
            type=click.Choice(LOSSES),
            default="linear",
            show_default=True,
            help=loss_help,
        )(func)
        func = click.option(
            "--sigma",
            type=POSITIVE_METRES,
            default=None,
            metavar="M",
            help="Distance noise std in metres (default: from the residuals).",
        )(func)
        func = click.option(
            "--end", type=float, default=None, metavar="S", help="Window end (s from log start)."
        )(func)
        return click.option(
            "--start", type=float, default=None, metavar="S", help="Window start (s from log start)."
        )(func)

    return decorate


def make_read_options(
    topic: str | None, time_source: str, angle_unit: str | None,
    geometry: Any | None = None, contact: str | None = None,
) -> Any:
    """The `ReadOptions` of the read options; with a loaded ``geometry``, completed from it (its
    ``angle_unit:`` unless --angle-unit is given, its prismatic and needed joints)."""
    from lcest.formats import ReadOptions

    read = ReadOptions(topic=topic, time_source=time_source, angle_unit=angle_unit)  # type: ignore[arg-type]
    return read if geometry is None else geometry.read_options(read, contact)


def check_window(start: float | None, end: float | None) -> None:
    """``--start`` after ``--end`` is a usage error (exit 2), not an empty window."""
    if start is not None and end is not None and not start < end:
        raise click.UsageError(f"--start {start:g} s is not before --end {end:g} s")


def warn_unused(reason: str, options: dict[str, Any]) -> None:
    """Warn (stderr) about the options of ``options`` (flag -> value) that were given although
    they do not apply (``reason`` says why: "only --kind calibration reads it")."""
    import logging

    given = [name for name, value in options.items() if value not in (None, False)]
    if given:
        logging.getLogger("lcest.cli").warning(
            "%s ignored: %s", ", ".join(given), reason
        )


class PositiveNewtons(PositiveMetres):
    """A force in newtons that must be finite and > 0 (``--force``)."""

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        newtons = click.FloatRange.convert(self, value, param, ctx)
        if not math.isfinite(newtons):
            self.fail(f"{value!r} is not a finite number of newtons.", param, ctx)
        return newtons


class Vector3(click.ParamType):
    """Three finite comma-separated numbers ``x,y,z`` (world frame); ``nonzero`` refuses 0,0,0."""

    name = "x,y,z"

    def __init__(self, *, nonzero: bool = False) -> None:
        self.nonzero = nonzero

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        if isinstance(value, tuple):
            return value
        try:
            numbers = tuple(float(v) for v in str(value).split(","))
        except ValueError:
            self.fail(f"{value!r} is not three comma-separated numbers x,y,z.", param, ctx)
        if len(numbers) != 3 or not all(math.isfinite(v) for v in numbers):
            self.fail(f"{value!r} is not three finite comma-separated numbers x,y,z.", param, ctx)
        if self.nonzero and not any(numbers):
            self.fail(f"{value!r} is the zero vector; a direction needs a length.", param, ctx)
        return numbers


#: ``--force N``: newtons, finite and > 0.
POSITIVE_NEWTONS = PositiveNewtons()


#: The library parameters whose CLI option is not simply ``--`` + the name with dashes.
_FLAG_OF: dict[str, str] = {
    "approach_s": "--approach", "min_duration_s": "--min-duration",  # lcest simulate, segment
    "start_s": "--start", "end_s": "--end", "at_s": "--at",  # seconds from the log start
    "direction": "--force-direction",  # ImpactRequest.direction
    "impact": "--force",  # EstimateOptions.impact (an ImpactRequest)
    "log_name": "--log", "contact_name": "--contact",  # lcest.impact.compare_assumed
    "fmt": "--format",  # lcest.formats.writers.format_for_path
    "references": "--reference",  # calibrate's reference contact points
    "joint_offset_prior_deg": "--joint-offset-prior",  # CalibrationOptions
}


def cli_setting(setting: Setting) -> str:
    """How the CLI spells a library parameter that a message names: ``--time-source log``.

    The one place where library terms (``time_source="log"``) become flags.
    """
    flag = _FLAG_OF.get(setting.name, "--" + setting.name.replace("_", "-"))
    if setting.value is None:
        return flag
    return f"{flag} {setting.value_text}"
