"""The public API of ``lcest`` (its ``__all__``) is documented in Google style."""

from __future__ import annotations

import inspect

import pytest

import lcest

FUNCTIONS = ["estimate_log", "estimate_many", "load_geometry", "read_log"]
CLASSES = ["JointLog", "LcestError"]


def test_every_exported_name_is_covered_here() -> None:
    assert set(lcest.__all__) == {*FUNCTIONS, *CLASSES, "__version__"}


@pytest.mark.parametrize("name", FUNCTIONS)
def test_functions_document_args_result_and_errors(name: str) -> None:
    function = getattr(lcest, name)
    doc = inspect.getdoc(function) or ""
    assert "\nArgs:\n" in doc and "\nRaises:\n" in doc, name
    assert "\nReturns:\n" in doc or "\nYields:\n" in doc, name
    for parameter in inspect.signature(function).parameters:
        assert f"\n    {parameter}: " in doc, (name, parameter)


@pytest.mark.parametrize("name", CLASSES)
def test_classes_document_their_fields_or_arguments(name: str) -> None:
    doc = inspect.getdoc(getattr(lcest, name)) or ""
    assert "\nAttributes:\n" in doc or "\nArgs:\n" in doc, name
