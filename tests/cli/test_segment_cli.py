"""``lcest segment``, ``lcest estimate --segments auto`` and ``lcest plot --kind segments``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
PUMA = REPO / "sample_logs" / "puma_true.yaml"

TRUTH = """\
lcest: 1
rate_hz: 100
sessions:
  - name: long
    contact: forearm_edge
    episodes:
      - start: 1.0
        end: 7.0
        environment: {touch: {along: 0.25}}
        motion: {start: {joint1: 0.0, joint2: 0.3, joint3: -1.9}, sweep: {joint2: [-0.15, 0.15]},
                 solve: [joint3], cycles: 2}
        slip: {at: 4.0, shift: [0, 0, 0.02]}
      - start: 9.0
        end: 14.0
        environment: {touch: {along: 0.25}}
        motion: {start: {joint1: 0.5, joint2: 0.5, joint3: -2.2}, sweep: {joint2: [-0.15, 0.15]},
                 solve: [joint3], cycles: 2}
"""


@pytest.fixture(scope="module")
def long_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A CSV log simulated by the real ``lcest simulate`` from the truth above."""
    from lcest.cli.main import main

    folder = tmp_path_factory.mktemp("segment")
    (folder / "truth.yaml").write_text(TRUTH)
    log = folder / "long.csv"
    with pytest.raises(SystemExit) as exit_info:
        main(["simulate", "-g", str(PUMA), "-t", str(folder / "truth.yaml"), "-o", str(log),
              "--seed", "4", "-q"])
    assert exit_info.value.code in (0, None)
    return log


def test_simulate_summarises_the_episodes(run_cli, tmp_path):
    (tmp_path / "truth.yaml").write_text(TRUTH)
    result = run_cli("simulate", "-g", PUMA, "-t", tmp_path / "truth.yaml",
                     "-o", tmp_path / "a.csv")
    assert result.exit_code == 0, result
    assert "2 episodes" in result.stderr + result.stdout
    assert "slip at 4.000 s" in result.stderr + result.stdout


def test_segment_json_has_every_episode(run_cli, long_log):
    result = run_cli("segment", long_log, "-g", PUMA, "--json")
    assert result.exit_code == 0, result
    document = json.loads(result.stdout)
    (found,) = document["results"]
    assert found["contact"] == "forearm_edge" and found["sigma_source"] == "windows"
    episodes = found["episodes"]
    assert [e["index"] for e in episodes] == [0, 1, 2]
    # true contact: 1.0-4.0 s, 4.0-7.0 s (slip), 9.0-14.0 s; boundaries within 10 samples
    starts = [e["start"] for e in episodes]
    ends = [e["end"] + 0.01 for e in episodes]  # end is the last sample's time
    np.testing.assert_allclose(starts, [1.0, 4.0, 9.0], atol=0.1)
    np.testing.assert_allclose(ends, [4.0, 7.0, 14.0], atol=0.1)
    assert [e["group"] for e in episodes] == [0, 1, 2]
    assert [g["episodes"] for g in found["groups"]] == [[0], [1], [2]]
    for episode in episodes:
        assert episode["samples"] == episode["stop_index"] - episode["start_index"]
        assert episode["estimate"]["identifiable"] is True
        assert len(episode["estimate"]["position"]) == 3
    kinds = [s["kind"] for s in found["segments"]]
    assert kinds == ["free", "contact", "contact", "free", "contact", "free"]
    assert found["segments"][1]["episode"] == 0 and found["segments"][0]["episode"] is None


def test_segment_table_gives_the_estimate_windows(run_cli, long_log):
    result = run_cli("segment", long_log, "-g", PUMA)
    assert result.exit_code == 0, result
    assert "3 episodes in 3 groups" in result.stdout
    assert "episode 0: --start" in result.stdout and "free motion" in result.stdout
    assert "verdict       identifiable" in result.stdout


def test_episode_estimate_is_estimate_of_its_window(run_cli, long_log):
    """The printed --start/--end reproduce the episode's estimate exactly."""
    import re

    table = run_cli("segment", long_log, "-g", PUMA).stdout
    document = json.loads(run_cli("segment", long_log, "-g", PUMA, "--json").stdout)
    for episode, (start, end) in zip(document["results"][0]["episodes"],
                                     re.findall(r"--start (\S+) --end (\S+)", table),
                                     strict=True):
        alone = json.loads(run_cli("estimate", long_log, "-g", PUMA, "--start", start, "--end",
                                   end, "--json").stdout)["results"][0]
        assert alone["samples_used"] == episode["samples"]
        assert alone["contacts"][0]["position"] == pytest.approx(
            episode["estimate"]["position"], abs=1e-12)
        assert alone["contacts"][0]["std"] == pytest.approx(episode["estimate"]["std"],
                                                            rel=1e-9)


def test_estimate_segments_auto_gives_one_result_per_episode(run_cli, long_log):
    result = run_cli("estimate", long_log, "-g", PUMA, "--segments", "auto", "--json")
    assert result.exit_code == 0, result
    document = json.loads(result.stdout)
    segment = json.loads(run_cli("segment", long_log, "-g", PUMA, "--json").stdout)
    episodes = segment["results"][0]["episodes"]
    assert len(document["results"]) == len(episodes) == 3
    for result_json, episode in zip(document["results"], episodes, strict=True):
        assert result_json["episode"] == {k: episode[k] for k in
                                          ("index", "start", "end", "samples", "group")}
        assert result_json["samples_used"] == episode["samples"]
        assert result_json["contacts"][0]["position"] == episode["estimate"]["position"]
    assert document["quality_gate"]["passed"] is True
    table = run_cli("estimate", long_log, "-g", PUMA, "--segments", "auto")
    assert "episode 2 (group 2)" in table.stdout


def test_estimate_segments_auto_without_contact_fails_the_gate(run_cli, tmp_path):
    from lcest.formats.writers import write_log

    from lcest.geometry import load_geometry
    from lcest.simulate import free_motion

    geometry = load_geometry(PUMA)
    waypoints = [{"joint1": -0.5, "joint2": 0.2, "joint3": -2.0},
                 {"joint1": 0.6, "joint2": -0.3, "joint3": -1.5},
                 {"joint1": 0.1, "joint2": 0.5, "joint3": -2.3}]
    joint_log = free_motion(geometry, waypoints, 300, seed=2)
    log = tmp_path / "free.csv"
    write_log(log, joint_log.stamps_ns, joint_log.joint_names, joint_log.position, format="csv")
    result = run_cli("estimate", log, "-g", PUMA, "--segments", "auto", "--json")
    assert result.exit_code == 3, result
    document = json.loads(result.stdout)
    assert document["results"][0]["contacts"] == []
    assert "no contact episode found" in document["quality_gate"]["reasons"][0]
    plain = run_cli("segment", log, "-g", PUMA, "--json")
    assert plain.exit_code == 0 and json.loads(plain.stdout)["results"][0]["episodes"] == []


def test_contact_like_free_motion_is_no_episode_in_all_three_commands(run_cli, tmp_path):
    # seed 28 of the free-motion benchmark: one leg keeps the forearm edge within the noise of
    # one point; its residuals fail the misfit test, so with the true geometry (taken as exact)
    # segment, estimate --segments auto and plot --kind segments all see free motion only
    from lcest.formats.writers import write_log

    from lcest.geometry import load_geometry
    from lcest.simulate import free_motion
    from tests.conftest import free_waypoints

    joint_log = free_motion(load_geometry(PUMA), free_waypoints(28), 200, seed=28)
    log = tmp_path / "free.csv"
    write_log(log, joint_log.stamps_ns, joint_log.joint_names, joint_log.position, format="csv")
    segmented = run_cli("segment", log, "-g", PUMA, "--json")
    assert segmented.exit_code == 0, segmented
    (found,) = json.loads(segmented.stdout)["results"]
    assert found["episodes"] == [] and [s["kind"] for s in found["segments"]] == ["free"]
    (stretch,) = found["rejected"]
    assert stretch["statistic"] > 5 and found["misfit_decides"] is True
    assert any("not an episode" in w for w in found["warnings"])
    table = run_cli("segment", log, "-g", PUMA)
    assert "contact-like at" in table.stdout and "episode 0" not in table.stdout
    estimated = run_cli("estimate", log, "-g", PUMA, "--segments", "auto", "--json")
    assert estimated.exit_code == 3, estimated
    (result,) = json.loads(estimated.stdout)["results"]
    assert result["contacts"] == []
    assert any("not an episode" in w for w in result["warnings"])
    assert any("1 contact-like stretch failed the misfit test" in w for w in result["warnings"])
    figure = tmp_path / "segments.png"
    plotted = run_cli("plot", log, "-g", PUMA, "--kind", "segments", "-o", figure)
    assert plotted.exit_code == 0, plotted
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_segments_writes_a_figure(run_cli, long_log, tmp_path):
    figure = tmp_path / "segments.png"
    result = run_cli("plot", long_log, "-g", PUMA, "--kind", "segments", "-o", figure)
    assert result.exit_code == 0, result
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_segment_output_file(run_cli, long_log, tmp_path):
    out = tmp_path / "segments.json"
    result = run_cli("segment", long_log, "-g", PUMA, "-o", out, "--min-duration", "4")
    assert result.exit_code == 0, result
    document = json.loads(out.read_text())
    # the two 3 s halves of the slipping episode are shorter than 4 s now
    assert [e["samples"] for e in document["results"][0]["episodes"]] == [
        pytest.approx(500, abs=12)]
    assert document["results"][0]["min_samples"] == 400


@pytest.mark.parametrize(("args", "code", "words"), [
    (("--contact", "nope"), 1, "nope"),
    (("--min-duration", "-1"), 2, "--min-duration"),
    (("--start", "5", "--end", "2"), 2, "before --start"),
    (("--start", "500"), 1, "no samples between"),
])
def test_segment_bad_input(run_cli, long_log, args, code, words):
    result = run_cli("segment", long_log, "-g", PUMA, *args)
    assert result.exit_code == code, result
    assert words in result.stderr
    if code == 1:
        assert result.stderr.startswith("lcest: error: ") and result.stderr.count("\n") == 1


def test_segment_missing_log_is_one_error_line(run_cli, tmp_path):
    result = run_cli("segment", tmp_path / "none.csv", "-g", PUMA)
    assert result.exit_code == 1
    assert result.stderr.startswith("lcest: error: ") and "Traceback" not in result.stderr


@pytest.mark.parametrize(("args", "words"), [
    (("--min-duration", "2"), "--min-duration needs --segments auto"),
    (("--segments", "auto", "--follow"), "--segments does not work with --follow"),
])
def test_estimate_segment_usage_errors(run_cli, long_log, args, words):
    result = run_cli("estimate", long_log, "-g", PUMA, *args)
    assert result.exit_code == 2, result
    assert words in result.stderr
