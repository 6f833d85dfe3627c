"""The paper's force-control comparison on the bundled PUMA sample sessions.

For each sample log (true geometry ``puma_true.yaml``, true arm-rest points from
``puma_truth.yaml``): ``estimate --force 10`` (default direction: normal to the edge, outward),
then the force error of an open-loop controller that assumes the contact 20 cm along the edge
from the true point (both ways), the error the estimate really makes (commanded at the estimated
point, contact at the true one), and the worst / rms error the estimate's own 95 % position
ellipsoid implies.  Prints a Markdown table.

With ``--runs N`` also a Monte Carlo of the ``ref`` session: N seeded simulations (1200
samples, 0.02 deg joint noise), each estimated with ``--force 10``; the force error the
estimate really makes (controller at the estimate, contact at the truth) against the one its
uncertainty predicts: the rms over runs against the mean predicted rms (which is over the
Gaussian truncated to the ellipsoid, so 0.936 of the untruncated rms for this 1-D error),
and how often the real error stays under the predicted worst case.

    python bench/bench_impact.py
    python bench/bench_impact.py --runs 200
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"


def monte_carlo(runs: int) -> None:
    import tempfile

    import numpy as np
    from lcest.formats.writers import write_log

    from lcest.estimate import EstimateOptions, estimate_log
    from lcest.geometry import load_geometry
    from lcest.impact import ImpactRequest, force_error_at
    from lcest.simulate import SimulationOptions, load_truth, simulate

    geometry = load_geometry(SAMPLES / "puma_true.yaml")
    robot = geometry.require_robot()
    spec = geometry.contacts[0]
    truth = load_truth(SAMPLES / "puma_truth.yaml")
    real, predicted_rms, worst = [], [], []
    with tempfile.TemporaryDirectory() as folder:
        for seed in range(1000, 1000 + runs):
            log = simulate(geometry, truth, SimulationOptions(samples=1200, seed=seed),
                           session="ref")
            path = Path(folder) / f"run_{seed}.csv"
            write_log(path, log.stamps_ns, log.joint_names, log.position, format="csv")
            result = estimate_log(path, geometry, EstimateOptions(impact=ImpactRequest(10.0)))
            estimate = result.contacts[0]
            impact = estimate.impact
            # the controller commands tau at the estimated point; the contact is at the truth
            real.append(force_error_at(spec, robot, estimate, log.environment.point))
            predicted_rms.append(impact.force_error.rms)
            worst.append(impact.force_error.worst)
    real_a, rms_a, worst_a = (np.array(v) for v in (real, predicted_rms, worst))
    print(f"\nMonte Carlo, ref session, {runs} runs:")
    print(f"  rms of the real force error over runs: {100 * np.sqrt(np.mean(real_a**2)):.4f} %")
    print(f"  mean predicted rms (truncated at 95 %): {100 * rms_a.mean():.4f} %")
    print(f"  real error <= predicted worst: {np.mean(real_a <= worst_a):.3f} of runs")


def main() -> None:
    import argparse

    import yaml

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=0)
    runs = parser.parse_args().runs

    from lcest.estimate import EstimateOptions, estimate_log
    from lcest.geometry import load_geometry
    from lcest.impact import ImpactRequest, compare_assumed, force_error_at
    from lcest.report import estimate_document

    geometry = load_geometry(SAMPLES / "puma_true.yaml")
    robot = geometry.require_robot()
    truth = yaml.safe_load((SAMPLES / "puma_truth.yaml").read_text())
    print("| log | +20 cm | -20 cm | real error of the estimate | estimate worst (95 %) | "
          "estimate rms |")
    print("|---|---|---|---|---|---|")
    for session in truth["sessions"]:
        point = np.array(session["environment"]["point"])
        log = session["logs"][0]
        result = estimate_log(SAMPLES / log, geometry, EstimateOptions(impact=ImpactRequest(10.0)))
        impact = result.contacts[0].impact
        document = estimate_document([result])
        q = robot.q_from_joint_values(impact.joint_values[None, :])
        edge = robot.frame_poses("link3", q)[0][0] @ geometry.contacts[0].shape.direction
        errors = [compare_assumed(geometry, document, point + s * edge, source=log).force_error
                  for s in (0.2, -0.2)]
        errors.append(force_error_at(geometry.contacts[0], robot, result.contacts[0], point))
        own = impact.force_error
        print(f"| {log} | {100 * errors[0]:.1f} % | {100 * errors[1]:.1f} % | "
              f"{100 * errors[2]:.3f} % | {100 * own.worst:.3f} % | {100 * own.rms:.3f} % |")
    if runs:
        monte_carlo(runs)


if __name__ == "__main__":
    main()
