"""``lcest simulate``: a synthetic active-sensing log from a geometry file and a truth file."""

from __future__ import annotations

import click
from lcest.cli.examples import examples
from lcest.cli.progress import on_terminal


@click.command(
    epilog=examples(
        "lcest simulate --geometry puma_true.yaml --truth puma_truth.yaml --session ref "
        "-o session.mcap --samples 2000 --noise-deg 0.02 --seed 1",
    )
)
@click.option("--geometry", "-g", required=True, metavar="G.yaml", help="Geometry file.")
@click.option("--truth", "-t", required=True, metavar="TRUTH.yaml",
              help="True shape, environment feature and motion (see lcest.simulate).")
@click.option("-o", "--output", required=True, metavar="LOG",
              help="Output log: .csv, .bag, .mcap, a folder name without suffix (ROS 2 bag), "
              "or - (CSV on stdout).")
@click.option("--format", "log_format", type=click.Choice(["csv", "bag", "ros2", "mcap"]),
              default=None, help="Log format (default: from the output suffix).")
@click.option("--samples", type=click.IntRange(min=2), default=1000, show_default=True,
              help="Samples in contact (the approach phase adds more).")
@click.option("--noise-deg", type=click.FloatRange(min=0), default=0.02, show_default=True,
              help="Joint noise std: degrees for revolute joints, millimetres for prismatic.")
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed.")
@click.option("--session", default=None, metavar="NAME", help="Session of the truth file.")
@click.option("--contact", default=None, metavar="NAME",
              help="Simulate the session of this contact.")
@click.option("--approach", type=click.FloatRange(min=0), default=0.0, show_default=True,
              metavar="S", help="Seconds of approach (not in contact) before the contact phase.")
@click.option("--outliers", type=click.FloatRange(min=0, max=1, max_open=True), default=0.0,
              show_default=True, metavar="FRACTION",
              help="Fraction of contact samples with a large joint jump.")
@click.option("--ros2-storage", type=click.Choice(["sqlite3", "mcap"]), default="mcap",
              show_default=True, help="Storage of a ROS 2 bag.")
@click.option("--topic", default="/joint_states", show_default=True, help="JointState topic.")
def simulate(geometry: str, truth: str, output: str, log_format: str | None, samples: int,
             noise_deg: float, seed: int, session: str | None, contact: str | None,
             approach: float, outliers: float, ros2_storage: str, topic: str) -> None:
    """Write a synthetic log of a robot keeping a contact while it sweeps its free joints.

    The contact is solved for every sample (no faking), then joint noise is added.  The truth
    file says the true shape, the true environment point, plane or line, and the motion.
    """
    from pathlib import Path

    from lcest.formats.writers import format_for_path

    from lcest.atomic import check_output_path
    from lcest.errors import OutputError
    from lcest.geometry import load_geometry
    from lcest.simulate import SimulationOptions, load_truth, write_simulated
    from lcest.simulate import simulate as run_simulation

    fmt = format_for_path(output, log_format)
    if log_format is not None and output != "-":
        implied = {".csv": "csv", ".bag": "bag", ".mcap": "mcap", "": "ros2"}.get(
            Path(output).suffix.lower())
        if implied is not None and implied != log_format:
            raise click.UsageError(
                f"-o {output} says {implied} but --format says {log_format}; make them agree "
                "(or drop --format)"
            )
    if output == "-":
        pass  # CSV on stdout; the summary then goes to stderr
    elif fmt == "ros2":
        parent = Path(output).parent
        if not parent.is_dir():
            raise OutputError(output, f"output folder {parent} does not exist; create it first")
        if Path(output).exists():
            raise OutputError(output, "already exists; remove it or choose another bag folder")
    else:
        check_output_path(output, inputs=(geometry, truth))
    geo = load_geometry(geometry)
    if contact is not None:
        geo.contact(contact)  # fail early, listing the contacts there are
    truth_file = load_truth(truth, package_dirs=geo.package_dirs)
    options = SimulationOptions(samples=samples, noise_deg=noise_deg, seed=seed,
                                approach_s=approach, outliers=outliers)
    with on_terminal():
        simulated = run_simulation(geo, truth_file, options, session=session, contact=contact)
        written = write_simulated(simulated, output, format=fmt, topic=topic,
                                  ros2_storage=ros2_storage)
    feature = simulated.environment.to_yaml()
    (kind, value), = feature.items()
    where = "stdout" if output == "-" else written
    episodes = f" in {len(simulated.episodes)} episodes" if simulated.episodes else ""
    click.echo(
        f"{where}: {len(simulated.stamps_ns)} samples ({int(simulated.in_contact.sum())} in "
        f"contact{episodes}, {int(simulated.outlier.sum())} outliers) of session "
        f"{simulated.session}; "
        f"contact {simulated.spec.name} ({simulated.spec.shape.type} on {simulated.spec.link}) "
        f"against {kind} {_fmt(value, kind)}; largest contact error "
        f"{simulated.max_contact_error:.1e} m",
        err=output == "-",
    )
    rate = truth_file.rate_hz
    for episode in simulated.episodes:
        slip = ("" if episode.slip_index is None
                else f", slip at {episode.slip_index / rate:.3f} s")
        click.echo(f"  episode {episode.index}: contact {episode.start_index / rate:.3f} to "
                   f"{episode.stop_index / rate:.3f} s{slip}", err=output == "-")


def _fmt(value: object, key: str) -> str:
    """A truth feature with its units: lengths in m, unit vectors (normal, direction) bare."""
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_fmt(v, k)}" for k, v in value.items()) + "}"
    unit = "" if key in ("normal", "direction") else " m"
    if isinstance(value, list):
        return "[" + ", ".join(f"{float(v):.6f}" for v in value) + "]" + unit
    return f"{float(value):.6f}{unit}"  # type: ignore[arg-type]
