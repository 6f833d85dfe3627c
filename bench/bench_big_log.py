"""Peak memory and time of ``lcest estimate`` on 1M- and 10M-message logs (chunked reading).

Generates (once, cached under ``bench/out/``, which git ignores) simulated PUMA 560 forearm-edge
sessions as bare mcap files (cdr JointState with positions and velocities, zstd chunks, the ros2
profile, as ``lcest simulate --format mcap`` writes): ``--blocks`` independent seeded runs of
`lcest.simulate` (session ``ref`` of the bundled ``sample_logs/puma_truth.yaml``, 1M samples each,
0.02 deg joint noise) back to back in time, streamed into one file, so generating never holds more
than one block.  Then, each in a fresh child process, measures wall time and the child's peak
resident set size (``ru_maxrss`` from ``os.wait4``, the kernel's high-water mark):

* ``lcest estimate LOG --geometry puma_true.yaml --json``: the chunked path
  (`lcest.formats.iter_log_chunks` -> link poses -> running sums);
* the whole-log path on the same log (``estimate_joint_log(load_window(...))``, what
  ``lcest estimate`` did before), for the sizes given with ``--whole`` (default the 1M log only:
  the 10M whole read needs several GB);
* ``lcest info LOG`` on every log, and the 1200-sample ``sample_logs/puma_ref.csv`` estimate as
  the baseline (interpreter, numpy, pinocchio, the model).

Prints a Markdown table and checks each estimate against the simulated truth, and that the
chunked estimate is identical (the whole JSON result) to the whole-log one where both ran.

    python bench/bench_big_log.py                       # 1M and 10M
    python bench/bench_big_log.py --sizes 1 --whole 1   # 1M only, in millions
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
SAMPLES = REPO / "sample_logs"
GEOMETRY = SAMPLES / "puma_true.yaml"
TRUTH = SAMPLES / "puma_truth.yaml"
#: Session ``ref`` of puma_truth.yaml: the true environment point, world frame, metres.
TRUE_POINT = (0.660062975124, -0.19505, 0.712039984337)
BLOCK_SAMPLES = 1_000_000

WHOLE = r"""
import json, os, sys
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as the CLI (cli/main.py): same rounding
from lcest.estimate import EstimateOptions, estimate_joint_log, load_window
from lcest.geometry import load_geometry
result = estimate_joint_log(load_window(sys.argv[1], EstimateOptions()), load_geometry(sys.argv[2]))
print(json.dumps({"lcest": 1, "results": [result.to_json()]}))
"""


@dataclass
class Run:
    """One measured child process."""

    exit_code: int
    seconds: float
    peak_rss_mb: float
    stdout: str
    stderr: str


def run_measured(args: list[str]) -> Run:
    """Run ``python ARGS`` in a child; exit code, wall time, peak RSS (MiB) and output."""
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        start = time.perf_counter()
        child = subprocess.Popen([sys.executable, *args], stdout=out, stderr=err)
        _, status, usage = os.wait4(child.pid, 0)
        seconds = time.perf_counter() - start
        out.seek(0)
        err.seek(0)
        return Run(os.waitstatus_to_exitcode(status), seconds, usage.ru_maxrss / 1024.0,
                   out.read().decode(errors="replace"), err.read().decode(errors="replace"))


def generate(path: Path, blocks: int) -> None:
    """Write ``blocks`` seeded 1M-sample sessions back to back into one mcap file."""
    from lcest.formats.writers import serialized_messages
    from mcap.well_known import MessageEncoding, SchemaEncoding
    from mcap.writer import CompressionType, Writer
    from rosbags.typesys import Stores, get_typestore

    from lcest.geometry import load_geometry
    from lcest.simulate import SimulationOptions, load_truth, simulate

    geometry = load_geometry(GEOMETRY)
    truth = load_truth(TRUTH)
    msgtype = "sensor_msgs/msg/JointState"
    msgdef, _ = get_typestore(Stores.ROS2_HUMBLE).generate_msgdef(msgtype, ros_version=2)
    partial = path.with_name(path.name + ".partial")
    next_ns = 1_700_000_000_000_000_000
    with partial.open("wb") as stream:
        writer = Writer(stream, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library="lcest bench_big_log")
        schema = writer.register_schema(msgtype, SchemaEncoding.ROS2, msgdef.encode())
        channel = writer.register_channel("/joint_states", MessageEncoding.CDR, schema)
        for block in range(blocks):
            sim = simulate(geometry, truth, SimulationOptions(samples=BLOCK_SAMPLES, seed=block + 1),
                           session="ref")
            stamps = sim.stamps_ns - sim.stamps_ns[0] + next_ns
            step = int(np.median(np.diff(sim.stamps_ns)))
            next_ns = int(stamps[-1]) + step
            velocity = np.gradient(sim.position, axis=0) * (1e9 / step)
            arrays = {"position": sim.position, "velocity": velocity, "effort": None}
            index = 0
            for rows in serialized_messages(stamps, sim.joint_names, arrays, "cdr"):
                for row, stamp in zip(rows, stamps[index:index + rows.shape[0]].tolist()):
                    writer.add_message(channel, log_time=stamp, data=row.tobytes(),
                                       publish_time=stamp)
                index += rows.shape[0]
            print(f"  block {block + 1}/{blocks} written", file=sys.stderr, flush=True)
        writer.finish()
    partial.rename(path)


def position_error_m(stdout: str) -> tuple[float, int]:
    """Largest per-axis error of the first contact against the truth (m), and samples used."""
    result = json.loads(stdout)["results"][0]
    position = result["contacts"][0]["position"]
    return max(abs(a - b) for a, b in zip(position, TRUE_POINT)), int(result["samples_used"])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", default="1,10", help="log sizes in millions of messages")
    parser.add_argument("--whole", default="1",
                        help="sizes (millions) also estimated by the whole-log path")
    parser.add_argument("--out", type=Path, default=HERE / "out")
    args = parser.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    whole = {int(s) for s in args.whole.split(",") if s.strip()}
    args.out.mkdir(parents=True, exist_ok=True)
    cli = ["-m", "lcest.cli.main"]
    rows: list[tuple[str, str, float, Run, str]] = []

    base = run_measured([*cli, "estimate", str(SAMPLES / "puma_ref.csv"), "--geometry",
                         str(GEOMETRY), "--json"])
    if base.exit_code != 0:
        print(base.stderr, file=sys.stderr)
        return 1
    rows.append(("baseline: sample_logs/puma_ref.csv (1200)", "estimate", 0.0, base, "-"))
    for millions in sizes:
        log = args.out / f"big_puma_{millions}M.mcap"
        if not log.exists():
            print(f"generating {log} ...", file=sys.stderr, flush=True)
            generate(log, millions)
        size_mb = log.stat().st_size / 1e6
        name = f"{millions}M-message mcap"
        jobs = [("estimate (chunked)", [*cli, "estimate", str(log), "--geometry", str(GEOMETRY),
                                        "--json"])]
        if millions in whole:
            jobs.append(("estimate (whole log)", ["-c", WHOLE, str(log), str(GEOMETRY)]))
        jobs.append(("info", [*cli, "info", str(log)]))
        reports: dict[str, object] = {}
        for label, job in jobs:
            run = run_measured(job)
            if run.exit_code != 0:
                print(f"{label} on {log}: exit {run.exit_code}\n{run.stderr}", file=sys.stderr)
                return 1
            check = "-"
            if label.startswith("estimate"):
                error, used = position_error_m(run.stdout)
                if used != millions * BLOCK_SAMPLES:
                    print(f"{label}: used {used} samples", file=sys.stderr)
                    return 1
                check = f"{error * 1000:.4f}"
                report = json.loads(run.stdout)["results"][0]
                report.pop("log")
                reports[label] = report
            rows.append((name, label, size_mb, run, check))
            print(f"  {name} {label}: {run.seconds:.1f} s, {run.peak_rss_mb:.0f} MB peak",
                  file=sys.stderr, flush=True)
        if len(reports) == 2:
            same = reports["estimate (chunked)"] == reports["estimate (whole log)"]
            print(f"  {name}: chunked and whole-log results identical: {same}", file=sys.stderr)
            if not same:
                return 1

    print("| log | command | file MB | wall s | peak RSS MB | max error vs truth mm |")
    print("|---|---|---:|---:|---:|---:|")
    for name, label, size_mb, run, check in rows:
        size = f"{size_mb:.0f}" if size_mb else "-"
        print(f"| {name} | {label} | {size} | {run.seconds:.1f} | {run.peak_rss_mb:.0f} | "
              f"{check} |")
    print(f"\nPython {sys.version.split()[0]}, {os.cpu_count()} cores; peak RSS is the child's "
          "ru_maxrss from os.wait4")
    return 0


if __name__ == "__main__":
    sys.exit(main())
