"""``--dask``: the per-log work of estimate and calibrate on a real dask.distributed cluster
(a LocalCluster of two worker processes), identical to the local runs."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"
GEOMETRY = SAMPLES / "puma_true.yaml"
LOGS = [SAMPLES / name for name in ("puma_ref.csv", "puma_b.bag", "puma_c_ros2", "puma_d.csv",
                                    "puma_e.mcap")]


@pytest.fixture(scope="module")
def scheduler():
    """The address of a LocalCluster: 2 worker processes, one thread each (the whole module)."""
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        yield cluster.scheduler_address


@pytest.fixture(scope="module")
def corrupt_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("dask") / "corrupt.bag"
    path.write_bytes(b"#ROSBAG V2.0\n" + bytes(range(256)) * 4)
    return path


def test_estimate_many_on_dask_equals_the_local_run(scheduler, corrupt_log):
    """The README's library use: ``lcest.estimate_many(paths, geometry, dask=ADDRESS)``."""
    import lcest
    from lcest.estimate import EstimateOptions
    from lcest.impact import ImpactRequest

    geometry = lcest.load_geometry(GEOMETRY)
    options = EstimateOptions(impact=ImpactRequest(10.0))
    paths = [str(p) for p in (LOGS[0], corrupt_log, *LOGS[1:])]
    local = [r.to_json() for r in lcest.estimate_many(paths, geometry, options, jobs=1)]
    remote = [r.to_json() for r in lcest.estimate_many(paths, geometry, options, dask=scheduler)]
    assert remote == local
    assert [r["log"] for r in remote] == paths
    assert "error" in remote[1] and all("error" not in r for r in remote[:1] + remote[2:])


def test_estimate_cli_dask_matches_jobs_with_a_failing_log(run_cli, scheduler, corrupt_log):
    """A worker that fails on a corrupt log: its error record, exit 1, the others estimated."""
    logs = [LOGS[0], corrupt_log, LOGS[3]]
    by_jobs = run_cli("estimate", *logs, "-g", GEOMETRY, "--json", "--jobs", "2")
    by_dask = run_cli("estimate", *logs, "-g", GEOMETRY, "--json", "--dask", scheduler)
    assert by_jobs.exit_code == by_dask.exit_code == 1, by_dask
    assert json.loads(by_dask.stdout) == json.loads(by_jobs.stdout)
    assert by_dask.stderr == by_jobs.stderr
    results = json.loads(by_dask.stdout)["results"]
    assert [Path(r["log"]).name for r in results] == ["puma_ref.csv", "corrupt.bag", "puma_d.csv"]
    assert results[1]["error"].startswith(str(corrupt_log)) and results[1]["contacts"] == []
    assert results[0]["contacts"] and results[2]["contacts"]
    assert f"lcest: error: {results[1]['error']}" in by_dask.stderr.splitlines()


def test_calibrate_on_dask_equals_the_local_run(scheduler, tmp_path):
    """Per-log linear starts and leave-one-out solves on the workers: the same document."""
    from lcest.calib.calibrate import CalibrationOptions
    from lcest.calib.report import result_document
    from lcest.calib.run import calibrate_logs

    logs = LOGS[:3]
    local = calibrate_logs(logs, SAMPLES / "puma_ruler.yaml", options=CalibrationOptions())
    remote = calibrate_logs(logs, SAMPLES / "puma_ruler.yaml",
                            options=CalibrationOptions(dask=scheduler))
    assert all(entry.loo is not None for entry in remote.logs)  # leave-one-out ran
    assert json.dumps(result_document(remote, None), sort_keys=True) == json.dumps(
        result_document(local, None), sort_keys=True
    )


def test_calibrate_cli_takes_dask(run_cli, scheduler, tmp_path):
    out = run_cli("calibrate", *LOGS[:2], "-g", SAMPLES / "puma_ruler.yaml", "-o",
                  tmp_path / "c.yaml", "--dask", scheduler, "--json")
    assert out.exit_code in (0, 3), out
    assert (tmp_path / "c.yaml").exists()


def test_missing_extra_is_a_clear_error(run_cli, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    out = run_cli("estimate", *LOGS[:2], "-g", GEOMETRY, "--dask", "tcp://127.0.0.1:8786")
    assert out.exit_code == 1, out
    assert out.stderr.strip() == (
        "lcest: error: --dask needs dask.distributed, which is not installed; install it with "
        "pip install 'lcest[dask]'"
    )


def test_unreachable_scheduler_is_a_clear_error(run_cli, monkeypatch):
    import lcest.cluster

    monkeypatch.setattr(lcest.cluster, "CONNECT_TIMEOUT_S", 0.5)
    out = run_cli("estimate", *LOGS[:2], "-g", GEOMETRY, "--dask", "tcp://127.0.0.1:9")
    assert out.exit_code == 1, out
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1
    assert lines[0].startswith("lcest: error: tcp://127.0.0.1:9: cannot connect to the dask "
                               "scheduler")


def test_dask_workers_spell_settings_as_the_cli_does(run_cli, scheduler):
    """The CSV reader's topic note is made on a worker: under the CLI it names --topic."""
    out = run_cli("estimate", LOGS[0], LOGS[3], "-g", GEOMETRY, "--json", "--topic", "/joints",
                  "--dask", scheduler)
    assert out.exit_code in (0, 3), out
    notes = [w for r in json.loads(out.stdout)["results"] for w in r["warnings"]
             if "CSV files have no topics" in w]
    assert len(notes) == 2 and all("--topic /joints was ignored" in w for w in notes), notes
