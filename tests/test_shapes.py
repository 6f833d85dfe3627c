"""Vector helpers of lcest/shapes.py: sign convention and perpendicular bases."""

from __future__ import annotations

import numpy as np
import pytest

from lcest.shapes import canonical_sign, perpendicular_basis, unit


def _directions(count: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    vectors = rng.normal(size=(count, 3))
    # the coordinate axes and their negatives are the edge cases of the helper-axis choice
    return np.vstack([vectors / np.linalg.norm(vectors, axis=1)[:, None], np.eye(3), -np.eye(3)])


def test_canonical_sign_makes_the_largest_component_positive() -> None:
    for vector in _directions(200, 1):
        fixed = canonical_sign(vector)
        assert np.array_equal(np.abs(fixed), np.abs(vector))
        assert fixed[np.argmax(np.abs(fixed))] > 0


@pytest.mark.parametrize("canonical", [False, True])
def test_perpendicular_basis_is_right_handed_and_orthonormal(canonical: bool) -> None:
    for vector in _directions(200, 2):
        e1, e2 = perpendicular_basis(vector, canonical=canonical)
        frame = np.column_stack([e1, e2, vector])
        np.testing.assert_allclose(frame.T @ frame, np.eye(3), atol=1e-12)
        assert np.linalg.det(frame) == pytest.approx(1.0, abs=1e-12)
        if canonical:
            assert e1[np.argmax(np.abs(e1))] > 0


def test_perpendicular_basis_signs_differ_only_by_the_canonical_flip() -> None:
    flipped = 0
    for vector in _directions(200, 3):
        raw = perpendicular_basis(vector)
        fixed = perpendicular_basis(vector, canonical=True)
        same = np.allclose(raw[0], fixed[0]) and np.allclose(raw[1], fixed[1])
        opposite = np.allclose(raw[0], -fixed[0]) and np.allclose(raw[1], -fixed[1])
        assert same or opposite
        flipped += opposite
    assert 0 < flipped < 206  # random directions need the flip sometimes, not always


def test_unit_scales_to_length_one() -> None:
    np.testing.assert_allclose(np.linalg.norm(unit(np.array([3.0, 4.0, 12.0]))), 1.0)
