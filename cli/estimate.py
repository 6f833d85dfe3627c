"""``lcest estimate``: contact location per log from stored link geometry."""

from __future__ import annotations

import contextlib
from dataclasses import replace

import click
from lcest.cli.examples import examples
from lcest.cli.options import (
    POSITIVE_METRES,
    POSITIVE_NEWTONS,
    Vector3,
    check_window,
    cli_setting,
    make_read_options,
    progress,
    read_options,
    solve_options,
)
from lcest.cli.progress import on_terminal, wrote


@click.command(
    epilog=examples(
        "lcest estimate puma_e.mcap --geometry puma_true.yaml",
        "lcest estimate puma_ref.csv puma_b.bag puma_c_ros2 --geometry puma_true.yaml --json "
        "-o report.json",
        "lcest estimate --follow - --geometry puma_true.yaml --every 400 < puma_d.csv",
    )
)
@click.argument("logs", nargs=-1, required=True, metavar="LOG...")
@click.option("--geometry", "-g", required=True, metavar="G.yaml", help="Geometry file.")
@click.option("--contact", default=None, metavar="NAME", help="Only this contact.")
@solve_options()
@click.option("--require-std", type=POSITIVE_METRES, default=None,
              metavar="M", help="Exit 3 when any std exceeds M metres.")
@click.option("--allow-misfit", is_flag=True,
              help="Do not fail the quality gate (exit 3) when the residuals do not fit the "
              "joint-noise model; the verdict is still printed.")
@click.option("--joint-noise", type=click.FloatRange(min=0, min_open=True), default=None,
              metavar="DEG", help="Joint noise std you know (deg; mm for prismatic joints): the "
              "misfit test also checks the residuals' size against it.")
@click.option("--json", "as_json", is_flag=True, help="One JSON document on stdout.")
@click.option("--jsonl", "as_jsonl", is_flag=True, help="One JSON object per log per line.")
@click.option("-o", "--output", default=None, metavar="REPORT.json",
              help="Also write the JSON report.")
@click.option("--report", "report_dir", default=None, metavar="DIR",
              help="Also write a report folder: report.json, report.md, figures, report.html.")
@click.option("-j", "--jobs", type=click.IntRange(min=1), default=1, show_default=True,
              help="Logs estimated in parallel (process pool); output order is input order.")
@click.option("--follow", is_flag=True,
              help="Follow one growing CSV/mcap file or - (CSV on stdin); print JSON lines.")
@click.option("--every", type=click.IntRange(min=1), default=None, metavar="N",
              help="With --follow: an update every N samples (default 1000).")
@click.option("--every-s", type=click.FloatRange(min=0, min_open=True), default=None, metavar="T",
              help="With --follow: an update every T seconds of log time.")
@click.option("--until-std", type=POSITIVE_METRES, default=None,
              metavar="M", help="With --follow: stop (exit 0) once every largest std <= M; exit 3 "
              "if the source ends first.")
@click.option("--timeout", type=click.FloatRange(min=0, min_open=True), default=None, metavar="S",
              help="With --follow: stop after S seconds without new data.")
@click.option("--poll", type=click.FloatRange(min=0, min_open=True), default=None, metavar="S",
              help="With --follow: seconds between checks of a file for new data (default 0.1).")
@click.option("--force", type=POSITIVE_NEWTONS, default=None, metavar="N",
              help="Per contact: joint torques commanding N newtons at the estimated point, and "
              "the force error its 95 % position uncertainty implies (JSON 'impact').")
@click.option("--force-direction", type=Vector3(nonzero=True), default=None, metavar="X,Y,Z",
              help="With --force: the force's world direction (default: the contact normal, "
              "where the shape defines one).")
@click.option("--at", "at_s", type=float, default=None, metavar="T",
              help="With --force: the configuration at T s from log start (default: the "
              "window's last sample).")
@click.option("--urdf-out", default=None, metavar="ROBOT.urdf",
              help="Write the robot's URDF plus a fixed frame contact_NAME per contact at its "
              "estimated link point (one LOG).")
@click.option("--dask", "dask_address", default=None, metavar="ADDRESS",
              help="Estimate the logs on this dask.distributed scheduler (tcp://host:8786) "
              "instead of local processes; needs pip install 'lcest[dask]'.")
@click.option("--segments", type=click.Choice(["auto"]), default=None,
              help="auto: find the contact episodes of each log (as lcest segment) and estimate "
                   "each; one result per episode, with its times in 'episode'.")
@click.option("--min-duration", type=click.FloatRange(min=0), default=None, metavar="S",
              help="With --segments: shortest episode in seconds (default 2).")
@read_options
def estimate(logs: tuple[str, ...], geometry: str, contact: str | None, start: float | None,
             end: float | None, sigma: float | None, loss: str, f_scale: float | None,
             require_std: float | None, allow_misfit: bool, joint_noise: float | None,
             as_json: bool, as_jsonl: bool, output: str | None,
             report_dir: str | None, jobs: int, follow: bool, every: int | None, every_s: float | None,
             until_std: float | None, timeout: float | None, poll: float | None,
             force: float | None, force_direction: tuple[float, float, float] | None,
             at_s: float | None, urdf_out: str | None, dask_address: str | None,
             segments: str | None, min_duration: float | None,
             topic: str | None, time_source: str, angle_unit: str | None) -> None:
    """Estimate where each contact of G.yaml touches the world, for each LOG.

    Exits 3 (after writing the report) when a contact is not identifiable from the motion, the
    solver did not converge, the residuals do not fit the joint-noise model (the geometry does
    not fit the log; --allow-misfit keeps exit 0), or a std exceeds --require-std.

    With --follow, LOG is one growing CSV or mcap file (or - for CSV on stdin); the linear
    estimates are updated from running sums and printed as one JSON line per update.
    """
    if segments is None and min_duration is not None:
        raise click.UsageError("--min-duration needs --segments auto")
    if follow or any(v is not None for v in (every, every_s, until_std, timeout, poll)):
        if segments is not None:
            raise click.UsageError("--segments does not work with --follow")
        from lcest.cli.follow import run_follow

        run_follow(
            logs, geometry, follow=follow, contact=contact, every=every, every_s=every_s,
            until_std=until_std, timeout=timeout, poll=poll, sigma=sigma, topic=topic,
            time_source=time_source, angle_unit=angle_unit,
            unsupported={"--start": start, "--end": end, "--f-scale": f_scale,
                         "--loss": None if loss == "linear" else loss,
                         "--require-std": require_std, "--json": as_json, "-o": output,
                         "--allow-misfit": allow_misfit, "--joint-noise": joint_noise,
                         "--jobs": None if jobs == 1 else jobs, "--report": report_dir,
                         "--force": force, "--urdf-out": urdf_out, "--dask": dask_address},
        )
        return

    from lcest.cli.main import QualityGateFailed, short_message

    from lcest.atomic import atomic_open, atomic_outputs, check_output_folder, check_output_path
    from lcest.errors import LcestError
    from lcest.estimate import (
        EstimateOptions,
        estimate_many,
        quality_failures,
    )
    from lcest.geometry import load_geometry
    from lcest.report import (
        dumps,
        estimate_document,
        estimate_record,
        estimate_warnings,
        format_estimates,
    )
    from lcest.results import LogEstimate

    check_window(start, end)
    if as_json and as_jsonl:
        raise click.UsageError("--json and --jsonl are exclusive")
    if output == "-" and (as_json or as_jsonl):
        raise click.UsageError("-o - already writes the JSON report to stdout; drop --json/--jsonl")
    if output is not None and output != "-":
        check_output_path(output, inputs=logs)
    if report_dir is not None:
        check_output_folder(report_dir)
    if force is None and (force_direction is not None or at_s is not None):
        raise click.UsageError("--force-direction and --at need --force N")
    if urdf_out is not None:
        if len(logs) != 1:
            raise click.UsageError("--urdf-out writes the frames of one log; give one LOG")
        check_output_path(urdf_out, inputs=logs)
    if segments is not None and dask_address is not None:
        raise click.UsageError("--segments runs in this process; drop --dask")
    if dask_address is not None and jobs > 1:
        raise click.UsageError("--dask and --jobs are exclusive: the scheduler's workers run "
                               "the logs")
    geo = load_geometry(geometry)
    if contact is not None:
        geo.contact(contact)  # fail early, listing the contacts
    impact = None
    if force is not None:
        from lcest.estimate import selected_contacts
        from lcest.impact import ImpactRequest, direction_required

        needs = [c.name for c in selected_contacts(geo, contact) if direction_required(c)]
        if needs and force_direction is None:
            raise click.UsageError(
                f"--force: contact(s) {', '.join(needs)} define no contact normal; give "
                "--force-direction x,y,z"
            )
        impact = ImpactRequest(force, force_direction, at_s)
    options = EstimateOptions(
        read=make_read_options(topic, time_source, angle_unit, geo, contact),
        contact=contact, start_s=start, end_s=end, sigma=sigma, loss=loss,  # type: ignore[arg-type]
        f_scale=f_scale, joint_noise=joint_noise, impact=impact,
    )
    results: list[LogEstimate] = []
    reasons: list[str] = []
    if segments is not None:
        from lcest.segment import DEFAULT_MIN_DURATION_S, SegmentOptions, episode_estimates

        runs = episode_estimates(logs, geo, SegmentOptions(
            estimate=options,
            min_duration_s=DEFAULT_MIN_DURATION_S if min_duration is None else min_duration))
    else:
        runs = estimate_many(logs, geo, options, jobs=jobs, dask=dask_address)
    # one log: its samples as they are read; several: the logs done
    samples_bar = on_terminal() if len(logs) == 1 else contextlib.nullcontext()
    with samples_bar, progress(runs, len(logs), "logs estimated") as bar:
        for run in bar:
            result = run if run.failure is None else (  # the library's message, the CLI's flags
                replace(run, error=run.failure.render(cli_setting)))
            if result.error is not None:
                if len(logs) == 1:
                    raise LcestError(None, result.error)
                click.echo(short_message(f"lcest: error: {result.error}"), err=True)
                results.append(result)
            else:
                gate = quality_failures([result], require_std, allow_misfit=allow_misfit,
                                        show=cli_setting)
                if segments is not None and result.episode is None:
                    gate.append(f"{result.log}: no contact episode found")
                reasons.extend(gate)
                # The report says why the gate failed, not only stderr (exit 3 keeps the report).
                prefix = f"{result.log}: "
                extra = [f"quality gate: {r.removeprefix(prefix)}" for r in gate]
                results.append(replace(result, warnings=(*result.warnings, *extra)))
            if as_jsonl:
                click.echo(dumps(estimate_record(results[-1]), indent=None))
    document = estimate_document(results, reasons=reasons)
    if as_json:
        click.echo(dumps(document))
    elif not as_jsonl and output != "-":
        click.echo(format_estimates(results))
        for line in estimate_warnings(results):
            click.echo(f"lcest: warning: {line}", err=True)
    urdf_warnings: list[str] = []
    with atomic_outputs():  # -o, --report and --urdf-out appear together or not at all
        if output is not None:
            with atomic_open(output, "w") as handle:
                handle.write(dumps(document) + "\n")
        if report_dir is not None:
            from lcest.reportdir import write_estimate_report

            with on_terminal():
                write_estimate_report(report_dir, results, geo, options, reasons=reasons)
        if urdf_out is not None and results and results[0].error is None:
            from lcest.impact import write_contact_urdf

            urdf_warnings = write_contact_urdf(urdf_out, geo, results[0])
    for warning in urdf_warnings:
        click.echo(f"lcest: warning: {warning}", err=True)
    wrote([output, report_dir, urdf_out])
    failed = sum(1 for r in results if r.error is not None)
    if failed:
        raise LcestError(None, f"{failed} of {len(logs)} logs failed (see above)")
    if reasons:
        raise QualityGateFailed(reasons, where="the warnings above or the JSON quality_gate")
