"""LcestError speaks in library parameters (`Setting`); the CLI spells them as its flags."""

from __future__ import annotations

import ast
import pickle
import re
from pathlib import Path

import numpy as np
import pytest
from lcest.cli.options import cli_setting

from lcest.errors import (
    LcestError,
    LogReadError,
    Setting,
    TopicError,
    current_spelling,
    spell,
    spelling,
)
from lcest.jointlog import JointBatch, LogSource, normalise


def test_message_names_library_parameters_and_renders_cli_flags() -> None:
    exc = TopicError("two.bag", ["several JointState topics (/a, /b); pick one with ",
                                 Setting("topic")])
    assert str(exc) == "two.bag: several JointState topics (/a, /b); pick one with topic"
    assert exc.render(cli_setting) == "two.bag: several JointState topics (/a, /b); pick one with --topic"
    assert exc.settings == (Setting("topic"),)
    valued = LcestError(None, ["read it with ", Setting("angle_unit", "deg"), " or ",
                               Setting("start_s", 2.5), " s"])
    assert valued.message == 'read it with angle_unit="deg" or start_s=2.5 s'
    assert valued.render(cli_setting) == "read it with --angle-unit deg or --start 2.5 s"
    # a plain string message is unchanged, and still one line
    assert LcestError("f.csv", "bad\n  row").render(cli_setting) == "f.csv: bad row"


def test_settings_survive_pickling() -> None:
    # failed logs come back from worker processes: the settings must still render as flags
    exc = LogReadError("x.csv", ["every header stamp is zero; use ", Setting("time_source", "log")])
    back = pickle.loads(pickle.dumps(exc))
    assert type(back) is LogReadError and back.path == "x.csv" and back.parts == exc.parts
    assert back.render(cli_setting) == "x.csv: every header stamp is zero; use --time-source log"


def test_library_error_says_time_source_and_the_cli_says_the_flag() -> None:
    batch = JointBatch(names=("a", "b"), header_ns=np.zeros(3, dtype=np.int64),
                       log_ns=np.arange(3, dtype=np.int64) * 10**7, position=np.zeros((3, 2)))
    with pytest.raises(LogReadError) as info:
        normalise([batch], LogSource(path="zero.bag", format="rosbag1"), time_source="header")
    assert 'use time_source="log"' in str(info.value) and "--" not in str(info.value)
    assert info.value.render(cli_setting).endswith("use --time-source log")


#: Library packages whose messages must name library parameters, never CLI flags.
_LIBRARY = ("lcest", "formats", "calib")
SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"
_FLAG = re.compile(r"(?<![\w-])--[a-z][a-z-]*")


def _docstrings(tree: ast.AST) -> set[int]:
    """ids of the docstring constants of a module, class or function (they may name flags: they
    document the CLI that uses them)."""
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            first = node.body[0] if node.body else None
            if (isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant)
                    and isinstance(first.value.value, str)):
                found.add(id(first.value))
    return found


def flags_in_strings(source: str) -> list[tuple[int, str]]:
    """(line, flag) for every ``--flag`` in a string constant of ``source`` (f-string pieces
    included) that is not a docstring; comments are not string constants."""
    tree = ast.parse(source)
    skip = _docstrings(tree)
    return [(node.lineno, flag) for node in ast.walk(tree)
            if isinstance(node, ast.Constant) and isinstance(node.value, str)
            and id(node) not in skip for flag in _FLAG.findall(node.value)]


def test_the_scan_finds_flags_in_messages_but_not_in_docstrings_or_comments() -> None:
    source = ('"""Module for ``lcest estimate --follow``."""\n'
              "def f(x):\n"
              '    """Use --topic."""\n'
              "    # pick one with --topic\n"
              '    raise ValueError(f"pick {x} with --topic or " "--time-source log")\n')
    assert flags_in_strings(source) == [(5, "--topic"), (5, "--time-source")]


def test_library_messages_name_no_cli_flags() -> None:
    # messages name library parameters with errors.Setting (rendered by the CLI's cli_setting)
    root = Path(__file__).resolve().parents[1]
    found = []
    for package in _LIBRARY:
        for path in sorted((root / package).rglob("*.py")):
            found += [f"{path.relative_to(root)}:{line}: {flag}"
                      for line, flag in flags_in_strings(path.read_text(encoding="utf-8"))]
    assert not found, "library strings that spell CLI flags (use errors.Setting):\n" + "\n".join(found)


def test_plain_text_names_parameters_from_python_and_flags_under_the_cli() -> None:
    from lcest.jointlog import degrees_warning

    def warning() -> str | None:
        return degrees_warning(("joint1",), np.array([120.0]))

    assert spell("use ", Setting("time_source", "log")) == 'use time_source="log"'
    assert 'read it with angle_unit="deg"' in (warning() or "")
    with spelling(cli_setting):
        assert current_spelling() is cli_setting
        assert spell("use ", Setting("time_source", "log")) == "use --time-source log"
        assert "read it with --angle-unit deg" in (warning() or "")
    assert current_spelling() is str  # the block restores the library's spelling


def test_setting_values_keep_an_episode_start_to_the_microsecond() -> None:
    assert str(Setting("start_s", 12.345678)) == "start_s=12.345678"
    assert cli_setting(Setting("start_s", 12.345678)) == "--start 12.345678"
    assert cli_setting(Setting("end_s", 50.0)) == "--end 50"


def test_cli_prints_flags_where_the_library_says_parameters(tmp_path: Path, run_cli) -> None:
    from lcest.formats.writers import format_for_path

    with pytest.raises(LcestError) as info:
        format_for_path(tmp_path / "x.log")
    assert info.value.message.endswith("a folder name without suffix (ROS 2 bag) or fmt")
    out = run_cli("simulate", "--geometry", SAMPLES / "puma_true.yaml", "--truth",
                     SAMPLES / "puma_truth.yaml", "--session", "ref", "-o", tmp_path / "x.log")
    assert out.exit_code == 1 and out.stderr.strip().endswith(
        "a folder name without suffix (ROS 2 bag) or --format"), out.stderr


def test_worker_processes_spell_settings_as_the_cli_does(run_cli) -> None:
    # the CSV reader's topic note is made in an estimate worker process (--jobs 2)
    import json

    out = run_cli("estimate", SAMPLES / "puma_d.csv", SAMPLES / "puma_ref.csv", "--geometry",
                     SAMPLES / "puma_true.yaml", "--topic", "/joints", "--jobs", "2", "--json")
    assert out.exit_code in (0, 3), out.stderr
    warnings = [w for r in json.loads(out.stdout)["results"] for w in r["warnings"]]
    notes = [w for w in warnings if "CSV files have no topics" in w]
    assert len(notes) == 2 and all("--topic /joints was ignored" in w for w in notes), warnings
