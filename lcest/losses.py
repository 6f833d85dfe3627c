"""Robust losses: one registry for the estimate solvers and calibrate.

The losses are scipy's ``least_squares`` losses of ``z = (r / f_scale)^2``: ``linear`` (plain
least squares), ``huber`` and ``cauchy``.  The solvers that reweight (IRLS) need ``rho'(z)``,
the covariance needs ``rho'(z) + 2 z rho''(z)``; both are here, next to the list of names the
CLI offers and the check every entry point makes.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal, cast, get_args

from lcest.errors import SolverError

if TYPE_CHECKING:  # numpy is imported by the weights only: the CLI lists the names at start-up
    import numpy as np
    from numpy.typing import NDArray

    FloatArray = NDArray[np.float64]

Loss = Literal["linear", "huber", "cauchy"]

#: The loss names, in the order the CLI lists them.
LOSSES: tuple[str, ...] = get_args(Loss)


def check_loss(loss: str) -> Loss:
    """``loss`` when it is one of `LOSSES`; a `SolverError` naming the choices otherwise."""
    if loss not in LOSSES:
        raise SolverError(None, f"unknown loss {loss!r}; choose one of {', '.join(LOSSES)}")
    return cast(Loss, loss)


def loss_weights(residuals: FloatArray, loss: Loss, f_scale: float) -> FloatArray:
    """IRLS weights ``rho'(z)``, ``z = (r / f_scale)^2``, matching scipy's losses."""
    import numpy as np

    z = (np.asarray(residuals, dtype=np.float64) / f_scale) ** 2
    if loss == "huber":
        return np.where(z <= 1.0, 1.0, 1.0 / np.sqrt(np.maximum(z, 1.0)))
    if loss == "cauchy":
        return 1.0 / (1.0 + z)
    return np.ones_like(z)


def curvature_weights(residuals: FloatArray, loss: Loss, f_scale: float) -> FloatArray:
    """``rho'(z) + 2 z rho''(z)``, clipped at 0: how much a sample adds to the information.

    Zero for a Huber sample beyond the scale (its residual enters linearly: no curvature), and
    for a Cauchy sample beyond it; one for every sample with the plain loss.
    """
    import numpy as np

    z = (np.asarray(residuals, dtype=np.float64) / f_scale) ** 2
    if loss == "huber":
        return np.where(z <= 1.0, 1.0, 0.0)
    if loss == "cauchy":
        return np.clip((1.0 - z) / (1.0 + z) ** 2, 0.0, None)
    return np.ones_like(z)
