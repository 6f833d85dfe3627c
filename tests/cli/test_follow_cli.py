"""``lcest estimate --follow``: JSON lines, exit codes 0/1/2/3, and the batch answer at the end."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from lcest.formats.writers import write_log

from lcest.geometry import load_geometry
from lcest.simulate import SimulationOptions, simulate, truth_from_dict

SAMPLES = 2000


@pytest.fixture(scope="module")
def case(tmp_path_factory, forearm_edge_geometry, forearm_capsule, forearm_edge_sweep):
    """Geometry file and a simulated PUMA edge sweep as CSV text and as an mcap file."""
    folder = tmp_path_factory.mktemp("follow_cli")
    geometry_path = folder / "geometry.yaml"
    geometry_path.write_text(forearm_edge_geometry + forearm_capsule)
    geometry = load_geometry(geometry_path)
    simulated = simulate(geometry, truth_from_dict(forearm_edge_sweep),
                         SimulationOptions(samples=SAMPLES, noise_deg=0.05, seed=4))
    csv_path = folder / "sweep.csv"
    mcap_path = folder / "sweep.mcap"
    for path, fmt in ((csv_path, "csv"), (mcap_path, "mcap")):
        write_log(path, simulated.stamps_ns, simulated.joint_names, simulated.position,
                  format=fmt)
    return {"geometry": geometry_path, "csv": csv_path, "mcap": mcap_path,
            "text": csv_path.read_text(), "truth": simulated.environment.point}


def _lines(stdout: str) -> list[dict]:
    return [json.loads(line) for line in stdout.splitlines()]


def _follow_while(run_cli, change, *args):
    """``lcest estimate --follow *args`` while ``change`` (run in a thread) alters the log."""
    thread = threading.Thread(target=change)
    thread.start()
    try:
        return run_cli("estimate", "--follow", *args)
    finally:
        thread.join()


def _batch(run_cli, case, log) -> dict:
    result = run_cli("estimate", log, "-g", case["geometry"], "--contact", "forearm_edge",
                     "--json")
    assert result.exit_code == 0, result
    contact = json.loads(result.stdout)["results"][0]["contacts"][0]
    assert contact["bias_corrected"] is True  # joint noise: both correct it
    return contact


def _batch_of_text(run_cli, case, text: str) -> dict:
    result = run_cli("estimate", "-", "-g", case["geometry"], "--contact", "forearm_edge",
                     "--json", stdin=text)
    assert result.exit_code == 0, result
    return json.loads(result.stdout)["results"][0]["contacts"][0]


def test_stdin_pipe_final_line_equals_batch_estimate(run_cli, case):
    result = run_cli("estimate", "--follow", "-", "-g", case["geometry"], "--contact",
                     "forearm_edge", "--every", "600", stdin=case["text"])
    assert result.exit_code == 0, result
    lines = _lines(result.stdout)
    assert [line["samples"] for line in lines] == [600, 1200, 1800, SAMPLES]
    assert [line["final"] for line in lines] == [False, False, False, True]
    final = lines[-1]
    assert final["stopped"] == "eof"
    contact = final["contacts"][0]
    batch = _batch(run_cli, case, case["csv"])
    np.testing.assert_allclose(contact["position"], batch["position"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(contact["std"], batch["std"], rtol=1e-6)
    np.testing.assert_allclose(contact["bias"], batch["bias"], rtol=0, atol=1e-9)
    assert contact["bias_corrected"] is True and contact["bias_samples"] == SAMPLES
    assert contact["bias_note"] == batch.get("bias_note", "")
    assert contact["identifiable"] is batch["identifiable"] is True
    # Every line says whether and from when it is corrected: recomputed when the samples
    # double, carried over from the last recomputation otherwise.
    assert [line["contacts"][0]["bias_samples"] for line in lines] == [600, 1200, 1200, SAMPLES]
    assert "carried over from 1200 samples" in lines[2]["contacts"][0]["bias_note"]
    # The simulated truth is within 4 standard deviations on every axis.
    error = np.abs(np.array(contact["position"]) - case["truth"])
    assert (error < 4 * np.array(contact["std"])).all()


def test_mcap_file_ends_at_its_data_end_record(run_cli, case):
    result = run_cli("estimate", "--follow", case["mcap"], "-g", case["geometry"], "--contact",
                     "forearm_edge", "--every-s", "5", "--poll", "0.01")
    assert result.exit_code == 0, result
    lines = _lines(result.stdout)
    assert lines[-1]["stopped"] == "end" and lines[-1]["samples"] == SAMPLES
    assert [line["samples"] for line in lines[:-1]] == [501, 1001, 1501]
    batch = _batch(run_cli, case, case["mcap"])
    np.testing.assert_allclose(lines[-1]["contacts"][0]["position"], batch["position"], atol=1e-9)
    np.testing.assert_allclose(lines[-1]["contacts"][0]["bias"], batch["bias"], atol=1e-9)


def test_until_std_exits_zero_as_soon_as_it_is_met(run_cli, case):
    full = _lines(run_cli("estimate", "--follow", "-", "-g", case["geometry"], "--contact",
                          "forearm_edge", "--every", "100", stdin=case["text"]).stdout)
    worst = [max(line["contacts"][0]["std"]) for line in full]
    target = worst[len(worst) // 3]
    result = run_cli("estimate", "--follow", "-", "-g", case["geometry"], "--contact",
                     "forearm_edge", "--every", "100", "--until-std", repr(target),
                     stdin=case["text"])
    assert result.exit_code == 0, result
    lines = _lines(result.stdout)
    assert lines[-1]["final"] and lines[-1]["stopped"] == "target"
    assert lines[-1]["samples"] < SAMPLES
    # The first line that meets the target is the last: on a recomputed correction, the batch
    # estimate of the samples so far.
    assert all(max(line["contacts"][0]["std"]) > target for line in lines[:-1])
    final = lines[-1]["contacts"][0]
    assert max(final["std"]) <= target
    assert final["bias_corrected"] is True and final["bias_samples"] == lines[-1]["samples"]
    head = "".join(case["text"].splitlines(keepends=True)[: lines[-1]["samples"] + 1])
    batch = _batch_of_text(run_cli, case, head)
    np.testing.assert_allclose(final["position"], batch["position"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(final["std"], batch["std"], rtol=1e-6)


def test_input_that_ends_before_the_target_exits_3(run_cli, case):
    result = run_cli("estimate", "--follow", "-", "-g", case["geometry"], "--contact",
                     "forearm_edge", "--until-std", "1e-7", stdin=case["text"])
    assert result.exit_code == 3, result
    assert _lines(result.stdout)[-1]["stopped"] == "eof"
    assert "lcest: quality gate failed: the input ended first; <stdin>: forearm_edge: largest " \
           "std" in result.stderr
    assert "exceeds --until-std 0.0001 mm" in result.stderr


def test_timeout_on_a_file_that_stops_growing(run_cli, case, tmp_path):
    path = tmp_path / "quiet.csv"
    path.write_text(case["text"])
    begin = time.monotonic()
    result = run_cli("estimate", "--follow", path, "-g", case["geometry"], "--contact",
                     "forearm_edge", "--timeout", "0.3", "--poll", "0.02")
    assert result.exit_code == 0, result
    assert time.monotonic() - begin >= 0.3
    assert _lines(result.stdout)[-1]["stopped"] == "timeout"


def test_timeout_before_the_target_exits_3(run_cli, case, tmp_path):
    path = tmp_path / "quiet.csv"
    path.write_text(case["text"])
    result = run_cli("estimate", "--follow", path, "-g", case["geometry"], "--contact",
                     "forearm_edge", "--timeout", "0.2", "--poll", "0.02", "--until-std", "1e-9")
    assert result.exit_code == 3, result
    assert "the timeout passed first" in result.stderr


def test_truncated_file_is_one_error_line_exit_1(run_cli, case, tmp_path):
    path = tmp_path / "truncated.csv"
    path.write_text(case["text"])

    def truncate() -> None:
        time.sleep(0.4)
        with path.open("r+b") as handle:
            handle.truncate(200)

    result = _follow_while(run_cli, truncate, path, "-g", case["geometry"], "--contact",
                           "forearm_edge", "--timeout", "10", "--poll", "0.01")
    assert result.exit_code == 1, result
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1
    assert lines[0].startswith(f"lcest: error: {path}: the file shrank from ")
    assert "Traceback" not in result.stderr


def test_partial_lines_written_slowly_give_the_batch_answer(run_cli, case, tmp_path):
    data = case["text"].encode()
    path = tmp_path / "slow.csv"
    path.write_bytes(data[:1000] + data[1000:1010])  # ends inside a line

    def finish() -> None:
        time.sleep(0.3)
        with path.open("ab") as handle:
            handle.write(data[1010:])

    result = _follow_while(run_cli, finish, path, "-g", case["geometry"], "--contact",
                           "forearm_edge", "--timeout", "1", "--poll", "0.01")
    assert result.exit_code == 0, result
    final = _lines(result.stdout)[-1]
    assert final["samples"] == SAMPLES and final["dropped"]["stale"] == 0
    batch = _batch(run_cli, case, case["csv"])
    np.testing.assert_allclose(final["contacts"][0]["position"], batch["position"], atol=1e-9)


def test_nonlinear_contact_is_refused(run_cli, case):
    result = run_cli("estimate", "--follow", "-", "-g", case["geometry"], stdin=case["text"])
    assert result.exit_code == 1, result
    assert "lcest: error:" in result.stderr and "forearm_capsule (capsule against point)" in \
        result.stderr
    assert result.stderr.count("\n") == 1


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--every", "5"), "only apply with --follow"),
        (("--follow", "--json"), "--json cannot be combined with --follow"),
        (("--follow", "--start", "1"), "--start cannot be combined with --follow"),
        (("--follow", "--every", "5", "--every-s", "1"), "exclusive"),
        (("--follow", "--every", "0"), "0 is not in the range"),
    ],
)
def test_usage_errors_exit_2(run_cli, case, args, message):
    result = run_cli("estimate", case["csv"], "-g", case["geometry"], *args)
    assert result.exit_code == 2, result
    assert message in result.stderr


def test_two_sources_are_a_usage_error(run_cli, case):
    result = run_cli("estimate", "--follow", case["csv"], case["mcap"], "-g", case["geometry"])
    assert result.exit_code == 2 and "one SOURCE" in result.stderr


def test_real_pipe_from_another_process(case):
    """The real entry point reading a real OS pipe (select + os.read path), not an in-memory one."""
    producer = subprocess.Popen(
        [sys.executable, "-c", "import sys; sys.stdout.write(open(sys.argv[1]).read())",
         str(case["csv"])],
        stdout=subprocess.PIPE,
    )
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    consumer = subprocess.run(
        [sys.executable, "-m", "lcest.cli.main", "estimate", "--follow", "-", "-g",
         str(case["geometry"]), "--contact", "forearm_edge", "--every", "1000"],
        stdin=producer.stdout, capture_output=True, text=True, env=env, timeout=120, check=False,
        # Not the checkout: its lcest/ folder would shadow the installed package (CI installs it).
        cwd=case["csv"].parent,
    )
    assert producer.stdout is not None
    producer.stdout.close()
    producer.wait()
    assert consumer.returncode == 0, consumer.stderr
    lines = _lines(consumer.stdout)
    assert [line["samples"] for line in lines] == [1000, 2000, 2000]
    assert lines[-1]["stopped"] == "eof"
