"""``lcest impact``: the force error of an assumed contact point against an estimate."""

from __future__ import annotations

import click
from lcest.cli.examples import examples
from lcest.cli.options import POSITIVE_NEWTONS, Vector3


@click.command(
    epilog=examples(
        "lcest estimate puma_ref.csv -g puma_true.yaml --force 10 -o est.json && "
        "lcest impact -g puma_true.yaml --estimate est.json --assumed 0.86,-0.1955,0.7061",
    )
)
@click.option("--geometry", "-g", required=True, metavar="G.yaml", help="Geometry file.")
@click.option("--estimate", "estimate_path", required=True, metavar="EST.json",
              help="Report of lcest estimate --force N (-o EST.json or --json).")
@click.option("--assumed", required=True, type=Vector3(), metavar="X,Y,Z",
              help="The contact point an open-loop controller assumes (world frame, metres).")
@click.option("--force", type=POSITIVE_NEWTONS, default=None, metavar="N",
              help="Commanded force in newtons (default: the report's --force).")
@click.option("--log", "log_name", default=None, metavar="LOG",
              help="Which log of the report (when it holds several).")
@click.option("--contact", default=None, metavar="NAME", help="Which contact of the report.")
@click.option("--json", "as_json", is_flag=True, help="One JSON document on stdout.")
def impact(geometry: str, estimate_path: str, assumed: tuple[float, float, float],
           force: float | None, log_name: str | None, contact: str | None,
           as_json: bool) -> None:
    """Compare an assumed contact point with an estimate, for open-loop force control.

    The controller commands tau = J(assumed)^T F; the contact at the estimated point receives
    the force that balances tau there.  Prints that force's error beside the error the
    estimate's own 95 % position uncertainty implies (static point contact, gravity compensated,
    no friction torque).
    """
    import json

    import numpy as np

    from lcest.errors import LcestError
    from lcest.geometry import load_geometry
    from lcest.impact import compare_assumed
    from lcest.report import dumps

    geo = load_geometry(geometry)
    try:
        with open(estimate_path, encoding="utf-8") as handle:
            document = json.load(handle)
    except OSError as exc:
        raise LcestError(estimate_path, f"cannot read the estimate report: {exc.strerror}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise LcestError(estimate_path, f"not a JSON estimate report ({exc})") from None
    result = compare_assumed(
        geo, document, np.array(assumed), source=estimate_path, force=force,
        log_name=log_name, contact_name=contact,
    )
    if as_json:
        click.echo(dumps({"lcest": 1, "impact": result.to_json()}))
        return
    click.echo("\n".join(result.lines()))
