"""Text and JSON renderings of estimate results (the CLI prints what these return)."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from lcest.results import ContactEstimate, LogEstimate

#: From this many samples on, an estimate without errors-in-variables correction says so in the
#: table: on the PUMA forearm edge at 0.02 deg joint noise the bias reached ~0.5 std at 10k
#: samples (BENCHMARKS.md, Estimate).  Below, the note would only be noise.
UNCORRECTED_NOTE_SAMPLES = 10_000


def estimate_document(results: Sequence[LogEstimate]) -> dict[str, Any]:
    """The ``--json`` document: ``{"lcest": 1, "results": [...]}``."""
    return {"lcest": 1, "results": [r.to_json() for r in results]}


def dumps(document: Any, *, indent: int | None = 2) -> str:
    """JSON text; non-finite numbers were already turned into null by the result classes."""
    return json.dumps(document, indent=indent, allow_nan=False)


def _mm(value: float) -> str:
    return "undetermined" if not math.isfinite(value) else f"{value * 1000:.3f} mm"


def _vec(values: Any, fmt: str = "{:+.5f}") -> str:
    arr = np.asarray(values, dtype=float)
    return "(" + ", ".join("n/a" if not math.isfinite(v) else fmt.format(v) for v in arr) + ")"


def _direction_words(direction: Any) -> str:
    arr = np.asarray(direction, dtype=float)
    axis = int(np.argmax(np.abs(arr)))
    sign = "+" if arr[axis] >= 0 else "-"
    return f"{_vec(arr, '{:+.2f}')} (mostly {sign}{'xyz'[axis]})"


def format_contact(contact: ContactEstimate) -> list[str]:
    """Lines describing one contact estimate."""
    lines = [f"  {contact.name}: {contact.shape_type} on {contact.link} against an environment "
             f"{contact.environment}"]
    if contact.position is not None:
        lines.append(f"    position      {_vec(contact.position)} m (world)")
        stds = ", ".join(f"{'xyz'[i]} {_mm(s)}" for i, s in enumerate(contact.std))
        lines.append(f"    std           {stds}")
    if contact.plane is not None:
        normal, offset = contact.plane
        lines.append(f"    plane         normal {_vec(normal)}, offset {offset:+.5f} m")
    if contact.line is not None:
        point, direction = contact.line
        lines.append(f"    line          through {_vec(point)} m along {_vec(direction)}")
    if contact.plane is not None or contact.line is not None:
        stds = ", ".join(
            f"{name} {'undetermined' if not math.isfinite(s) else f'{s:.3g}'}"
            for name, s in zip(contact.parameter_names, contact.std)
        )
        lines.append(f"    std           {stds}")
    lines.append(
        f"    residual      rms distance {_mm(contact.rms_residual)}, sigma {_mm(contact.sigma)} "
        f"per direction ({'given' if contact.sigma_source == 'given' else 'from residuals'}), "
        f"{contact.samples_used} samples"
        + (f", {contact.downweighted} down-weighted" if contact.downweighted else "")
    )
    condition = "inf" if not math.isfinite(contact.condition) else f"{contact.condition:.3g}"
    lines.append(
        f"    condition     {condition}; weakest direction {_direction_words(contact.weak_direction)}"
        f", std {_mm(contact.weak_std)}"
    )
    if contact.link_point is not None:
        lines.append(f"    link point    {_vec(contact.link_point)} m in {contact.link}")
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


def format_fit(contact: ContactEstimate) -> list[str]:
    """The misfit test's line (`lcest.fit`): its verdict, or that it was not run."""
    if contact.fit is None:
        return []
    return [f"    fit           {contact.fit.verdict()}"]


def format_estimates(results: Sequence[LogEstimate]) -> str:
    """The human table for ``lcest estimate``."""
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
        lines.extend(f"  warning: {w}" for w in result.warnings)
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)
