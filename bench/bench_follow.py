"""Benchmark ``lcest estimate --follow -`` on a pipe against a naive streaming baseline.

The log is a real contact session: `lcest.simulate` of the bundled sample's session ``ref`` (the
PUMA 560 forearm edge pressed on the arm rest while joint 2 sweeps, 0.02 deg joint noise), written
as a wide CSV (``time`` and six joints, 17 significant digits) and cached under ``bench/out/``.
The producer is a ``python -c`` process that copies it to its stdout in 64 kB writes, so the
pipe, not the producer, is what the consumer waits on.  The consumers:

* **lcest**: ``lcest estimate --follow - --contact forearm_edge --every 100000`` (linear path:
  edge against an environment point), the real console entry point.
* **naive**: the obvious streaming loop in the same kind of process: ``csv.reader`` over stdin,
  ``float()`` per cell, forward kinematics and `LinearAccumulator.update` per sample, an estimate
  every 100000 samples.  Same libraries, same answer, no batching.

Reported: the std lcest reached and its error against the simulated truth at every update (the
"how long must I log" curve), samples per second of wall time and of the consumer's own CPU time
(``os.wait4``), with the start-up cost (imports, robot model) measured on a 1000-sample run and
taken out for the steady-state figure.  Peak resident memory of the consumer is printed for the
1000-sample and the full run (constant memory: they must match).  The machine's load average is
printed too: on a shared machine wall time includes waiting for a core, CPU time does not.

With ``--baseline PATH`` another ``lcest`` entry point (an older checkout, say) is timed the same
way in the same run, as the row ``baseline``: a before/after figure on the same machine load.

Run: ``python bench/bench_follow.py [--samples 1000000] [--naive-samples 20000] [--baseline PATH]``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

GEOMETRY = """\
lcest: 1
robot: puma560
contacts:
  - name: forearm_edge
    link: link3
    shape: {type: edge, point: [0.06, -0.045, 0.0], direction: [0, 0, 1]}
    environment: point
"""

PRODUCER = (
    "import sys\n"
    "src = open(sys.argv[1], 'rb')\n"
    "out = sys.stdout.buffer\n"
    "while True:\n"
    "    block = src.read(65536)\n"
    "    if not block:\n"
    "        break\n"
    "    out.write(block)\n"
    "out.flush()\n"
)

NAIVE = """\
import csv, sys
import numpy as np
from lcest.geometry import load_geometry
from lcest.linear import LinearAccumulator
geometry = load_geometry(sys.argv[1])
contact = geometry.contact("forearm_edge")
robot = geometry.require_robot()
acc = LinearAccumulator(contact)
reader = csv.reader(sys.stdin)
header = next(reader)
order = [header.index(name) for name in robot.joint_names]
for count, row in enumerate(reader, start=1):
    values = np.array([[float(row[i]) for i in order]])
    rotations, translations = robot.frame_poses(contact.link, robot.q_from_joint_values(values))
    acc.update(rotations, translations)
    if count % 100000 == 0:
        print(acc.estimate().position.tolist(), flush=True)
print(acc.estimate().position.tolist())
"""


OUT = Path(__file__).resolve().parent / "out"


def write_session(path: Path, samples: int, seed: int = 0) -> np.ndarray:
    """The sample session ``ref`` simulated with ``samples`` contact samples; its true point."""
    from importlib import resources

    from lcest.geometry import load_geometry
    from lcest.simulate import SimulationOptions, load_truth, simulate, write_simulated

    samples_dir = Path(str(resources.files("lcest.sample_logs")))
    truth = load_truth(samples_dir / "puma_truth.yaml")
    cached = OUT / f"follow_ref_{samples}_{seed}.csv"
    simulated = simulate(load_geometry(samples_dir / "puma_true.yaml"), truth,
                         SimulationOptions(samples=samples, noise_deg=0.02, seed=seed), session="ref")
    if not cached.exists():
        OUT.mkdir(exist_ok=True)
        write_simulated(simulated, cached)
    path.write_bytes(cached.read_bytes())
    return np.asarray(simulated.environment.point, dtype=np.float64)


def run_pipe(csv_path: Path, consumer: list[str]) -> dict[str, float]:
    """Wall and consumer CPU seconds of ``producer | consumer``; the consumer's last line."""
    producer = subprocess.Popen(
        [sys.executable, "-c", PRODUCER, str(csv_path)], stdout=subprocess.PIPE
    )
    begin = time.perf_counter()
    process = subprocess.Popen(consumer, stdin=producer.stdout, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE)
    assert producer.stdout is not None
    producer.stdout.close()  # the consumer holds the read end now
    assert process.stdout is not None and process.stderr is not None
    peak_kb = [0]
    watcher = threading.Thread(target=_watch_peak, args=(process.pid, peak_kb), daemon=True)
    watcher.start()
    out = process.stdout.read()
    err = process.stderr.read()
    _, status, usage = os.wait4(process.pid, 0)
    wall = time.perf_counter() - begin
    process.returncode = os.waitstatus_to_exitcode(status)
    producer.wait()
    if process.returncode not in (0, 3):  # 3: a short run need not be identifiable
        raise SystemExit(f"consumer failed ({process.returncode}): {err.decode()[-2000:]}")
    lines = out.decode().strip().splitlines()
    watcher.join()
    return {"wall_s": wall, "cpu_s": usage.ru_utime + usage.ru_stime,
            "max_rss_mb": peak_kb[0] / 1024, "last": lines[-1], "lines": lines}  # type: ignore[dict-item]


def _watch_peak(pid: int, peak_kb: list[int]) -> None:
    """Poll the kernel's peak resident size (VmHWM) of ``pid`` until it exits.

    ``ru_maxrss`` from ``wait4`` is no good here: a forked child starts with its parent's peak.
    """
    status = Path(f"/proc/{pid}/status")
    while True:
        try:
            text = status.read_text()
        except (FileNotFoundError, ProcessLookupError):
            return
        for line in text.splitlines():
            if line.startswith("VmHWM:"):
                peak_kb[0] = max(peak_kb[0], int(line.split()[1]))
        if "State:\tZ" in text:
            return
        time.sleep(0.02)


def measure(name: str, consumer: list[str], folder: Path, samples: int) -> dict[str, float]:
    small = folder / f"{name}_small.csv"
    big = folder / f"{name}_{samples}.csv"
    write_session(small, 1000)
    write_session(big, samples)
    startup = run_pipe(small, consumer)
    full = run_pipe(big, consumer)
    steady_wall = max(full["wall_s"] - startup["wall_s"], 1e-9)
    steady_cpu = max(full["cpu_s"] - startup["cpu_s"], 1e-9)
    return {
        "samples": samples,
        "wall_s": full["wall_s"],
        "cpu_s": full["cpu_s"],
        "startup_wall_s": startup["wall_s"],
        "startup_cpu_s": startup["cpu_s"],
        # Constant memory: the peak resident size must not grow with the number of samples.
        "max_rss_mb_1000_samples": startup["max_rss_mb"],
        "max_rss_mb": full["max_rss_mb"],
        "samples_per_s_wall": samples / full["wall_s"],
        "samples_per_s_steady_wall": (samples - 1000) / steady_wall,
        "samples_per_s_steady_cpu": (samples - 1000) / steady_cpu,
        "last_line": full["last"],  # type: ignore[dict-item]
        "lines": full["lines"],  # type: ignore[dict-item]
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--samples", type=int, default=1_000_000)
    parser.add_argument("--naive-samples", type=int, default=20_000)
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    parser.add_argument("--baseline", type=Path, default=None,
                        help="another lcest entry point to time the same way (row 'baseline')")
    args = parser.parse_args()
    lcest = Path(sys.executable).with_name("lcest")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        geometry = folder / "geometry.yaml"
        geometry.write_text(GEOMETRY)
        load_before = os.getloadavg()
        ours = measure("lcest", [str(lcest), "estimate", "--follow", "-", "-g", str(geometry),
                                 "--contact", "forearm_edge", "--every", "100000"],
                       folder, args.samples)
        naive = measure("naive", [sys.executable, "-c", NAIVE, str(geometry)], folder,
                        args.naive_samples)
        rows = [("lcest", ours), ("naive", naive)]
        if args.baseline is not None:
            rows.append(("baseline", measure(
                "baseline", [str(args.baseline), "estimate", "--follow", "-", "-g", str(geometry),
                             "--contact", "forearm_edge", "--every", "100000"],
                folder, args.samples)))
        truth = write_session(folder / "truth.csv", 1000)
        load_after = os.getloadavg()
    final = json.loads(ours["last_line"])  # type: ignore[arg-type]
    position = np.array(final["contacts"][0]["position"])
    figures = {**dict(rows),
               "load_average_1min": [load_before[0], load_after[0]], "cpus": os.cpu_count()}
    print(f"{'consumer':8} {'samples':>9} {'wall s':>8} {'cpu s':>7} {'startup s':>9} "
          f"{'samples/s wall':>15} {'steady wall':>12} {'steady cpu':>11} {'peak MB':>13}")
    for name, row in rows:
        print(f"{name:8} {row['samples']:9d} {row['wall_s']:8.2f} {row['cpu_s']:7.2f} "
              f"{row['startup_wall_s']:9.2f} {row['samples_per_s_wall']:15,.0f} "
              f"{row['samples_per_s_steady_wall']:12,.0f} {row['samples_per_s_steady_cpu']:11,.0f} "
              f"{row['max_rss_mb_1000_samples']:6.0f}/{row['max_rss_mb']:6.0f}")
    speedup = ours["samples_per_s_steady_cpu"] / naive["samples_per_s_steady_cpu"]
    print(f"speed-up (steady cpu): {speedup:.0f}x;"
          f" load average {load_before[0]:.1f} -> {load_after[0]:.1f} on {os.cpu_count()} cpus;"
          f" final position {np.array2string(position, precision=5)} m after {final['samples']} samples")
    print("the std reached over time (lcest's updates; error against the simulated truth):")
    print(f"{'samples':>9} {'largest std mm':>15} {'error mm':>9} {'error / std':>12}")
    for line in ours["lines"]:  # type: ignore[union-attr]
        update = json.loads(line)
        contact = update["contacts"][0]
        if contact.get("position") is None or contact.get("std") is None:
            continue
        error = np.abs(np.array(contact["position"]) - truth)
        std = np.array(contact["std"], dtype=float)
        print(f"{update['samples']:9d} {1e3 * std.max():15.4f} {1e3 * np.linalg.norm(error):9.4f} "
              f"{np.max(error / std):12.2f}")
    naive_position = np.array(json.loads(naive["last_line"]))  # type: ignore[arg-type]
    print(f"naive final error {1e3 * np.linalg.norm(naive_position - truth):.4f} mm after "
          f"{naive['samples']} samples (no errors-in-variables correction)")
    if args.json is not None:
        args.json.write_text(json.dumps(figures, indent=2, default=float) + "\n")


if __name__ == "__main__":
    main()
