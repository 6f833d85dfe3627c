"""Make the bundled PUMA 560 sample logs (the paper's experiment, simulated).

Run ``python sample_logs/make_samples.py [--out DIR]``: it rewrites, in this folder (or DIR), the
geometry files, the truth and reference files and the logs listed in README.md.  Everything is
seeded, so the CSV files come out byte for byte the same on every run.

The experiment: a PUMA 560 rests the underside edge of its forearm (link 3) on the edge of an arm
rest, a single stationary point contact.  Joint 1 is held; the shoulder (joint 2) swings by
+-0.15 rad while the elbow (joint 3) keeps the edge on the arm rest, so the forearm rolls and slides
over the point in one vertical plane.  Five sessions at different joint-1 angles and elbow
positions, each with its own arm-rest point; session ``ref`` is the one whose point was also
"measured" independently (puma_reference.yaml, for ``lcest calibrate --reference``).
"""

from __future__ import annotations

import argparse
import logging
import math
import shutil
from pathlib import Path

import numpy as np

from lcest.geometry import load_geometry
from lcest.simulate import SimulationOptions, load_truth, simulate, truth_from_dict, write_simulated

HERE = Path(__file__).resolve().parent

SAMPLES = 1200  # per session: 12 s at 100 Hz
NOISE_DEG = 0.02  # joint encoder noise, as in the paper's robot
RATE_HZ = 100.0
START_TIME_S = 1_700_000_000.0
REFERENCE_STD = 0.002  # m: how well the reference point was "measured" (touched with the tool)

#: The true forearm edge: 6 cm below the forearm axis (x of DH frame 3 points down in these poses),
#: 4.5 cm towards the robot along the joint 2/3 axis (y), running along the forearm (z).
TRUE_EDGE_POINT = (0.06, -0.045, 0.0)
TRUE_EDGE_DIRECTION = (0.0, 0.0, 1.0)
#: The ruler-measured edge: 2.5 cm off in x (in the plane of motion), 3 cm along the edge (a pure
#: gauge for an infinite edge), and tilted by 3 deg in-plane and 2 deg out of plane.
RULER_EDGE_POINT = (0.085, -0.045, 0.03)
RULER_EDGE_DIRECTION = (
    math.tan(math.radians(3.0)), math.tan(math.radians(2.0)), 1.0,
)

# name, joint values at the start (rad), contact position along the edge (m), files to write
SESSIONS: tuple[tuple[str, dict[str, float], float, tuple[str, ...]], ...] = (
    ("ref", {"joint1": 0.0, "joint2": 0.3, "joint3": -1.9, "joint5": 0.3}, 0.25,
     ("puma_ref.csv", "puma_ref.bag", "puma_ref_ros2")),
    ("b", {"joint1": 0.5, "joint2": 0.5, "joint3": -2.2, "joint5": 0.3}, 0.30,
     ("puma_b.bag",)),
    ("c", {"joint1": -0.45, "joint2": -0.1, "joint3": -1.35, "joint5": 0.3}, 0.20,
     ("puma_c_ros2",)),
    ("d", {"joint1": 0.9, "joint2": 0.15, "joint3": -1.6, "joint4": 0.5}, 0.35,
     ("puma_d.csv",)),
    ("e", {"joint1": -0.9, "joint2": 0.6, "joint3": -2.0, "joint6": 1.0}, 0.28,
     ("puma_e.mcap",)),
)
SWEEP = {"joint2": [-0.15, 0.15]}


def _vec(values: object) -> str:
    return "[" + ", ".join(repr(round(float(v), 12)) for v in values) + "]"  # type: ignore[attr-defined]


def _geometry_text(point: tuple[float, ...], direction: tuple[float, ...], title: str,
                   prior: str | None = None) -> str:
    # the prior says how far the shape may be off: the ruler file has one (estimate adds it to the
    # std, calibrate starts from it), the true file describes the exact simulated shape
    return f"""\
# {title}
lcest: 1
robot: puma560
contacts:
  - name: forearm_edge
    link: link3
    shape: {{type: edge, point: {_vec(point)}, direction: {_vec(direction)}}}
    environment: point
""" + (f"    prior: {prior}\n" if prior else "")


def _joints_text(values: dict[str, float]) -> str:
    return "{" + ", ".join(f"{k}: {v!r}" for k, v in values.items()) + "}"


def _truth_text(points: dict[str, np.ndarray]) -> str:
    lines = [
        "# True arm-rest points of the bundled sample sessions (world frame, metres), and the",
        "# motion that made them.  A valid `lcest simulate` truth file: e.g.",
        "#   lcest simulate --geometry puma_true.yaml --truth puma_truth.yaml --session ref \\",
        f"#     --samples {SAMPLES} --noise-deg {NOISE_DEG} --seed 1 -o puma_ref.csv",
        "# rewrites puma_ref.csv byte for byte (session k of the list used --seed k).",
        "lcest: 1",
        f"rate_hz: {RATE_HZ!r}",
        f"start_time: {START_TIME_S!r}",
        "sessions:",
    ]
    for name, start, _along, files in SESSIONS:
        lines += [
            f"  - name: {name}",
            "    contact: forearm_edge",
            f"    environment: {{point: {_vec(points[name])}}}",
            "    motion:",
            f"      start: {_joints_text(start)}",
            f"      sweep: {{joint2: {SWEEP['joint2']!r}}}",
            "      solve: [joint3]",
            f"    logs: [{', '.join(files)}]",
        ]
    return "\n".join(lines) + "\n"


def _reference_text(point: np.ndarray) -> str:
    return f"""\
# Independently measured contact point of session `ref` (for lcest calibrate --reference).
# It is the true point plus a seeded measurement error of {REFERENCE_STD / 2 * 1000:.0f} mm std per axis.
lcest: 1
references:
  - log: puma_ref.csv
    contact: forearm_edge
    point: {_vec(point)}
    std: {REFERENCE_STD!r}
"""


def _remove(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path)
    elif path.exists():
        path.unlink()


def make_samples(out: Path) -> list[Path]:
    """Write every sample file into ``out``; return the log paths."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "puma_true.yaml").write_text(_geometry_text(
        TRUE_EDGE_POINT, TRUE_EDGE_DIRECTION,
        "True PUMA 560 forearm edge (what the sample logs were simulated with)."))
    (out / "puma_ruler.yaml").write_text(_geometry_text(
        RULER_EDGE_POINT, RULER_EDGE_DIRECTION,
        "Ruler-measured forearm edge: 2.5 cm off in-plane, 3 cm along the edge, tilted 3 and 2 deg.",
        prior="{point: 0.03, direction_deg: 5}"))
    geometry = load_geometry(out / "puma_true.yaml")

    # The arm-rest points: where the edge is at each start pose, `along` metres down the forearm.
    design = truth_from_dict({"lcest": 1, "sessions": [
        {"name": name, "contact": "forearm_edge", "environment": {"touch": {"along": along}},
         "motion": {"start": start, "sweep": SWEEP, "solve": ["joint3"]}}
        for name, start, along, _files in SESSIONS
    ]})
    points: dict[str, np.ndarray] = {}
    for session in design.sessions:
        touching = simulate(geometry, design, SimulationOptions(samples=2, noise_deg=0.0),
                            session=session.name)
        assert touching.environment.point is not None
        points[session.name] = touching.environment.point
    (out / "puma_truth.yaml").write_text(_truth_text(points))

    # The logs come from the written truth file itself, so it is exactly what made them.
    truth = load_truth(out / "puma_truth.yaml")
    written = []
    for seed, session in enumerate(truth.sessions, start=1):
        options = SimulationOptions(samples=SAMPLES, noise_deg=NOISE_DEG, seed=seed)
        simulated = simulate(geometry, truth, options, session=session.name)
        for file_name in session.logs:
            target = out / file_name
            _remove(target)
            written.append(write_simulated(simulated, target, ros2_storage="mcap"))

    rng = np.random.default_rng(2007)  # the paper's year
    measured = points["ref"] + rng.normal(scale=REFERENCE_STD / 2, size=3)
    (out / "puma_reference.yaml").write_text(_reference_text(measured))
    return written


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=HERE, help="output folder (default: here)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logs = make_samples(args.out)
    total = sum(
        sum(f.stat().st_size for f in p.rglob("*")) if p.is_dir() else p.stat().st_size
        for p in logs
    )
    logging.getLogger(__name__).info("wrote %d logs, %.2f MB", len(logs), total / 1e6)


if __name__ == "__main__":
    main()
