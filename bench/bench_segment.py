"""`lcest segment`: speed on a 1M-sample log, boundary and point accuracy, false episodes.

(a) speed: a simulated PUMA 560 forearm-edge log of N samples (default 1 000 000, 1 kHz) with
    five episodes (one with a slip), approaches, releases and free motion between them, held in
    memory; times one ``estimate_joint_log`` pass over the whole log (the baseline: reading
    excluded from both) and ``segment_joint_log`` (segmenting plus estimating every episode), in
    the same run.  Target (issue 15): under 20 s; the ratio is reported.
(b) accuracy: ``--logs`` seeded 100 Hz logs of the same layout; per episode (a slip splits one
    into two) the largest boundary error in samples and the largest |error| / std of the point.
    Targets: boundaries within 10 samples, points within 3 std.
    The same logs with the ruler geometry, with and without its prior: episodes, how many are
    not confirmed, stretches set aside, and the share of contact samples inside an episode.
(c) false episodes: ``--free`` seeded logs of pure free motion (random waypoints of joints 1-5,
    smoothstep legs of 2 s) with the true geometry (taken as exact, so the misfit test decides,
    `lcest.segment.misfit_decides`); the share of logs in which an episode is found, in which a
    *confirmed* one is (`lcest.segment.Episode.confirmed`), and in which a contact-like stretch
    was set aside as not an episode (`Segmentation.rejected`), with 95 % Wilson intervals.
    Target: episodes in < 1 %.

    python bench/bench_segment.py                       # all three, 1M samples, 20 + 100 logs
    python bench/bench_segment.py --samples 200000 --logs 5 --free 20
    python bench/bench_segment.py --samples 0 --logs 0 --free 2000   # the rate's uncertainty
"""

from __future__ import annotations

import argparse
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np

from lcest.simulate import load_truth

HERE = Path(__file__).resolve().parent
GEOMETRY = HERE.parent / "sample_logs" / "puma_true.yaml"

#: Start configurations of the bundled sample sessions (the motions that made sample_logs/).
STARTS = [dict(session.motion.start)
          for session in load_truth(HERE.parent / "sample_logs" / "puma_truth.yaml").sessions]


def long_truth(rate_hz: float, contact_s: float, free_s: float, approach_s: float = 0.5,
               cycles: float = 2.0) -> dict[str, Any]:
    """Five forearm-edge episodes of ``contact_s`` seconds, ``free_s`` apart; the first slips
    2 cm upwards half way."""
    episodes = []
    start = 1.0
    for k, configuration in enumerate(STARTS):
        episode: dict[str, Any] = {
            "start": start, "end": start + contact_s,
            "environment": {"touch": {"along": 0.25}},
            "motion": {"start": configuration, "sweep": {"joint2": [-0.15, 0.15]},
                       "solve": ["joint3"], "cycles": cycles},
        }
        if k == 0:
            episode["slip"] = {"at": start + contact_s / 2, "shift": [0.0, 0.0, 0.02]}
        episodes.append(episode)
        start += contact_s + 2 * approach_s + free_s
    return {"lcest": 1, "rate_hz": rate_hz, "sessions": [
        {"name": "long", "contact": "forearm_edge", "approach": approach_s, "episodes": episodes}]}


def simulate_long(truth: dict[str, Any], seed: int) -> tuple[Any, Any, Any]:
    from lcest.geometry import load_geometry
    from lcest.jointlog import JointLog, LogSource
    from lcest.simulate import SimulationOptions, simulate, truth_from_dict

    geometry = load_geometry(GEOMETRY)
    sim = simulate(geometry, truth_from_dict(truth), SimulationOptions(noise_deg=0.02, seed=seed))
    joint_log = JointLog(sim.stamps_ns, sim.joint_names, sim.position, None, None,
                         LogSource(path="long", format="simulated"))
    return geometry, sim, joint_log


def true_pieces(sim: Any) -> list[tuple[int, int, np.ndarray]]:
    """(start, stop, point) of every stationary contact of a simulated long log."""
    pieces = []
    for episode in sim.episodes:
        cuts = [episode.start_index, *([episode.slip_index] if episode.slip_index else []),
                episode.stop_index]
        for k in range(len(cuts) - 1):
            pieces.append((cuts[k], cuts[k + 1], episode.environments[k].point))
    return pieces


def speed(samples: int, repeats: int = 2) -> dict[str, float]:
    from lcest.estimate import estimate_joint_log
    from lcest.segment import segment_joint_log

    rate = 1000.0
    free_s = 4.0
    contact_s = (samples / rate - 1.0 - 5 * (1.0 + free_s)) / 5
    geometry, sim, joint_log = simulate_long(long_truth(rate, contact_s, free_s, cycles=4), 0)
    # warm-up on a slice (lazy imports), then the best of `repeats` alternating runs of each:
    # the machine is shared, and the minimum is the least disturbed measurement
    head = joint_log.take(np.arange(20_000))
    estimate_joint_log(head, geometry)
    segment_joint_log(head, geometry)
    estimate_s = segment_s = float("inf")
    for _ in range(repeats):
        begin = time.perf_counter()
        estimate_joint_log(joint_log, geometry)
        estimate_s = min(estimate_s, time.perf_counter() - begin)
        begin = time.perf_counter()
        result = segment_joint_log(joint_log, geometry)[0]
        segment_s = min(segment_s, time.perf_counter() - begin)
    worst = max(max(abs(a - e.start_index), abs(b - e.stop_index)) for (a, b, _), e in
                zip(true_pieces(sim), result.episodes, strict=False))
    print(f"speed: {len(joint_log)} samples at {rate:g} Hz, {len(result.episodes)} episodes "
          f"found ({len(true_pieces(sim))} true, worst boundary error {worst} samples)")
    print(f"  estimate (one pass) {estimate_s:6.2f} s   (best of {repeats})")
    print(f"  segment             {segment_s:6.2f} s   ratio {segment_s / estimate_s:.2f}")
    return {"estimate_s": estimate_s, "segment_s": segment_s}


def accuracy(logs: int) -> None:
    from lcest.segment import segment_joint_log

    boundary, z_worst, missed, unconfirmed, rejected = [], [], 0, 0, 0
    for seed in range(logs):
        geometry, sim, joint_log = simulate_long(long_truth(100.0, 6.0, 2.0), 1000 + seed)
        segmentation = segment_joint_log(joint_log, geometry)[0]
        found = segmentation.episodes
        rejected += len(segmentation.rejected)
        truth = true_pieces(sim)
        if len(found) != len(truth):
            missed += 1
            continue
        for (a, b, point), episode in zip(truth, found, strict=True):
            contact = episode.estimate.contacts[0]
            boundary.append(max(abs(a - episode.start_index), abs(b - episode.stop_index)))
            unconfirmed += episode.confirmed is False
            z_worst.append(float(np.max(np.abs(contact.position - point) / contact.std)))
    z = np.array(z_worst)
    print(f"accuracy: {logs} logs, {len(boundary)} episodes; {missed} logs with a wrong count")
    print(f"  boundary error (samples): median {np.median(boundary):.0f}, max {max(boundary)}")
    print(f"  point |error|/std, worst axis: median {np.median(z):.2f}, max {z.max():.2f}, "
          f"over 3: {np.mean(z > 3):.1%} of episodes (3 axes each: ~0.8 % expected)")
    print(f"  not confirmed (residuals fail the misfit test): {unconfirmed} of {len(boundary)} "
          f"kept, {rejected} set aside as not an episode (the test's false-alarm rate: 0.1 %)")


def ruler(logs: int) -> None:
    """The accuracy logs segmented with the ruler geometry (`sample_logs/puma_ruler.yaml`, whose
    prior keeps contact-like stretches as unconfirmed episodes) and with the same shape without
    its prior (taken as exact: the misfit test decides)."""
    from dataclasses import replace

    from lcest.geometry import load_geometry
    from lcest.segment import segment_joint_log

    measured = load_geometry(HERE.parent / "sample_logs" / "puma_ruler.yaml")
    exact = replace(measured, contacts=tuple(replace(c, prior=None) for c in measured.contacts))
    counts = {"measured": [0, 0, 0], "exact": [0, 0, 0]}  # episodes, unconfirmed, set aside
    covered = {"measured": 0, "exact": 0}
    in_contact = 0
    for seed in range(logs):
        _, sim, joint_log = simulate_long(long_truth(100.0, 6.0, 2.0), 1000 + seed)
        truth = np.zeros(len(joint_log), dtype=bool)
        for a, b, _ in true_pieces(sim):
            truth[a:b] = True
        in_contact += int(truth.sum())
        for label, geometry in (("measured", measured), ("exact", exact)):
            segmentation = segment_joint_log(joint_log, geometry)[0]
            counts[label][0] += len(segmentation.episodes)
            counts[label][1] += sum(e.confirmed is False for e in segmentation.episodes)
            counts[label][2] += len(segmentation.rejected)
            found = np.zeros(len(joint_log), dtype=bool)
            for episode in segmentation.episodes:
                found[episode.start_index:episode.stop_index] = True
            covered[label] += int((found & truth).sum())
    print(f"ruler geometry: {logs} logs, {in_contact} samples in contact")
    for label, words in (("measured", "with its prior"), ("exact", "without its prior")):
        episodes, unconfirmed, aside = counts[label]
        print(f"  {words}: {episodes} episodes ({unconfirmed} not confirmed), {aside} "
              f"stretches set aside; contact samples inside an episode: "
              f"{covered[label] / in_contact:.1%}")


def free_motion_rate(logs: int) -> None:
    from lcest.geometry import load_geometry
    from lcest.segment import segment_joint_log
    from lcest.simulate import free_motion

    geometry = load_geometry(GEOMETRY)
    found, confirmed, contact_like, statistics = [], [], [], []
    for seed in range(logs):
        joint_log = free_motion(geometry, random_waypoints(seed), 200, seed=seed)
        segmentation = segment_joint_log(joint_log, geometry)[0]
        episodes = segmentation.episodes
        if episodes:
            found.append(seed)
        if any(e.confirmed is not False for e in episodes):
            confirmed.append(seed)
        if segmentation.rejected:
            contact_like.append(seed)
            statistics += [r.statistic for r in segmentation.rejected]
    if statistics:
        print(f"free motion: contact-like stretches set aside (misfit test failed): "
              f"{len(statistics)}, z {min(statistics):.1f} - {max(statistics):.1f}, "
              f"median {np.median(statistics):.1f}")
    for what, seeds in (("an episode", found), ("a confirmed episode", confirmed),
                        ("a stretch set aside", contact_like)):
        low, high = wilson(len(seeds), logs)
        print(f"free motion: {what} in {len(seeds)} of {logs} logs ({len(seeds) / logs:.2%}, "
              f"95 % interval {low:.2%} - {high:.2%}); seeds {seeds[:40]}")


def wilson(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion."""
    share = successes / trials
    centre = (share + z * z / (2 * trials)) / (1 + z * z / trials)
    half = z * np.sqrt(share * (1 - share) / trials + z * z / (4 * trials**2)) / (1 + z * z / trials)
    return float(max(centre - half, 0.0)), float(min(centre + half, 1.0))


def random_waypoints(seed: int, count: int = 5) -> list[dict[str, float]]:
    """PUMA configurations for free motion: joints 1-5 uniform over a working range."""
    rng = np.random.default_rng(seed)
    return [{"joint1": rng.uniform(-1, 1), "joint2": rng.uniform(-0.5, 0.7),
             "joint3": rng.uniform(-2.5, -1.2), "joint4": rng.uniform(-1, 1),
             "joint5": rng.uniform(-1, 1)} for _ in range(count)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=1_000_000)
    parser.add_argument("--logs", type=int, default=20)
    parser.add_argument("--free", type=int, default=100)
    args = parser.parse_args()
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=HERE, text=True,
                            capture_output=True, check=False).stdout.strip()
    print(f"commit {commit}")
    if args.samples:
        speed(args.samples)
    if args.logs:
        accuracy(args.logs)
        ruler(args.logs)
    if args.free:
        free_motion_rate(args.free)


if __name__ == "__main__":
    main()
