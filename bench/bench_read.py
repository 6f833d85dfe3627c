"""Read throughput: lcest's bulk JointState path against rosbags ``AnyReader`` + ``deserialize``.

Generates (once, cached under ``bench/out/``) a JointState log of N messages (default 1 000 000;
6 joints with position, velocity and effort) as a ROS 2 bag with mcap storage, one with sqlite3
storage and, when lcest can read bare mcap, a bare ``.mcap`` file.  Then, for each log, times in
the same run:

(a) baseline: rosbags ``AnyReader``, ``reader.deserialize`` per message, positions collected into
    one (n, 6) numpy array;
(b) ``lcest.formats.read_log`` (bulk decode + normalisation into a `JointLog`).

Each measurement runs in its own fresh interpreter, so that its peak resident memory
(``resource.getrusage(RUSAGE_SELF).ru_maxrss``) belongs to that read alone; the two methods
alternate and the best of ``--repeat`` runs of each is reported.  Prints messages/s by wall time
and by CPU time (the process's own, less sensitive to other load on a shared machine), the
ratios, and the peak RSS.

    python bench/bench_read.py                 # 1M messages
    python bench/bench_read.py --messages 100000 --repeat 3
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
JOINTS = tuple(f"joint_{i}" for i in range(6))
TOPIC = "/joint_states"
RATE_HZ = 1000.0


def _generate(out: Path, n: int) -> dict[str, Path]:
    """The benchmark logs (written on first use, reused afterwards)."""
    from lcest.formats.writers import write_log

    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(20070410)
    logs = {
        "ros2-mcap": out / f"joint_states_{n}_ros2_mcap",
        "ros2-sqlite3": out / f"joint_states_{n}_ros2_sqlite3",
        "mcap": out / f"joint_states_{n}.mcap",
    }
    stamps = (1_700_000_000 * 10**9 + np.arange(n, dtype=np.int64) * int(1e9 / RATE_HZ))
    for kind, path in logs.items():
        if path.exists():
            continue
        print(f"writing {path} ...", file=sys.stderr, flush=True)
        t = np.arange(n) / RATE_HZ
        position = np.sin(t[:, None] * (1 + np.arange(6))[None, :]) + rng.normal(0, 1e-3, (n, 6))
        velocity = np.cos(t[:, None] * (1 + np.arange(6))[None, :])
        effort = rng.normal(0, 1, (n, 6))
        if kind == "mcap":
            write_log(path, stamps, JOINTS, position, velocity, effort, format="mcap",
                      topic=TOPIC)
        else:
            storage = "mcap" if kind == "ros2-mcap" else "sqlite3"
            write_log(path, stamps, JOINTS, position, velocity, effort, format="ros2",
                      topic=TOPIC, ros2_storage=storage)
    return logs


def _baseline(path: Path) -> int:
    """rosbags AnyReader + deserialize per message; positions into one numpy array."""
    from rosbags.highlevel import AnyReader

    positions = []
    with AnyReader([path]) as reader:
        connections = [c for c in reader.connections if c.msgtype == "sensor_msgs/msg/JointState"]
        for connection, _, rawdata in reader.messages(connections=connections):
            message: Any = reader.deserialize(rawdata, connection.msgtype)
            positions.append(message.position)
    array = np.array(positions, dtype=np.float64)
    return int(array.shape[0])


def _lcest(path: Path) -> int:
    from lcest.formats import read_log

    return len(read_log(path))


def _run_one(method: str, path: Path) -> None:
    """Child process: one timed read, printed as JSON."""
    import lcest.formats  # noqa: F401 -- import cost is not part of the read
    import rosbags.highlevel  # noqa: F401

    start, start_cpu = time.perf_counter(), time.process_time()
    count = _baseline(path) if method == "baseline" else _lcest(path)
    seconds, cpu = time.perf_counter() - start, time.process_time() - start_cpu
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(json.dumps({"count": count, "seconds": seconds, "cpu_seconds": cpu,
                      "peak_rss_mib": peak_kib / 1024}))


def _measure_pair(path: Path, repeat: int) -> dict[str, dict[str, float]]:
    """Best run of each method; the two alternate, so both see the same machine load."""
    best: dict[str, dict[str, float]] = {}
    for _ in range(repeat):
        for method in ("baseline", "lcest"):
            done = subprocess.run(
                [sys.executable, __file__, "--run-one", method, str(path)],
                check=True, capture_output=True, text=True,
            )
            result = json.loads(done.stdout.strip().splitlines()[-1])
            if method not in best or result["seconds"] < best[method]["seconds"]:
                best[method] = result
    return best


def _bare_mcap_supported() -> bool:
    try:
        from lcest.formats import mcap  # noqa: F401
    except ImportError:
        return False
    return True


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--messages", type=int, default=1_000_000)
    parser.add_argument("--repeat", type=int, default=1, help="best of this many runs")
    parser.add_argument("--out", type=Path, default=HERE / "out")
    parser.add_argument("--run-one", nargs=2, metavar=("METHOD", "PATH"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.run_one:
        _run_one(args.run_one[0], Path(args.run_one[1]))
        return
    logs = _generate(args.out, args.messages)
    print(f"# {platform.node()} {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cpus, Python {platform.python_version()}, "
          f"{time.strftime('%Y-%m-%d')}, {args.messages} messages, best of {args.repeat}")
    print(f"{'log':14} {'method':18} {'msgs/s wall':>12} {'wall s':>7} {'msgs/s CPU':>11} "
          f"{'CPU s':>6} {'peak RSS MiB':>12} {'ratio wall/CPU':>15}")
    for kind, path in logs.items():
        if kind == "mcap" and not _bare_mcap_supported():
            continue
        best = _measure_pair(path, args.repeat)
        for method, label in (("baseline", "rosbags AnyReader"), ("lcest", "lcest read_log")):
            result = best[method]
            if result["count"] != args.messages:
                raise SystemExit(f"{label} read {result['count']} of {args.messages} from {path}")
            ratio = ""
            if method == "lcest":
                base = best["baseline"]
                ratio = (f"{base['seconds'] / result['seconds']:.1f}x / "
                         f"{base['cpu_seconds'] / result['cpu_seconds']:.1f}x")
            print(f"{kind:14} {label:18} {result['count'] / result['seconds']:12,.0f} "
                  f"{result['seconds']:7.2f} {result['count'] / result['cpu_seconds']:11,.0f} "
                  f"{result['cpu_seconds']:6.2f} {result['peak_rss_mib']:12.0f} {ratio:>15}",
                  flush=True)


if __name__ == "__main__":
    main()
