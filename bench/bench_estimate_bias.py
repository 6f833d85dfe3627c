"""Monte Carlo of estimate's errors-in-variables bias: error / reported std per world axis.

For each bundled PUMA sample session (forearm edge against an arm-rest point, like the sample
logs) the clean contact motion of N samples is simulated once (`lcest.simulate`, noise 0); each
run then adds seeded joint noise (``--noise-deg``, default 0.02 deg, as `simulate` does) and
estimates the contact through `lcest.estimate.estimate_joint_log` (the streamed running sums,
with the errors-in-variables correction unless ``--raw``).  Prints, per session and N, the mean
and spread of the z-scores ``(estimate - truth) / std`` per axis, the mean estimated bias in std
and the std inflation.  A z-score mean of ~0 with spread ~1 means the printed std is honest.

    OPENBLAS_NUM_THREADS=1 python bench/bench_estimate_bias.py --samples 10000 100000 1000000
    OPENBLAS_NUM_THREADS=1 python bench/bench_estimate_bias.py --raw --runs 20
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np


def _clean(session: str, samples: int):  # type: ignore[no-untyped-def]
    from lcest.demo import samples_dir
    from lcest.geometry import load_geometry
    from lcest.simulate import SimulationOptions, load_truth, simulate

    geometry = load_geometry(samples_dir() / "puma_true.yaml")
    truth = load_truth(samples_dir() / "puma_truth.yaml")
    sim = simulate(geometry, truth, SimulationOptions(samples=samples, noise_deg=0.0, seed=0),
                   session=session)
    return geometry, sim


def run(session: str, samples: int, runs: int, noise_deg: float, raw: bool, seed: int) -> dict:
    from lcest.estimate import EstimateOptions, estimate_joint_log
    from lcest.jointlog import JointLog, LogSource

    geometry, sim = _clean(session, samples)
    truth = np.asarray(sim.environment.point, dtype=np.float64)
    z = np.empty((runs, 3))
    bias_z = np.zeros((runs, 3))
    inflation = np.ones((runs, 3))
    rng = np.random.default_rng(seed)
    options = EstimateOptions(correct_bias=not raw)
    for k in range(runs):
        noisy = sim.clean_position + rng.normal(size=sim.clean_position.shape) * math.radians(noise_deg)
        joint_log = JointLog(stamps_ns=sim.stamps_ns, joint_names=sim.joint_names, position=noisy,
                             velocity=None, effort=None, source=LogSource(path=f"mc{k}", format="csv"))
        contact = estimate_joint_log(joint_log, geometry, options).contacts[0]
        assert contact.position is not None
        z[k] = (contact.position - truth) / contact.std
        if contact.bias is not None and contact.bias_std is not None:
            raw_std = np.sqrt(contact.std**2 - contact.bias_std**2)
            bias_z[k] = contact.bias / raw_std
            inflation[k] = contact.std / raw_std
    return {
        "session": session, "samples": samples, "runs": runs, "noise_deg": noise_deg,
        "corrected": not raw,
        "z_mean": z.mean(axis=0).round(3).tolist(),
        "z_mean_se": (z.std(axis=0, ddof=1) / math.sqrt(runs)).round(3).tolist(),
        "z_std": z.std(axis=0, ddof=1).round(3).tolist(),
        "bias_over_std": bias_z.mean(axis=0).round(3).tolist(),
        "std_inflation": inflation.mean(axis=0).round(4).tolist(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, nargs="+", default=[10_000, 100_000, 1_000_000])
    parser.add_argument("--sessions", nargs="+", default=["ref", "b", "c", "d", "e"])
    parser.add_argument("--runs", type=int, default=40)
    parser.add_argument("--noise-deg", type=float, default=0.02)
    parser.add_argument("--raw", action="store_true", help="no errors-in-variables correction")
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args()
    for samples in args.samples:
        for session in args.sessions:
            start = time.perf_counter()
            row = run(session, samples, args.runs, args.noise_deg, args.raw, args.seed)
            row["seconds"] = round(time.perf_counter() - start, 1)
            print(json.dumps(row), flush=True)
    sys.stdout.flush()


if __name__ == "__main__":
    main()
