"""``lcest calibrate``: joint refinement of link geometry and contact points over many logs."""

from __future__ import annotations

import click
from lcest.cli.examples import examples
from lcest.cli.options import POSITIVE_METRES, check_window, make_read_options, read_options
from lcest.cli.progress import on_terminal, wrote

from lcest.losses import LOSSES


@click.command(
    epilog=examples(
        "lcest calibrate puma_ref.csv puma_b.bag puma_d.csv --geometry puma_ruler.yaml "
        "--reference puma_reference.yaml -o calibrated.yaml",
        "lcest calibrate puma_ref.csv puma_d.csv --geometry puma_ruler.yaml -o cal.yaml --json",
    )
)
@click.argument("logs", nargs=-1, required=True, metavar="LOG...")
@click.option("--geometry", "-g", required=True, metavar="NOMINAL.yaml",
              help="Nominal (ruler) geometry file, with priors.")
@click.option("-o", "--output", required=True, metavar="CALIBRATED.yaml",
              help="Calibrated geometry file (a valid --geometry for estimate).")
@click.option("--reference", default=None, metavar="REF.yaml",
              help="Independently measured contact points for some logs.")
@click.option("--report", "report_dir", default=None, metavar="DIR",
              help="Also write a report folder (report.json, report.md, report.html, figures).")
@click.option("--free", default=None, metavar="PARAMS",
              help="Comma-separated shape parameters to refine (point, direction, point.y, "
              "radius, origin, rotation, pose, size, contact.point, all; default: the geometry "
              "file's free: or each shape's default set).")
@click.option("--contact", default=None, metavar="NAME", help="Only this contact.")
@click.option("--loss", type=click.Choice(LOSSES), default="linear",
              show_default=True, help="Robust loss against outlier samples.")
@click.option("--f-scale", type=POSITIVE_METRES, default=None, metavar="M",
              help="Robust loss scale in metres, as for estimate (default: 3 sigma).")
@click.option("--sigma", type=click.FloatRange(min=0, min_open=True), default=None, metavar="M",
              help="Distance noise std in metres (default: the file's, else from residuals).")
@click.option("--start", type=float, default=None, metavar="S", help="Window start (s).")
@click.option("--end", type=float, default=None, metavar="S", help="Window end (s).")
@click.option("--joint-offsets", is_flag=True,
              help="Also calibrate per-joint encoder offsets shared across logs.")
@click.option("--joint-offset-prior", type=click.FloatRange(min=0, min_open=True), default=0.5,
              show_default=True, metavar="DEG", help="Prior std of each joint offset (deg).")
@click.option("--urdf-out", default=None, metavar="FILE.urdf",
              help="With --joint-offsets: write the URDF with corrected joint origins (the "
              "calibrated geometry then uses it).")
@click.option("--no-leave-one-out", is_flag=True, help="Skip the leave-one-log-out check.")
@click.option("--allow-misfit", is_flag=True,
              help="Do not fail the quality gate (exit 3) when logs that stay in the fit do not "
              "fit the joint-noise model; the verdict is still printed.")
@click.option("--json", "as_json", is_flag=True, help="One JSON document on stdout.")
@click.option("--dask", "dask_address", default=None, metavar="ADDRESS",
              help="Run the per-log linear starts and leave-one-out solves on this "
              "dask.distributed scheduler; needs pip install 'lcest[dask]'.")
@read_options
def calibrate(logs: tuple[str, ...], geometry: str, output: str, reference: str | None,
              report_dir: str | None, free: str | None, contact: str | None, loss: str,
              f_scale: float | None, sigma: float | None, start: float | None, end: float | None,
              joint_offsets: bool, joint_offset_prior: float, urdf_out: str | None,
              no_leave_one_out: bool, allow_misfit: bool, as_json: bool, dask_address: str | None,
              topic: str | None, time_source: str, angle_unit: str | None) -> None:
    """Refine the link geometry of NOMINAL.yaml and every LOG's contact point jointly.

    Starts from each log solved with the nominal geometry, then optimises shape parameters and
    contact points together (priors from the geometry file, references from --reference).
    Combinations the motion cannot determine are named, held at their prior, and the report says
    what would resolve them.  Every log's residuals are then tested against the joint-noise model:
    a log that fails (a slip, a different contact) is named and left out of the fit while such
    logs are a minority.  Exits 3 (after writing everything) when the fit did not converge, a
    parameter named in --free could not be determined, or logs that stay in the fit do not fit
    (unless --allow-misfit).
    """
    from lcest.calib.calibrate import CalibrationOptions
    from lcest.calib.report import quality_gate, render_text, result_document
    from lcest.calib.run import calibrate_logs
    from lcest.cli.main import QualityGateFailed

    from lcest.atomic import atomic_outputs, check_output_folder, check_output_path
    from lcest.estimate import EstimateOptions
    from lcest.geometry import load_geometry
    from lcest.report import dumps

    check_window(start, end)
    if urdf_out is not None and not joint_offsets:
        raise click.UsageError("--urdf-out needs --joint-offsets")
    if output == "-" and as_json:
        raise click.UsageError("-o - and --json would both write to stdout; pick one")
    if output != "-":
        check_output_path(output, inputs=logs)
    if urdf_out is not None:
        check_output_path(urdf_out, inputs=logs)
    if report_dir is not None:
        check_output_folder(report_dir)
    free_names = None if free is None else tuple(n.strip() for n in free.split(",") if n.strip())
    if free_names is not None and not free_names:
        raise click.UsageError("--free needs at least one parameter name")
    geo = load_geometry(geometry)
    read = EstimateOptions(
        read=make_read_options(topic, time_source, angle_unit, geo), start_s=start, end_s=end
    )
    options = CalibrationOptions(
        free=free_names,
        loss=loss,  # type: ignore[arg-type]
        f_scale=f_scale,
        sigma=sigma,
        joint_offsets=joint_offsets,
        joint_offset_prior_deg=joint_offset_prior,
        leave_one_out=not no_leave_one_out,
        explicit_free=free_names or (),
        dask=dask_address,
        allow_misfit=allow_misfit,
    )
    # -o, --urdf-out and --report appear together or not at all (Ctrl-C, a failed report)
    with on_terminal(), atomic_outputs() as outputs:
        result = calibrate_logs(
            logs, geo, reference=reference, output=output, options=options, read=read,
            contact=contact, urdf_out=urdf_out,
        )
        reasons = quality_gate(result)
        if report_dir is not None:
            from lcest.calib.reportdir import write_calibration_report

            calibrated_text = (outputs.staged(output).read_text(encoding="utf-8")
                               if output != "-" else None)
            write_calibration_report(report_dir, result, calibrated_yaml=calibrated_text,
                                     output=output, reasons=reasons)
    if as_json:
        click.echo(dumps(result_document(result, output, reasons=reasons)))
    elif output != "-":
        click.echo(render_text(result, output), nl=False)
    wrote([output, urdf_out, report_dir])
    if reasons:
        raise QualityGateFailed(reasons, where="--json or the report")
