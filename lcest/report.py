"""Text and JSON renderings of estimate results (the CLI prints what these return)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from lcest import units
from lcest.results import ContactEstimate, LogEstimate

if TYPE_CHECKING:
    from lcest.follow import FollowUpdate

#: Version of every JSON document lcest writes (the ``lcest`` key); a breaking change bumps it.
SCHEMA_VERSION = 1

#: From this many samples on, an estimate without errors-in-variables correction says so in the
#: table: on the PUMA forearm edge at 0.02 deg joint noise the bias reached ~0.5 std at 10k
#: samples (BENCHMARKS.md, Estimate).  Below, the note would only be noise.
UNCORRECTED_NOTE_SAMPLES = 10_000


def estimate_document(
    results: Sequence[LogEstimate],
    *,
    require_std: float | None = None,
    reasons: Sequence[str] | None = None,
) -> dict[str, Any]:
    """The estimate document (``--json``, ``-o REPORT.json``, a report folder's report.json):
    ``{"lcest": 1, "results": [...], "quality_gate": {"passed", "reasons"}}``.

    ``reasons`` are the quality gate's failures when the caller already has them; otherwise they
    are computed from ``results`` and ``require_std`` (`lcest.estimate.quality_failures`).
    Schema: ``lcest schema estimate`` (`lcest/schemas/estimate.json`).
    """
    if reasons is None:
        from lcest.estimate import quality_failures

        reasons = quality_failures(results, require_std)
    return {
        "lcest": SCHEMA_VERSION,
        "results": [r.to_json() for r in results],
        "quality_gate": {"passed": not reasons, "reasons": list(reasons)},
    }


def estimate_record(result: LogEstimate) -> dict[str, Any]:
    """One ``--jsonl`` line: a result of `estimate_document` with the ``lcest`` version key."""
    return {"lcest": SCHEMA_VERSION, **result.to_json()}


def follow_record(update: FollowUpdate) -> dict[str, Any]:
    """One ``--follow`` line: an update with the ``lcest`` version key."""
    return {"lcest": SCHEMA_VERSION, **update.to_json()}


def dumps(document: Any, *, indent: int | None = 2) -> str:
    """JSON text; non-finite numbers were already turned into null by the result classes."""
    return json.dumps(document, indent=indent, allow_nan=False)


def _is_length(name: str) -> bool:
    """Tangent-space parameters of planes and lines: ``offset``/``shift_k`` (m), ``tilt_k`` (rad)."""
    return not name.startswith("tilt")


def parameter_std_text(names: Sequence[str], std: Any) -> str:
    """A plane's or line's std by parameter, each in its unit: ``offset 0.012 mm, tilt_1 0.05
    deg, tilt_2 0.03 deg`` (lengths first)."""
    values = dict(zip(names, np.asarray(std, dtype=float), strict=True))
    order = [n for n in names if _is_length(n)] + [n for n in names if not _is_length(n)]
    return ", ".join(
        f"{n} {units.mm(values[n], significant=True)}" if _is_length(n)
        else f"{n} {units.rad_as_deg(values[n], significant=True)}"
        for n in order
    )


def weak_parts(contact: ContactEstimate) -> tuple[str, str]:
    """The least constrained direction and its std, as text.  A point: a world direction, std
    in mm.  A plane or line: a combination of its parameters (not a world direction), std in the
    unit of the parameter that dominates it."""
    if contact.position is not None:
        return (f"world direction {units.vector(contact.weak_direction, digits=2)}",
                units.mm(contact.weak_std))
    names = contact.parameter_names
    weights = np.abs(np.asarray(contact.weak_direction, dtype=float))
    text = f"combination {units.combination(contact.weak_direction, names)}"
    if not units.is_number(contact.weak_std) or not weights.size:
        return text, units.UNDETERMINED
    lead = int(np.argmax(weights))
    if weights[lead] < 0.95:  # no single unit: mixed metres and radians
        return text, f"{contact.weak_std:.3g} (m and rad mixed)"
    if _is_length(names[lead]):
        return text, units.mm(contact.weak_std, significant=True)
    return text, units.rad_as_deg(contact.weak_std, significant=True)


def weak_text(contact: ContactEstimate) -> str:
    """``weakest world direction (..), std 0.040 mm`` (see `weak_parts`): the direction the
    motion explored least, and the total std along it.  With an uncertain geometry the largest
    std can lie elsewhere (the geometry term has its own directions): the line says so."""
    direction, std = weak_parts(contact)
    text = f"weakest {direction} (least explored by the motion), std {std}"
    return text if contact.geometry_uncertainty == "exact" else text + " (noise and geometry)"


def format_contact(contact: ContactEstimate) -> list[str]:
    """Lines describing one contact estimate (lengths in mm, angles in deg)."""
    lines = [f"  {contact.name}: {contact.shape_type} on {contact.link} against an environment "
             f"{contact.environment}"]
    if contact.position is not None:
        lines.append(f"    position      {units.vector(contact.position, digits=5)} m (world)")
        stds = ", ".join(f"{'xyz'[i]} {units.mm(s)}" for i, s in enumerate(contact.std))
        lines.append(f"    std           {stds}")
    if contact.plane is not None:
        normal, offset = contact.plane
        lines.append(f"    plane         normal {units.vector(normal)}, offset {offset:+.4f} m")
    if contact.line is not None:
        point, direction = contact.line
        lines.append(f"    line          through {units.vector(point)} m along "
                     f"{units.vector(direction)}")
    if contact.plane is not None or contact.line is not None:
        lines.append(f"    std           "
                     f"{parameter_std_text(contact.parameter_names, contact.std)}")
    bound = bound_words(contact)
    if bound is not None:
        lines.append(f"    bound         {bound} (Cramer-Rao, joint noise only)")
    lines.extend(_geometry_lines(contact))
    lines.append(
        f"    residual      rms distance {units.mm(contact.rms_residual)}, sigma "
        f"{units.mm(contact.sigma)} per direction "
        f"({'given' if contact.sigma_source == 'given' else 'from residuals'}), "
        f"{contact.samples_used} samples"
        + (f", {contact.downweighted} down-weighted" if contact.downweighted else "")
    )
    lines.append(f"    condition     {units.number(contact.condition)}; {weak_text(contact)}")
    if contact.link_point is not None:
        lines.append(f"    link point    {units.vector(contact.link_point, digits=5)} m in {contact.link}")
    lines.append(f"    verdict       {contact.identifiability}")
    lines.extend(format_fit(contact))
    if contact.bias_note and (
        contact.bias_corrected or contact.samples_used >= UNCORRECTED_NOTE_SAMPLES
    ):
        lines.append(f"    bias          {contact.bias_note}")
    if not contact.converged:
        lines.append(f"    converged     NO: {contact.message}")
    if contact.impact is not None:
        lines.extend(contact.impact.lines())
    return lines


def bound_words(contact: ContactEstimate) -> str | None:
    """The Cramer-Rao bound on the std (``crlb_std``) in the std's words, e.g. ``x 0.050 mm,
    y 0.028 mm, z 0.0096 mm``; None when it was not computed."""
    bound = contact.crlb_std
    return None if bound is None else _std_words(contact, bound)


def _std_words(contact: ContactEstimate, stds: Any) -> str:
    """Per axis (point, mm) or per parameter (plane, line: offsets mm, tilts deg)."""
    if contact.position is not None:
        return ", ".join(f"{'xyz'[i]} {units.mm(s)}" for i, s in enumerate(stds))
    return parameter_std_text(contact.parameter_names, stds)


def _geometry_lines(contact: ContactEstimate) -> list[str]:
    """How the std splits into joint noise and the geometry's own uncertainty."""
    from lcest.geometry_std import GEOMETRY_EXACT, words

    if contact.geometry_uncertainty == GEOMETRY_EXACT:
        return ["    geometry      taken as exact (the geometry file states no prior and no "
                "covariance): the std covers the joint noise only"]
    lines = [f"    std noise     {_std_words(contact, contact.std_noise)}"]
    if contact.covariance_geometry is not None:
        lines.append(
            f"    std geometry  {_std_words(contact, contact.std_geometry)} "
            f"({words(contact.geometry_uncertainty)}: {', '.join(contact.geometry_parameters)})"
        )
    if contact.geometry_note:
        lines.append(f"    geometry      {contact.geometry_note}")
    return lines


def format_fit(contact: ContactEstimate) -> list[str]:
    """The misfit test's line (`lcest.fit`): its verdict, or that it was not run."""
    if contact.fit is None:
        return []
    return [f"    fit           {contact.fit.verdict()}"]


def format_estimates(results: Sequence[LogEstimate]) -> str:
    """The human table for ``lcest estimate`` (warnings: `estimate_warnings`)."""
    blocks = []
    for result in results:
        if result.error is not None:
            blocks.append(f"{result.log}\n  error: {result.error}")
            continue
        head = f"{result.log}  ({result.samples_used} samples"
        head += f", topic {result.topic})" if result.topic else ")"
        if result.episode is not None:
            span = result.episode
            head += (f"  episode {span.index} (group {span.group}): {span.start_s:.3f} to "
                     f"{span.end_s:.3f} s")
        lines = [head]
        for contact in result.contacts:
            lines.extend(format_contact(contact))
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def estimate_warnings(results: Sequence[LogEstimate]) -> list[str]:
    """The warnings of ``results``, one line each, prefixed by the log (text mode prints them on
    stderr; JSON carries them in each result's ``warnings``)."""
    return [f"{result.log}: {w}" for result in results for w in result.warnings]
