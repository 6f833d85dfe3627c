"""Every example of every ``--help`` runs as written (exit 0) inside a copy of sample_logs/.

The examples are parsed out of the help text itself, so an example edited into a placeholder
(``session.mcap``, ``robot.yaml``) fails here.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from lcest.cli.examples import HEADING

SAMPLES = Path(__file__).resolve().parents[2] / "sample_logs"


def _help(run_cli, *command: str) -> str:
    result = run_cli(*command, "--help")
    assert result.exit_code == 0, result
    return result.stdout


def _examples(text: str) -> list[str]:
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.strip() == HEADING)
    found = []
    for line in lines[start + 1:]:
        if not line.strip():
            break
        found.append(line.strip())
    return found


def _all_examples(run_cli) -> list[tuple[str, str]]:
    from lcest.cli.commands import ALL

    pairs = [("lcest", example) for example in _examples(_help(run_cli))]
    for command in ALL:
        assert command.name is not None
        examples = _examples(_help(run_cli, command.name))
        assert examples, f"lcest {command.name} --help has no examples"
        pairs.extend((command.name, example) for example in examples)
    return pairs


def test_every_command_has_examples_that_use_the_sample_files(run_cli) -> None:
    samples = {p.name for p in SAMPLES.iterdir()}
    for command, example in _all_examples(run_cli):
        words = shlex.split(example)
        assert words[0] == "lcest", example
        if command != "lcest":
            assert command in words, f"{command} --help shows another command: {example}"
        inputs = [w for w in words if w.startswith("puma")]
        assert inputs or "--help" in words or words[1] in ("demo", "schema"), example
        # every input it names exists among the samples (outputs are new names)
        for word in inputs:
            assert word.split("/")[0] in samples, f"{word} is not a sample file: {example}"


def test_every_help_example_runs_in_a_copy_of_the_samples(run_cli, tmp_path) -> None:
    folder = tmp_path / "sample_logs"
    shutil.copytree(SAMPLES, folder, ignore=shutil.ignore_patterns("__pycache__"))
    runner = f"{shlex.quote(sys.executable)} -m lcest.cli.main"
    failures = []
    for _, example in _all_examples(run_cli):
        # every lcest of the line (a && b) runs this checkout's lcest
        command = re.sub(r"(^|&&\s*|\|\s*|;\s*)lcest\b", lambda m: m.group(1) + runner, example)
        done = subprocess.run(command, shell=True, check=False, cwd=folder, capture_output=True,
                              text=True,
                              env={**os.environ, "PYTHONWARNINGS": "ignore"}, timeout=300)
        if done.returncode != 0:
            failures.append(f"{example}: exit {done.returncode}: {done.stderr.strip()[:300]}")
    assert not failures, "\n".join(failures)
    # what the examples promise to write is there
    for written in ("report.json", "calibrated.yaml", "sensing.png", "session.mcap",
                    "b.csv", "estimate.schema.json", "est.json"):
        assert (folder / written).exists(), written
    assert (folder / "demo-out").is_dir()


@pytest.mark.parametrize("placeholder", ["session.mcap", "robot.yaml", "s1.csv"])
def test_a_placeholder_example_would_be_caught(placeholder) -> None:
    text = f"Usage: x\n\n  {HEADING}\n    lcest estimate {placeholder} --geometry g.yaml\n"
    example = _examples(text)[0]
    samples = {p.name for p in SAMPLES.iterdir()}
    assert not any(w in samples for w in shlex.split(example)[2:])
