"""Result dataclasses that flow from the solvers to reports, plots and JSON."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from lcest import units

if TYPE_CHECKING:
    from lcest.errors import LcestError
    from lcest.fit import FitCheck
    from lcest.impact import ContactImpact

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ContactEstimate:
    """The estimated environment feature of one contact in one log (world frame, metres).

    Exactly one of ``position`` (environment point), ``plane`` (unit normal, offset: n.x = offset)
    or ``line`` (point, unit direction) is set, following ``environment``.

    ``covariance`` is the covariance of the reported parameters: for a point the 3x3 position
    covariance; for a plane and a line the covariance of ``parameter_names`` (local tangent-space
    parameters, see there).  ``std`` is per world axis for a point and per parameter otherwise.
    Both are the total: the log's joint noise (``std_noise``) and the geometry's own uncertainty
    (``covariance_geometry``, ``std_geometry``; `lcest.geometry_std`).
    ``identifiable`` is decided from the spread of the motion (eigenvalues of the normal matrix
    against the number of samples), not from the std; ``identifiability`` says why in words.
    """

    name: str
    link: str
    environment: str
    shape_type: str
    samples_used: int
    covariance: FloatArray
    std: FloatArray
    parameter_names: tuple[str, ...]
    rms_residual: float
    sigma: float
    sigma_source: str  # "given" | "residuals"
    condition: float  # lambda_max / lambda_min of the normal matrix
    eigenvalues: FloatArray  # of the normal matrix, ascending, divided by the samples used
    weak_direction: FloatArray  # unit world vector (or parameter-space vector) least constrained
    weak_std: float
    identifiable: bool
    identifiability: str  # plain-words verdict
    position: FloatArray | None = None
    plane: tuple[FloatArray, float] | None = None
    line: tuple[FloatArray, FloatArray] | None = None
    link_point: FloatArray | None = None  # contact point in the link frame (point contacts)
    downweighted: int = 0  # samples down-weighted by a robust loss
    converged: bool = True
    iterations: int = 0
    covariance_isotropic: FloatArray | None = None  # sigma^2 (J^T J)^-1, for comparison
    # the Cramer-Rao bound of the parameters (units of ``covariance``) for the joint noise alone
    # (the inverse Fisher information sum M_i^T Sigma_i^-1 M_i, lcest.weights); None when the
    # estimate was not weighted by the residual covariance
    covariance_bound: FloatArray | None = None
    residuals: FloatArray | None = None  # signed per-sample distances (m), when kept
    message: str = ""
    # errors-in-variables bias (joint noise through the kinematics, see lcest.eiv): the estimated
    # bias per axis/parameter (units of ``std``), None when it was not estimated; when
    # ``bias_corrected`` it was subtracted and its uncertainty (``bias_std``) is in ``covariance``
    bias: FloatArray | None = None
    bias_corrected: bool = False
    bias_std: FloatArray | None = None
    joint_noise: float | None = None  # rad: the revolute joints' noise std the bias used
    joint_noise_prismatic: float | None = None  # m: the prismatic joints' noise std the bias used
    bias_note: str = ""  # plain words: a large bias, or why it was not estimated
    # the misfit test of the residuals against the joint-noise model (lcest.fit); None when it
    # was not run (too few samples, or no configurations kept)
    fit: FitCheck | None = None
    impact: ContactImpact | None = None  # estimate --force: torques and force error (lcest.impact)
    # m: the rms spread of the swept points a plane or line verdict required (from the white
    # jitter of the residuals, lcest.common.spread_needed); None for other environments
    spread_needed: float | None = None
    # the geometry's own uncertainty (lcest.geometry_std): ``covariance`` and ``std`` include
    # ``covariance_geometry = J_g Sigma_g J_g^T`` (None: nothing added); ``geometry_uncertainty``
    # says where Sigma_g came from ("prior" | "calibrated" | "exact"), ``geometry_parameters``
    # names the shape parameters it covers, ``geometry_note`` what was not propagated
    covariance_geometry: FloatArray | None = None
    geometry_uncertainty: str = "exact"
    geometry_parameters: tuple[str, ...] = ()
    geometry_note: str = ""

    @property
    def std_geometry(self) -> FloatArray:
        """The geometry's share of the std (units of ``std``): zeros when taken as exact,
        infinite wherever ``std`` is."""
        if self.covariance_geometry is None:
            part = np.zeros_like(self.std)
        else:
            part = np.sqrt(np.clip(np.diag(self.covariance_geometry), 0.0, None))
        return np.where(np.isfinite(self.std), part, np.inf)

    @property
    def crlb_std(self) -> FloatArray | None:
        """The Cramer-Rao bound on the std (units of ``std``): joint noise only, without the
        geometry term or the bias correction's uncertainty; infinite wherever ``std`` is, None
        when not computed.  Beyond the first `lcest.linear.WEIGHT_EPOCH` samples the weights are
        held over `lcest.linear.WEIGHT_STRIDE` samples, and this is the bound of the model with
        each sample's residual covariance held likewise (docs/efficiency.md: within 1e-4 of the
        exact bound on smooth sweeps)."""
        if self.covariance_bound is None:
            return None
        with np.errstate(invalid="ignore"):
            part = np.sqrt(np.clip(np.diag(self.covariance_bound), 0.0, None))
        return np.where(np.isfinite(self.std), part, np.inf)

    @property
    def std_noise(self) -> FloatArray:
        """The std without the geometry term: joint noise and the bias correction's own
        uncertainty (units of ``std``), infinite wherever ``std`` is."""
        noise = self.covariance
        if self.covariance_geometry is not None:
            noise = self.covariance - self.covariance_geometry
        with np.errstate(invalid="ignore"):
            part = np.sqrt(np.clip(np.diag(noise), 0.0, None))
        return np.where(np.isfinite(self.std), part, np.inf)

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict in the contract's layout."""
        out: dict[str, Any] = {
            "name": self.name,
            "link": self.link,
            "environment": self.environment,
            "shape": self.shape_type,
        }
        if self.position is not None:
            out["position"] = _list(self.position)
        if self.plane is not None:
            out["plane"] = {"normal": _list(self.plane[0]), "offset": float(self.plane[1])}
        if self.line is not None:
            out["line"] = {"point": _list(self.line[0]), "direction": _list(self.line[1])}
        out.update(
            {
                "covariance": _list(self.covariance),
                "std": _list(self.std),
                "crlb_std": None if self.crlb_std is None else _list(self.crlb_std),
                "std_noise": _list(self.std_noise),
                "std_geometry": _list(self.std_geometry),
                "geometry_uncertainty": self.geometry_uncertainty,
                "geometry_parameters": list(self.geometry_parameters),
                "covariance_geometry": None
                if self.covariance_geometry is None
                else _list(self.covariance_geometry),
                "parameters": list(self.parameter_names),
                "rms_residual": float(self.rms_residual),
                "sigma": float(self.sigma),
                "sigma_source": self.sigma_source,
                "samples_used": int(self.samples_used),
                "condition": _finite_or_none(self.condition),
                "eigenvalues": _list(self.eigenvalues),
                "identifiable": bool(self.identifiable),
                "identifiability": self.identifiability,
                "weak_direction": _list(self.weak_direction),
                "weak_std": _finite_or_none(self.weak_std),
                "link_point": None if self.link_point is None else _list(self.link_point),
                "downweighted": int(self.downweighted),
                "converged": bool(self.converged),
            }
        )
        out["bias"] = None if self.bias is None else _list(self.bias)
        out["bias_corrected"] = bool(self.bias_corrected)
        if self.bias_std is not None:
            out["bias_std"] = _list(self.bias_std)
        if self.joint_noise is not None:
            out["joint_noise_deg"] = float(np.rad2deg(self.joint_noise))
        if self.joint_noise_prismatic is not None:
            out["joint_noise_mm"] = float(self.joint_noise_prismatic * 1e3)
        out["bias_note"] = self.bias_note or None
        out["geometry_note"] = self.geometry_note or None
        if self.message:
            out["message"] = self.message
        out["fit"] = None if self.fit is None else self.fit.to_json()
        if self.impact is not None:
            out["impact"] = self.impact.to_json()
        return out


@dataclass(frozen=True)
class EpisodeSpan:
    """Where a contact episode of a long log lies (`lcest.segment`): its number, its first and
    last sample's times (seconds from the first sample of the log, the clock of ``--start`` and
    ``--end``), its samples and the group of episodes at the same environment feature."""

    index: int
    start_s: float
    end_s: float
    samples: int
    group: int

    def to_json(self) -> dict[str, Any]:
        return {"index": self.index, "start": self.start_s, "end": self.end_s,
                "samples": self.samples, "group": self.group}


@dataclass(frozen=True)
class LogEstimate:
    """All contacts estimated from one log (or one episode of it, ``episode`` set)."""

    log: str
    topic: str | None
    samples_used: int
    contacts: tuple[ContactEstimate, ...]
    warnings: tuple[str, ...] = ()
    error: str | None = None  # set instead of contacts when the log failed (batch runs)
    #: The error itself, for a front end that names its settings its own way (not in JSON).
    failure: LcestError | None = field(default=None, compare=False, repr=False)
    episode: EpisodeSpan | None = None  # the episode estimated (estimate --segments auto)

    @property
    def identifiable(self) -> bool:
        return all(c.identifiable for c in self.contacts)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "log": self.log,
            "topic": self.topic,
            "samples_used": int(self.samples_used),
            "contacts": [c.to_json() for c in self.contacts],
            "warnings": list(self.warnings),
        }
        if self.error is not None:
            out["error"] = self.error
        if self.episode is not None:
            out["episode"] = self.episode.to_json()
        return out


_list = units.json_numbers
_finite_or_none = units.finite_or_none
