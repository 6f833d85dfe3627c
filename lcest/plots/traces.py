"""From logs (or estimate results) to `ContactTrace` objects, and true points from a truth file."""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lcest.plots.common import ContactTrace, FloatArray, downweighted_mask
from lcest.progress import tracked
from lcest.results import ContactEstimate
from lcest.shapes import ContactSpec

log = logging.getLogger(__name__)


def environment_params(estimate: ContactEstimate) -> Any:
    """The estimated environment feature in the form `lcest.solve.signed_distances` takes."""
    if estimate.position is not None:
        return np.asarray(estimate.position, dtype=np.float64)
    if estimate.plane is not None:
        return estimate.plane
    if estimate.line is not None:
        return estimate.line
    raise ValueError(f"contact {estimate.name} has no estimated environment feature")


def make_trace(
    log_path: str,
    spec: ContactSpec,
    estimate: ContactEstimate,
    *,
    times_s: FloatArray,
    rotations: FloatArray,
    translations: FloatArray,
    truth: FloatArray | None = None,
) -> ContactTrace:
    """A `ContactTrace`, taking residuals from the estimate or recomputing them from the poses."""
    if estimate.residuals is not None and len(estimate.residuals) == len(times_s):
        residuals = np.asarray(estimate.residuals, dtype=np.float64)
    else:
        from lcest.solve import signed_distances

        residuals = np.asarray(
            signed_distances(spec, rotations, translations, environment_params(estimate)),
            dtype=np.float64,
        )
    outliers = downweighted_mask(residuals, estimate.downweighted)
    return ContactTrace(log=log_path, contact=spec, estimate=estimate, times_s=times_s,
                        rotations=rotations, translations=translations, residuals=residuals,
                        outliers=outliers, truth=truth)


def traces_for_results(
    results: Sequence[Any],
    geometry: Any,
    options: Any,
    *,
    truths: Mapping[tuple[str, str], FloatArray] | None = None,
) -> list[ContactTrace]:
    """Re-read each estimated log and rebuild its poses and residuals for the figures.

    ``results`` are `LogEstimate` objects (failed logs, with ``error`` set, are skipped),
    ``options`` the `EstimateOptions` they were made with, ``truths`` maps (log, contact name)
    to a true environment point.
    """
    from lcest.estimate import link_poses, load_window

    traces: list[ContactTrace] = []
    for result in tracked(results, len(results), "re-reading logs for figures"):
        if result.error is not None or not result.contacts:
            continue
        joint_log = load_window(result.log, options)
        for estimate in result.contacts:
            spec = geometry.contact(estimate.name)
            rotations, translations = link_poses(joint_log, geometry, spec)
            truth = None if truths is None else truths.get((result.log, estimate.name))
            traces.append(make_trace(result.log, spec, estimate, times_s=joint_log.times_s,
                                     rotations=rotations, translations=translations, truth=truth))
    return traces


def traces_for_logs(
    logs: Sequence[str],
    geometry: Any,
    options: Any,
    *,
    truths: Mapping[tuple[str, str], FloatArray] | None = None,
) -> tuple[list[Any], list[ContactTrace]]:
    """Estimate each log (residuals kept) and build its traces: (log estimates, traces)."""
    from dataclasses import replace

    from lcest.estimate import estimate_joint_log, link_poses, load_window
    from lcest.results import LogEstimate

    options = replace(options, keep_residuals=True)
    results: list[Any] = []
    traces: list[ContactTrace] = []
    for path in tracked(logs, len(logs), "reading logs"):
        joint_log = load_window(path, options)
        result = estimate_joint_log(joint_log, geometry, options)
        result = LogEstimate(log=path, topic=result.topic, samples_used=result.samples_used,
                             contacts=result.contacts, warnings=result.warnings)
        results.append(result)
        for estimate in result.contacts:
            spec = geometry.contact(estimate.name)
            rotations, translations = link_poses(joint_log, geometry, spec)
            truth = None if truths is None else truths.get((path, estimate.name))
            traces.append(make_trace(path, spec, estimate, times_s=joint_log.times_s,
                                     rotations=rotations, translations=translations, truth=truth))
    return results, traces


def truth_points(
    truth_path: str | os.PathLike[str], logs: Sequence[str], geometry: Any
) -> dict[tuple[str, str], FloatArray]:
    """True environment points per (log, contact) from a `lcest simulate` truth file.

    A log gets the session that lists its file name under ``logs:``, else the session named like
    its file (``armrest_a.csv`` -> session ``armrest_a``); a truth file with a single session
    applies to every log.  Sessions whose feature is a
    ``touch`` (placed at the start configuration) are resolved by simulating two noise-free
    samples.  Plane and line truths are not drawn (only points have a marker).
    """
    from lcest.simulate import SimulationOptions, load_truth, simulate

    truth = load_truth(truth_path)
    by_name = {s.name: s for s in truth.sessions}
    by_file = {Path(f).name.rstrip("/"): s for s in truth.sessions for f in s.logs}
    found: dict[tuple[str, str], FloatArray] = {}
    for log_path in logs:
        file_name = Path(log_path).name
        stem = file_name.split(".")[0]
        session = by_file.get(file_name) or by_name.get(stem)
        if session is None and len(truth.sessions) == 1:
            session = truth.sessions[0]
        if session is None:
            log.warning("%s: no session named %r in %s (sessions: %s); no truth drawn",
                        log_path, stem, truth_path, ", ".join(by_name))
            continue
        contact = session.contact or geometry.contacts[0].name
        environment = session.environment
        if environment is None:
            environment = simulate(geometry, truth, SimulationOptions(samples=2, noise_deg=0.0),
                                   session=session.name).environment
        if environment.kind == "point" and environment.point is not None:
            found[(log_path, contact)] = np.asarray(environment.point, dtype=np.float64)
    return found


