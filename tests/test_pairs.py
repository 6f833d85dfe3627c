"""The contact-pair registry: complete, consistent with the solvers that read it."""

from __future__ import annotations

import numpy as np

from lcest import pairs
from lcest.linear import is_linear
from lcest.nonlinear import is_nonlinear
from lcest.shapes import ENVIRONMENTS, SHAPE_TYPES, ContactSpec, Edge, Face, Point, Sphere


def test_every_shape_against_every_environment_has_one_entry():
    assert set(pairs.PAIRS) == {(s, e) for s in SHAPE_TYPES for e in ENVIRONMENTS}
    for (shape, environment), pair in pairs.PAIRS.items():
        assert (pair.shape, pair.environment) == (shape, environment)
        # a supported pair has no refusal text, an unsupported one says why
        assert (pair.solver is None) == bool(pair.why_unsupported), pair


def test_solver_sets_partition_the_supported_pairs():
    assert not pairs.LINEAR_PAIRS & pairs.NONLINEAR_PAIRS
    supported = {k for k, p in pairs.PAIRS.items() if p.solver is not None}
    assert supported == pairs.LINEAR_PAIRS | pairs.NONLINEAR_PAIRS
    assert pairs.pair_names() == tuple(sorted(f"{s}-{e}" for s, e in supported))
    assert ("edge", "point") in pairs.LINEAR_PAIRS and ("edge", "line") in pairs.NONLINEAR_PAIRS


def test_dispatchers_read_the_registry():
    shapes = {
        "edge": Edge(np.zeros(3), np.array([0.0, 0.0, 1.0])),
        "face": Face(np.zeros(3), np.array([0.0, 0.0, 1.0])),
        "point": Point(np.zeros(3)),
        "sphere": Sphere(np.zeros(3), 0.05),
    }
    for (shape_type, environment), pair in pairs.PAIRS.items():
        if shape_type not in shapes:
            continue
        spec = ContactSpec("c", "link3", shapes[shape_type], environment)
        assert is_linear(spec) == (pair.solver == "closed form"), pair
        assert is_nonlinear(spec) == (pair.solver == "least squares"), pair


def test_why_unsupported_falls_back_for_unknown_pairs():
    assert "parallel" in pairs.why_unsupported("face", "plane")
    assert pairs.why_unsupported("torus", "point") == "no model for this pair"
    assert pairs.solver_of("torus", "point") is None
    assert pairs.solver_of("mesh", "plane") == "least squares"
