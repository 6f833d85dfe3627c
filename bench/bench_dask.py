"""Many logs: ``lcest estimate --jobs 2`` against ``--dask`` on a local 2-worker cluster.

Simulates (once, cached under ``bench/out/dask/``) N logs (default 200) of the sample PUMA
forearm-edge session ``ref`` (1200 samples each, 0.02 deg joint noise, seeds 0..N-1, CSV), then
runs, each in a fresh ``lcest`` process and in this order, repeated ``--repeat`` times:

(a) ``lcest estimate LOGS -g puma_true.yaml --jobs 2 --jsonl``;
(b) ``lcest estimate LOGS -g puma_true.yaml --dask ADDRESS --jsonl`` against a
    ``distributed.LocalCluster`` of 2 worker processes (1 thread each) started once beforehand
    and kept warm, as a user's cluster would be;
(c) ``lcest estimate LOG`` of one log (``--jobs 1``), for the fixed cost of a run.

Prints the wall time of each, throughput (logs/s) and the per-log overhead of (a) and (b)
over one log estimated in-process (timed here, warm), i.e. ``(wall - one_run) / N - per_log``,
and checks that (a) and (b) print identical results.

    python bench/bench_dask.py              # 200 logs
    python bench/bench_dask.py --logs 50 --repeat 1
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
SAMPLES = HERE.parent / "sample_logs"
GEOMETRY = SAMPLES / "puma_true.yaml"


def make_logs(count: int, folder: Path) -> list[Path]:
    """``count`` simulated sample sessions (cached: existing files are reused)."""
    from lcest.formats.writers import write_log

    from lcest.geometry import load_geometry
    from lcest.simulate import SimulationOptions, load_truth, simulate

    folder.mkdir(parents=True, exist_ok=True)
    geometry = load_geometry(GEOMETRY)
    truth = load_truth(SAMPLES / "puma_truth.yaml")
    paths = []
    for seed in range(count):
        path = folder / f"ref_{seed:04d}.csv"
        if not path.exists():
            log = simulate(geometry, truth, SimulationOptions(samples=1200, seed=seed),
                           session="ref")
            write_log(path, log.stamps_ns, log.joint_names, log.position, format="csv")
        paths.append(path)
    return paths


def run(args: list[str]) -> tuple[float, str]:
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "lcest.cli.main", "-q", *args],
                          capture_output=True, text=True, check=False)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"lcest {' '.join(args[:3])}... exited {done.returncode}: {done.stderr}")
    return wall, done.stdout


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--logs", type=int, default=200)
    parser.add_argument("--repeat", type=int, default=2)
    options = parser.parse_args()

    from distributed import LocalCluster

    from lcest.estimate import estimate_log
    from lcest.geometry import load_geometry

    logs = make_logs(options.logs, HERE / "out" / "dask")
    geometry = load_geometry(GEOMETRY)
    estimate_log(logs[0], geometry)  # warm
    start = time.perf_counter()
    for path in logs[:20]:
        estimate_log(path, geometry)
    per_log = (time.perf_counter() - start) / min(20, len(logs))
    names = [str(p) for p in logs]
    common = ["estimate", *names, "-g", str(GEOMETRY), "--jsonl"]
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        address = cluster.scheduler_address
        run(["estimate", names[0], "-g", str(GEOMETRY), "--dask", address])  # warm the workers
        jobs_walls, dask_walls, one_walls = [], [], []
        for _ in range(options.repeat):
            wall, by_jobs = run([*common, "--jobs", "2"])
            jobs_walls.append(wall)
            wall, by_dask = run([*common, "--dask", address])
            dask_walls.append(wall)
            one_walls.append(run(["estimate", names[0], "-g", str(GEOMETRY)])[0])
            if by_jobs != by_dask:
                raise SystemExit("--jobs 2 and --dask printed different results")
    n = len(logs)
    one = min(one_walls)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
          f"{n} logs of 1200 samples; best of {options.repeat}")
    print(f"one log in-process (warm):      {per_log * 1e3:.1f} ms")
    print(f"lcest estimate LOG (one run):   {one:.2f} s")
    for label, walls in (("--jobs 2", jobs_walls), ("--dask (2 workers)", dask_walls)):
        wall = min(walls)
        overhead = (wall - one) / n - per_log / 2  # two workers share the logs
        print(f"{label:<20} {wall:6.2f} s  {n / wall:6.1f} logs/s  per-log overhead "
              f"{overhead * 1e3:+.1f} ms (beyond half a warm in-process log)")
    print("results identical: yes")


if __name__ == "__main__":
    main()
