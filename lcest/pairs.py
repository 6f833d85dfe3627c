"""The registry of contact pairs: every shape against every environment, how it is solved or why it
is not.

A pair is solved in closed form from running sums (`lcest.linear`), by trust-region least
squares (`lcest.nonlinear`), or not at all, with the reason the user reads.  Adding a pair means
one entry here and its solver; `lcest.linear.is_linear`, `lcest.nonlinear.is_nonlinear` and
`lcest.solve.solve_contact` read this table.  Pure Python: no numpy, so any layer may import it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

#: How a pair is solved: ``closed form`` (`lcest.linear`), ``least squares`` (`lcest.nonlinear`) or
#: not at all (None).
Solver = Literal["closed form", "least squares"]


@dataclass(frozen=True)
class Pair:
    """One shape type against one environment, its solver (None: unsupported) and, when
    unsupported, why."""

    shape: str
    environment: str
    solver: Solver | None
    why_unsupported: str = ""

    @property
    def name(self) -> str:
        """``shape-environment``, as messages list pairs."""
        return f"{self.shape}-{self.environment}"


_SOLIDS_TO_LINE = "solid-to-line distances are not implemented"

#: Every shape type (`lcest.shapes.SHAPE_TYPES`) against every environment
#: (`lcest.shapes.ENVIRONMENTS`).
PAIRS: dict[tuple[str, str], Pair] = {
    (p.shape, p.environment): p
    for p in (
        Pair("edge", "point", "closed form"),
        Pair("face", "point", "closed form"),
        Pair("point", "point", "closed form"),
        Pair("point", "plane", "closed form"),
        Pair("point", "line", "closed form"),
        Pair("sphere", "plane", "closed form"),
        Pair("sphere", "point", "least squares"),
        Pair("capsule", "point", "least squares"),
        Pair("box", "point", "least squares"),
        Pair("mesh", "point", "least squares"),
        Pair("capsule", "plane", "least squares"),
        Pair("box", "plane", "least squares"),
        Pair("mesh", "plane", "least squares"),
        Pair("edge", "line", "least squares"),
        Pair("face", "plane", None,
             "a face pressed on a plane only says they are parallel; the contact has no location"),
        Pair("face", "line", None,
             "a line touching an infinite face lies in it; the contact has no location along the "
             "face"),
        Pair("edge", "plane", None,
             "an infinite edge touching a plane lies in it; model the touching end as a point or "
             "a capsule"),
        Pair("sphere", "line", None,
             "the sphere-line (cylinder) fit is not implemented; use a point environment if the "
             "contact stays at one point of the line"),
        Pair("capsule", "line", None, _SOLIDS_TO_LINE),
        Pair("box", "line", None, _SOLIDS_TO_LINE),
        Pair("mesh", "line", None, _SOLIDS_TO_LINE),
    )
}


def _solved_by(solver: Solver) -> frozenset[tuple[str, str]]:
    return frozenset(key for key, pair in PAIRS.items() if pair.solver == solver)


#: (shape, environment) pairs solved in closed form (`lcest.linear`).
LINEAR_PAIRS: frozenset[tuple[str, str]] = _solved_by("closed form")
#: (shape, environment) pairs solved by nonlinear least squares (`lcest.nonlinear`).
NONLINEAR_PAIRS: frozenset[tuple[str, str]] = _solved_by("least squares")


def solver_of(shape: str, environment: str) -> Solver | None:
    """How ``shape`` against ``environment`` is solved; None when it is not supported."""
    pair = PAIRS.get((shape, environment))
    return pair.solver if pair is not None else None


def why_unsupported(shape: str, environment: str) -> str:
    """Why ``shape`` against ``environment`` has no solver (for the error message)."""
    pair = PAIRS.get((shape, environment))
    return pair.why_unsupported if pair is not None and pair.why_unsupported else "no model for this pair"


def pair_names(solver: Solver | None = None) -> tuple[str, ...]:
    """``shape-environment`` names, sorted, of the pairs ``solver`` solves (None: every supported
    pair)."""
    keys = LINEAR_PAIRS | NONLINEAR_PAIRS if solver is None else _solved_by(solver)
    return tuple(sorted(f"{s}-{e}" for s, e in keys))
