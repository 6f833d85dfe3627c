"""Peak memory of ``lcest estimate`` on big logs.

Writes a simulated PUMA 560 forearm-edge session (``lcest simulate`` with the bundled
``sample_logs/puma_true.yaml`` and ``puma_truth.yaml``, session ``ref``) of ``--samples``
messages in each format asked for, then runs ``lcest estimate LOG --geometry puma_true.yaml
--json`` on it in a child process and reads the child's peak resident set size from
``os.wait4`` (``ru_maxrss``, the kernel's high-water mark, in KiB on Linux).  The same is
measured on the 1200-sample ``sample_logs/puma_ref.csv`` as the baseline (interpreter, numpy,
pinocchio, the model), so the table separates what the log costs from what starting costs.

    python bench/bench_memory.py --samples 1000000 --formats csv,mcap

prints a Markdown table (format, messages, file size, wall time, peak RSS, RSS above baseline,
bytes per message above baseline) and checks the estimate found the true point.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SAMPLES = REPO / "sample_logs"
GEOMETRY = SAMPLES / "puma_true.yaml"
TRUTH = SAMPLES / "puma_truth.yaml"
SUFFIX = {"csv": ".csv", "mcap": ".mcap", "bag": ".bag", "ros2": ""}
TRUE_POINT = (0.660062975124, -0.19505, 0.712039984337)  # session ref, world frame, metres


@dataclass
class Run:
    """One measured child process."""

    exit_code: int
    seconds: float
    peak_rss_mb: float
    stdout: str
    stderr: str


def run_measured(args: list[str], cwd: Path) -> Run:
    """Run ``python -m lcest.cli.main ARGS`` and return its exit code, wall time and peak RSS."""
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        start = time.perf_counter()
        child = subprocess.Popen([sys.executable, "-m", "lcest.cli.main", *args], cwd=cwd,
                                 stdout=out, stderr=err)
        _, status, usage = os.wait4(child.pid, 0)
        seconds = time.perf_counter() - start
        child.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        return Run(child.returncode, seconds, usage.ru_maxrss / 1024.0,
                   out.read().decode(errors="replace"), err.read().decode(errors="replace"))


def _size_mb(path: Path) -> float:
    if path.is_file():
        return path.stat().st_size / 1e6
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 1e6


def _position_error_m(stdout: str) -> float:
    document = json.loads(stdout)
    position = document["results"][0]["contacts"][0]["position"]
    return max(abs(a - b) for a, b in zip(position, TRUE_POINT))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--samples", type=int, default=1_000_000, help="messages per log")
    parser.add_argument("--formats", default="csv,mcap",
                        help="comma-separated: csv, mcap, bag, ros2 (default csv,mcap)")
    parser.add_argument("--keep", type=Path, default=None,
                        help="write the logs here and keep them (default: a temporary folder)")
    args = parser.parse_args(argv)
    formats = [f.strip() for f in args.formats.split(",") if f.strip()]
    unknown = set(formats) - set(SUFFIX)
    if unknown:
        parser.error(f"unknown formats {sorted(unknown)}")

    # resolved: the children run inside the folder, so a relative log path would miss
    folder = (args.keep or Path(tempfile.mkdtemp(prefix="lcest-mem-"))).resolve()
    folder.mkdir(parents=True, exist_ok=True)
    rows = []
    try:
        base = run_measured(["estimate", str(SAMPLES / "puma_ref.csv"), "--geometry",
                             str(GEOMETRY), "--json"], folder)
        if base.exit_code != 0:
            print(base.stderr, file=sys.stderr)
            return 1
        rows.append(("csv (sample_logs/puma_ref.csv)", 1200, _size_mb(SAMPLES / "puma_ref.csv"),
                     base, _position_error_m(base.stdout)))
        for fmt in formats:
            log = folder / f"puma_{args.samples}{'_ros2' if fmt == 'ros2' else SUFFIX[fmt]}"
            if not log.exists():
                made = run_measured(["simulate", "--geometry", str(GEOMETRY), "--truth",
                                     str(TRUTH), "--session", "ref", "--samples",
                                     str(args.samples), "--seed", "1", "--format", fmt,
                                     "-o", str(log)], folder)
                if made.exit_code != 0:
                    print(made.stderr, file=sys.stderr)
                    return 1
                print(f"  wrote {log.name} in {made.seconds:.1f} s", file=sys.stderr)
            run = run_measured(["estimate", str(log), "--geometry", str(GEOMETRY), "--json"],
                               folder)
            if run.exit_code != 0:
                print(f"{log}: exit {run.exit_code}: {run.stderr}", file=sys.stderr)
                return 1
            rows.append((fmt, args.samples, _size_mb(log), run, _position_error_m(run.stdout)))
            print(f"  estimated {log.name}: {run.peak_rss_mb:.0f} MB peak", file=sys.stderr)
    finally:
        if args.keep is None:
            shutil.rmtree(folder, ignore_errors=True)

    print("| log | messages | file MB | wall s | peak RSS MB | above baseline MB | "
          "bytes/message above baseline | max error vs truth mm |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for name, messages, size, run, error in rows:
        above = run.peak_rss_mb - base.peak_rss_mb
        per = above * 1024 * 1024 / messages if messages > 1200 else float("nan")
        per_text = "-" if messages <= 1200 else f"{per:.0f}"
        print(f"| {name} | {messages} | {size:.1f} | {run.seconds:.1f} | {run.peak_rss_mb:.0f} | "
              f"{above:.0f} | {per_text} | {error * 1000:.4f} |")
    print(f"\nPython {sys.version.split()[0]}, {os.cpu_count()} cores; peak RSS is the child's "
          "ru_maxrss from os.wait4")
    return 0


if __name__ == "__main__":
    sys.exit(main())
