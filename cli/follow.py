"""``lcest estimate --follow``: the click side of online estimation (`lcest.follow` does the work).

`run_follow` is called from the ``estimate`` command when ``--follow`` (or one of its companion
options) is given.  It checks the option combination, prints one JSON line per update on stdout
and maps the outcome to the exit codes of the CLI contract: 0 when the target std was met (or, with
no ``--until-std``, when the final estimate is identifiable), 3 when the source ended first.
"""

from __future__ import annotations

from typing import Any

import click

#: Options of ``lcest estimate`` that only make sense with ``--follow``.
FOLLOW_ONLY = ("--every", "--every-s", "--until-std", "--timeout", "--poll")


def run_follow(
    logs: tuple[str, ...],
    geometry: str,
    *,
    follow: bool,
    contact: str | None,
    every: int | None,
    every_s: float | None,
    until_std: float | None,
    timeout: float | None,
    poll: float | None,
    sigma: float | None,
    topic: str | None,
    time_source: str,
    angle_unit: str | None,
    unsupported: dict[str, Any],
) -> None:
    """Follow ``logs[0]`` and print updates; raise QualityGateFailed for exit 3.

    ``unsupported`` maps the estimate options that do not apply to a follow (``--start``,
    ``--json``, ...) to their values; any that is set is a usage error.
    """
    from lcest.cli.main import QualityGateFailed

    from lcest.estimate import quality_failures
    from lcest.follow import DEFAULT_POLL_S, FollowOptions, FollowUpdate
    from lcest.follow import follow as follow_source
    from lcest.geometry import load_geometry
    from lcest.report import dumps, follow_record

    if not follow:
        raise click.UsageError(f"{', '.join(FOLLOW_ONLY)} only apply with --follow")
    if len(logs) != 1:
        raise click.UsageError(f"--follow takes one SOURCE (a file or -), got {len(logs)}")
    given = [name for name, value in unsupported.items() if value not in (None, False)]
    if given:
        raise click.UsageError(
            f"{', '.join(given)} cannot be combined with --follow (it prints JSON lines; use "
            "--until-std as its quality gate)"
        )
    if every is not None and every_s is not None:
        raise click.UsageError("--every and --every-s are exclusive")
    geo = load_geometry(geometry)
    if contact is not None:
        geo.contact(contact)  # fail early, listing the contacts
    options = FollowOptions(
        contact=contact,
        every_n=every,
        every_s=every_s,
        until_std=until_std,
        timeout_s=timeout,
        poll_s=DEFAULT_POLL_S if poll is None else poll,
        sigma=sigma,
        topic=topic,
        time_source=time_source,  # type: ignore[arg-type]
        angle_unit=angle_unit,  # type: ignore[arg-type]
    )

    def emit(update: FollowUpdate) -> None:
        click.echo(dumps(follow_record(update), indent=None))

    result = follow_source(logs[0], geo, options, emit)
    if result.stopped == "interrupted":
        # Ctrl-C: the final line is out; the exit code says the follow did not end by itself
        raise KeyboardInterrupt
    if result.reached_target:
        return
    reasons = quality_failures([result.estimate], until_std)
    if reasons:
        ended = {"eof": "the input ended", "timeout": "the timeout passed",
                 "end": "the mcap data section ended", "interrupted": "it was interrupted",
                 "target": ""}[result.stopped]
        # quality_failures words the std test after batch --require-std; here it is --until-std
        reasons = [r.replace("--require-std", "--until-std") for r in reasons]
        raise QualityGateFailed([f"{ended} first; {reasons[0]}", *reasons[1:]],
                                where="the final JSON line")
