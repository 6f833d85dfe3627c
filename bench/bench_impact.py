"""The paper's force-control comparison on the bundled PUMA sample sessions.

For each sample log (true geometry ``puma_true.yaml``, true arm-rest points from
``puma_truth.yaml``): ``estimate --force 10`` (default direction: normal to the edge, outward),
then the force error of an open-loop controller that assumes the contact 20 cm along the edge
from the true point (both ways), of one that assumes the true point, and the worst / rms error
the estimate's own 95 % position ellipsoid implies.  Prints a Markdown table.

    python bench/bench_impact.py
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"


def main() -> None:
    import yaml

    from lcest.estimate import EstimateOptions, estimate_log
    from lcest.geometry import load_geometry
    from lcest.impact import ImpactRequest, compare_assumed
    from lcest.report import estimate_document

    geometry = load_geometry(SAMPLES / "puma_true.yaml")
    robot = geometry.require_robot()
    truth = yaml.safe_load((SAMPLES / "puma_truth.yaml").read_text())
    print("| log | +20 cm | -20 cm | assumed = true point | estimate worst (95 %) | estimate rms |")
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
                  for s in (0.2, -0.2, 0.0)]
        own = impact.force_error
        print(f"| {log} | {100 * errors[0]:.1f} % | {100 * errors[1]:.1f} % | "
              f"{100 * errors[2]:.3f} % | {100 * own.worst:.3f} % | {100 * own.rms:.3f} % |")


if __name__ == "__main__":
    main()
