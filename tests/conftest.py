"""Shared fixtures: where the real third-party logs are, and a CLI runner."""

from __future__ import annotations

import copy
import logging
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

# lcest's matrices are small (3x3 normal matrices, calibrate's SVDs); OpenBLAS threads only
# contend for the 2 cores here and made calibrate tests ~40x slower.  numpy is first imported by
# the test modules, after this file, so this still takes effect.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

REPO = Path(__file__).resolve().parents[1]
REAL_LOGS = Path(os.environ.get("LCEST_REAL_LOGS", REPO.parent / "shared" / "real_logs"))


@pytest.fixture(autouse=True)
def _lcest_logger_reset():
    """Give every test the library's own ``lcest`` logger (no handler, propagating).

    An in-process CLI run (a test's or a session fixture's) installs the CLI's stderr handler
    with ``propagate = False``; left in place, a later test's ``caplog`` sees no library warning.
    """
    logger = logging.getLogger("lcest")
    logger.handlers[:] = []
    logger.setLevel(logging.NOTSET)
    logger.propagate = True


@pytest.fixture(scope="session")
def real_logs() -> Path:
    """``../shared/real_logs`` beside the checkout.

    Absent on a user's fresh clone: the tests that need it skip.  With ``CI=true`` absence is a
    failure, so CI can never pass by skipping them.
    """
    if not REAL_LOGS.is_dir():
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"real logs folder {REAL_LOGS} is missing on CI")
        pytest.skip(f"real logs folder {REAL_LOGS} not present (see shared/real_logs/MANIFEST.md)")
    return REAL_LOGS


@pytest.fixture(scope="session")
def example_robot_data() -> Path:
    """The ``robots`` folder of example-robot-data (the test extra: real URDFs with meshes and
    transmissions; a data-only wheel, its files and no Python module).  Missing: the tests that
    need it skip, on CI (``CI=true``) they fail."""
    from importlib import metadata

    try:
        folder = Path(str(metadata.distribution("example-robot-data").locate_file(
            "cmeel.prefix/share/example-robot-data/robots")))
    except metadata.PackageNotFoundError:
        folder = Path("/nonexistent")
    if not folder.is_dir():
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail("example-robot-data (test extra) is missing on CI")
        pytest.skip("example-robot-data is not installed (pip install -e .[test])")
    return folder




class CliResult:
    """Outcome of one ``lcest`` invocation."""

    def __init__(self, exit_code: int, stdout: str, stderr: str) -> None:
        self.exit_code = exit_code
        self.stdout = stdout
        self.stderr = stderr

    def __repr__(self) -> str:
        return f"CliResult(exit={self.exit_code}, stdout={self.stdout[:300]!r}, stderr={self.stderr[:300]!r})"


def invoke_cli(*args: object, stdin: str | None = None) -> CliResult:
    """Run ``lcest ARGS`` in-process through the real entry point (exit-code mapping included);
    a failing run's stderr must pass `check_short_messages`."""
    import io
    import sys

    from lcest.cli.main import main

    out = io.TextIOWrapper(io.BytesIO(), encoding="utf-8", newline="")
    err = io.StringIO()
    saved = sys.stdout, sys.stderr, sys.stdin
    sys.stdout, sys.stderr = out, err
    if stdin is not None:
        sys.stdin = io.TextIOWrapper(io.BytesIO(stdin.encode()), encoding="utf-8")
    try:
        main([str(a) for a in args])
        code = 0
    except SystemExit as exc:
        code = int(exc.code or 0)
    finally:
        sys.stdout, sys.stderr, sys.stdin = saved
    out.flush()
    result = CliResult(code, out.buffer.getvalue().decode("utf-8"), err.getvalue())
    if code != 0:
        check_short_messages(result.stderr)
    return result


@pytest.fixture
def run_cli():
    """`invoke_cli` as a fixture."""
    return invoke_cli


#: Longest ``lcest: error:`` / ``quality gate failed`` line, file paths counted by their name
#: (the CLI contract: one short line, details in the report; `lcest.cli.main.MAX_MESSAGE`).
MAX_MESSAGE = 400


def check_short_messages(stderr: str) -> None:
    """Every failure line on ``stderr`` is at most `MAX_MESSAGE` characters and names each file
    once: applied to every failing run of the ``run_cli`` fixture (the CLI failure-mode tests)."""
    import re

    for line in stderr.splitlines():
        if not line.startswith(("lcest: error:", "lcest: quality gate failed:")):
            continue
        from lcest.cli.main import _without_folders

        length = len(_without_folders(line))
        assert length <= MAX_MESSAGE, f"{length}-character message: {line[:500]}"
        paths = re.findall(r"(?<![\w:])/[^\s:;,()'\"]+", line)
        # files only (topic names such as /joint_states look like paths too)
        repeated = {p for p in paths if paths.count(p) > 1 and os.path.exists(p)}
        assert not repeated, f"message names {sorted(repeated)} more than once: {line}"


# ----------------------------------------------------------------------------------------------
# The paper's PUMA setup, shared by the estimate, plot, report and simulate tests

#: Geometry file of the paper's setup: an edge of PUMA link 3 (the forearm) against an arm-rest
#: point.  In link3 z runs along the forearm, so the edge runs along z, offset 6 cm along x and
#: -4.5 cm along y.  Further contacts may be appended as list items.
FOREARM_EDGE_GEOMETRY = """\
lcest: 1
robot: puma560
contacts:
  - name: forearm_edge
    link: link3
    shape: {type: edge, point: [0.06, -0.045, 0.0], direction: [0, 0, 1]}
    environment: point
"""


@pytest.fixture(scope="session")
def forearm_edge_geometry() -> str:
    """Text of the forearm-edge geometry file (`FOREARM_EDGE_GEOMETRY`)."""
    return FOREARM_EDGE_GEOMETRY


@dataclass(frozen=True)
class SimulatedSession:
    """A folder with ``geo.yaml`` (forearm edge), ``truth.yaml`` and the simulated CSV log."""

    folder: Path
    geometry_file: Path
    geometry: Any  # lcest.geometry.Geometry loaded from geometry_file
    log: Path
    simulated: Any  # lcest.simulate result: stamps, joint names, positions, true environment


@pytest.fixture(scope="session")
def simulate_session(
    tmp_path_factory: pytest.TempPathFactory, forearm_edge_geometry: str
) -> Callable[..., SimulatedSession]:
    """Factory: simulate one session of ``truth`` (truth-file text) with the forearm edge.

    ``make(truth, log_name, samples=, seed=, noise_deg=0.02)`` writes ``geo.yaml`` and
    ``truth.yaml`` in a fresh folder, simulates ``samples`` samples with joint noise
    ``noise_deg`` (deg) from ``seed`` and writes them with the CSV writer as ``log_name``.
    """

    def make(
        truth: str, log_name: str, *, samples: int, seed: int, noise_deg: float = 0.02
    ) -> SimulatedSession:
        from lcest.formats.writers import write_log

        from lcest.geometry import load_geometry
        from lcest.simulate import SimulationOptions, load_truth, simulate

        folder = tmp_path_factory.mktemp(Path(log_name).stem)
        geometry_file = folder / "geo.yaml"
        geometry_file.write_text(forearm_edge_geometry)
        (folder / "truth.yaml").write_text(truth)
        geometry = load_geometry(geometry_file)
        simulated = simulate(geometry, load_truth(folder / "truth.yaml"),
                             SimulationOptions(samples=samples, noise_deg=noise_deg, seed=seed))
        log = folder / log_name
        write_log(log, simulated.stamps_ns, simulated.joint_names, simulated.position,
                  format="csv")
        return SimulatedSession(folder, geometry_file, geometry, log, simulated)

    return make


#: Further contacts of the PUMA setup, as list items to append to `FOREARM_EDGE_GEOMETRY`: a
#: face of the forearm (normal along link3 x) against a point, and a point 10 cm out of the
#: wrist (link6) against a plane.
FOREARM_FACE_AND_PROBE = """\
  - name: forearm_face
    link: link3
    shape: {type: face, point: [0.06, 0.0, 0.0], normal: [1, 0, 0]}
    environment: point
  - name: probe
    link: link6
    shape: {type: point, point: [0.0, 0.0, 0.1]}
    environment: plane
"""

#: The forearm as a capsule (43 cm long, 5 cm radius) against a point, a nonlinear pair, as a list
#: item to append to `FOREARM_EDGE_GEOMETRY`.
FOREARM_CAPSULE = """\
  - name: forearm_capsule
    link: link3
    shape: {type: capsule, point: [0, 0, 0], direction: [0, 0, 1], length: 0.43, radius: 0.05}
    environment: point
"""

#: Truth of one forearm-edge session: the edge touches the arm-rest point 25 cm along it while
#: joint 2 sweeps +-0.15 rad and joint 3 keeps the contact (forearm about horizontal).
FOREARM_EDGE_SWEEP: dict[str, Any] = {
    "lcest": 1,
    "sessions": [{
        "contact": "forearm_edge",
        "environment": {"touch": {"along": 0.25}},
        "motion": {"start": {"joint1": 0.2, "joint2": 0.3, "joint3": -1.9},
                   "sweep": {"joint2": [-0.15, 0.15]}, "solve": ["joint3"]},
    }],
}


#: A Cartesian stage (prismatic x, y, z) with a three-axis wrist (rz, ry, rx) ending in ``tool``:
#: a robot with both joint kinds, for box/mesh calibration and per-kind joint noise.
STAGE_URDF = """<?xml version="1.0"?>
<robot name="stage">
  <link name="base"/><link name="sx"/><link name="sy"/><link name="sz"/>
  <link name="yaw"/><link name="pitch"/><link name="tool"/>
  <joint name="x" type="prismatic"><parent link="base"/><child link="sx"/>
    <axis xyz="1 0 0"/><limit lower="-1" upper="1" effort="10" velocity="1"/></joint>
  <joint name="y" type="prismatic"><parent link="sx"/><child link="sy"/>
    <axis xyz="0 1 0"/><limit lower="-1" upper="1" effort="10" velocity="1"/></joint>
  <joint name="z" type="prismatic"><parent link="sy"/><child link="sz"/>
    <axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="10" velocity="1"/></joint>
  <joint name="rz" type="revolute"><parent link="sz"/><child link="yaw"/>
    <axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="10" velocity="1"/></joint>
  <joint name="ry" type="revolute"><parent link="yaw"/><child link="pitch"/>
    <axis xyz="0 1 0"/><limit lower="-3" upper="3" effort="10" velocity="1"/></joint>
  <joint name="rx" type="revolute"><parent link="pitch"/><child link="tool"/>
    <axis xyz="1 0 0"/><limit lower="-3" upper="3" effort="10" velocity="1"/></joint>
</robot>
"""


@pytest.fixture(scope="session")
def stage_urdf() -> str:
    """URDF text of the Cartesian stage with a wrist (`STAGE_URDF`)."""
    return STAGE_URDF


@pytest.fixture(scope="session")
def forearm_face_and_probe() -> str:
    """Contact list items of the forearm face and the wrist probe (`FOREARM_FACE_AND_PROBE`)."""
    return FOREARM_FACE_AND_PROBE


@pytest.fixture(scope="session")
def forearm_capsule() -> str:
    """Contact list item of the forearm capsule against a point (`FOREARM_CAPSULE`)."""
    return FOREARM_CAPSULE


@pytest.fixture(scope="session")
def forearm_edge_sweep() -> dict[str, Any]:
    """A fresh copy of the forearm-edge sweep truth (`FOREARM_EDGE_SWEEP`), as a dict."""
    return copy.deepcopy(FOREARM_EDGE_SWEEP)


def free_waypoints(seed: int) -> list[dict[str, float]]:
    """Random PUMA waypoints of joints 1-5 for free motion (as bench/bench_segment.py draws
    them): seeds 28 and 38 hold a leg that keeps the forearm edge within the noise of one point."""
    import numpy as np

    rng = np.random.default_rng(seed)
    return [{"joint1": rng.uniform(-1, 1), "joint2": rng.uniform(-0.5, 0.7),
             "joint3": rng.uniform(-2.5, -1.2), "joint4": rng.uniform(-1, 1),
             "joint5": rng.uniform(-1, 1)} for _ in range(5)]
