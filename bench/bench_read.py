"""Read throughput: lcest's bulk JointState path against rosbags ``AnyReader`` + ``deserialize``.

Generates (once, cached under ``bench/out/``) a JointState log of N messages (default 1 000 000;
6 joints with position, velocity and effort) as a ROS 2 bag with mcap storage, one with sqlite3
storage and, when lcest can read bare mcap, a bare ``.mcap`` file.  Then, for each log, times in
the same run:

(a) baseline: rosbags ``AnyReader``, ``reader.deserialize`` per message, positions collected into
    one (n, 6) numpy array;
(b) ``lcest.formats.read_log`` (bulk decode + normalisation into a `JointLog`).

Each measurement runs in its own fresh interpreter, so that its peak resident memory
(``resource.getrusage(RUSAGE_SELF).ru_maxrss``) belongs to that read alone; the best of
``--repeat`` runs is reported.  Prints messages/s for each, the ratio, and the peak RSS.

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
            message = reader.deserialize(rawdata, connection.msgtype)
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

    start = time.perf_counter()
    count = _baseline(path) if method == "baseline" else _lcest(path)
    seconds = time.perf_counter() - start
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(json.dumps({"count": count, "seconds": seconds, "peak_rss_mib": peak_kib / 1024}))


def _measure(method: str, path: Path, repeat: int) -> dict[str, float]:
    best: dict[str, float] | None = None
    for _ in range(repeat):
        done = subprocess.run(
            [sys.executable, __file__, "--run-one", method, str(path)],
            check=True, capture_output=True, text=True,
        )
        result = json.loads(done.stdout.strip().splitlines()[-1])
        if best is None or result["seconds"] < best["seconds"]:
            best = result
    assert best is not None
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
    print(f"{'log':14} {'method':22} {'msgs/s':>12} {'seconds':>8} {'peak RSS MiB':>13} {'ratio':>6}")
    for kind, path in logs.items():
        if kind == "mcap" and not _bare_mcap_supported():
            continue
        methods = ["rosbags AnyReader", "lcest read_log"]
        base_rate = None
        for label in methods:
            method = "baseline" if label.startswith("rosbags") else "lcest"
            result = _measure(method, path, args.repeat)
            if result["count"] != args.messages:
                raise SystemExit(f"{label} read {result['count']} of {args.messages} from {path}")
            rate = result["count"] / result["seconds"]
            ratio = "" if base_rate is None else f"{rate / base_rate:.1f}x"
            if base_rate is None and method == "baseline":
                base_rate = rate
            print(f"{kind:14} {label:22} {rate:12,.0f} {result['seconds']:8.2f} "
                  f"{result['peak_rss_mib']:13.0f} {ratio:>6}", flush=True)


if __name__ == "__main__":
    main()
