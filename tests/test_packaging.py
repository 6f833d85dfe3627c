"""The install lists every package of the source tree (a plain `pip install .` installs only what
pyproject.toml names: a new subpackage left out works in an editable checkout and fails after
a real install)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    tomllib = pytest.importorskip("tomli")

REPO = Path(__file__).resolve().parents[1]


def test_every_package_folder_is_installed() -> None:
    config = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(config["packages"])
    folders = {name: REPO / path for name, path in config["package-dir"].items()}
    found = set()
    for name, folder in folders.items():
        for init in folder.rglob("__init__.py"):
            relative = init.parent.relative_to(folder).parts
            if "__pycache__" in relative:
                continue
            found.add(".".join((name, *relative)))
    missing = sorted(found - listed)
    assert not missing, f"packages with an __init__.py that pyproject.toml does not install: {missing}"
