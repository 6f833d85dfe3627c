"""The one place numbers become text or JSON: lengths in mm, angles in deg, vectors, undetermined.

Every text output (estimate's table, calibrate's summary, report.md/html, messages) formats its
numbers here, so a length is always millimetres with its unit, an angle always degrees, and a
value the data does not determine (non-finite or None) always reads ``undetermined`` in text and
is ``null`` in JSON (`finite_or_none`, `json_numbers`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

#: Text of a value the data does not determine (an infinite std, an undefined condition number).
UNDETERMINED = "undetermined"


def is_number(value: Any) -> bool:
    """A finite real number (not None, NaN or infinity)."""
    try:
        return value is not None and math.isfinite(float(value))
    except (TypeError, ValueError):
        return False


def finite_or_none(value: Any) -> float | None:
    """``float(value)`` when finite, else None (JSON's ``null``: undetermined)."""
    return float(value) if is_number(value) else None


def json_numbers(value: Any) -> Any:
    """A JSON-ready copy of a number or (nested) array: floats, non-finite values as None."""
    if value is None:
        return None
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        return finite_or_none(float(arr))
    return [json_numbers(v) for v in arr]


def tilt_deg(tangent: float) -> float:
    """The angle (deg) whose tangent is ``tangent``: a tangent-space tilt parameter in degrees.

    Non-finite stays infinite (an undetermined tilt)."""
    return math.degrees(math.atan(tangent)) if math.isfinite(tangent) else math.inf


def _significant(value: float, digits: int, sign: str) -> str:
    """``value`` to ``digits`` significant digits as ``%g`` prints it, but never in exponent
    form: 301 mm, not 3.01e+02 mm; 0.000123, not 1.23e-04."""
    if value == 0.0 or not math.isfinite(value):
        return f"{value:{sign}g}"
    decimals = max(digits - 1 - math.floor(math.log10(abs(value))), 0)
    text = f"{round(value, decimals):{sign}.{decimals}f}"
    return text.rstrip("0").rstrip(".") if "." in text else text


def mm(metres: Any, *, digits: int = 3, signed: bool = False, unit: bool = True,
       significant: bool = False) -> str:
    """A length given in metres as millimetres: ``0.040 mm`` (``digits`` decimals, or
    significant digits with ``significant``); ``undetermined`` when not finite or None."""
    if not is_number(metres):
        return UNDETERMINED
    value = float(metres) * 1000.0
    value = (value if significant else round(value, digits)) + 0.0  # no "-0.00"
    sign = "+" if signed else ""
    text = _significant(value, digits, sign) if significant else f"{value:{sign}.{digits}f}"
    return f"{text} mm" if unit else text


def deg(degrees: Any, *, digits: int = 3, signed: bool = False, unit: bool = True,
        significant: bool = False) -> str:
    """An angle given in degrees: ``1.150 deg``; ``undetermined`` when not finite or None."""
    if not is_number(degrees):
        return UNDETERMINED
    sign = "+" if signed else ""
    value = (float(degrees) if significant else round(float(degrees), digits)) + 0.0
    text = _significant(value, digits, sign) if significant else f"{value:{sign}.{digits}f}"
    return f"{text} deg" if unit else text


def rad_as_deg(radians: Any, **kwargs: Any) -> str:
    """An angle given in radians, printed in degrees (see `deg`)."""
    return deg(math.degrees(float(radians)) if is_number(radians) else None, **kwargs)


def number(value: Any, *, digits: int = 3) -> str:
    """A unitless number (a ratio, a condition number) to ``digits`` significant digits."""
    return f"{float(value):.{digits}g}" if is_number(value) else UNDETERMINED


def vector(values: Any, *, digits: int = 4, signed: bool = True) -> str:
    """``(+0.6601, -0.1951, +0.7120)``, rounded first so no ``-0.0000`` appears; ``undetermined``
    for a component that is not finite."""
    arr = np.asarray(values, dtype=np.float64).ravel()
    sign = "+" if signed else ""
    parts = [
        f"{float(np.round(v, digits)) + 0.0:{sign}.{digits}f}" if math.isfinite(v) else UNDETERMINED
        for v in arr
    ]
    return "(" + ", ".join(parts) + ")"


def mm_list(values: Sequence[float] | Any, *, digits: int = 3, significant: bool = True) -> str:
    """Several lengths (m) sharing one unit: ``0.0398, 0.00671 mm``."""
    parts = [mm(v, digits=digits, unit=False, significant=significant) for v in np.ravel(values)]
    return ", ".join(parts) + (" mm" if any(p != UNDETERMINED for p in parts) else "")


def deg_list(values: Sequence[float] | Any, *, digits: int = 3, significant: bool = True) -> str:
    """Several angles (deg) sharing one unit: ``0.05, 0.01 deg``."""
    parts = [deg(v, digits=digits, unit=False, significant=significant) for v in np.ravel(values)]
    return ", ".join(parts) + (" deg" if any(p != UNDETERMINED for p in parts) else "")


def combination(weights: Any, names: Sequence[str], *, digits: int = 2,
                threshold: float = 0.05) -> str:
    """A unit parameter-space direction in words: ``+0.98 tilt_1 -0.20 offset`` (components
    below ``threshold`` left out): what a weakest direction of a plane or line is, not a
    world direction."""
    arr = np.asarray(weights, dtype=np.float64).ravel()
    if arr.size and float(arr[int(np.argmax(np.abs(arr)))]) < 0:
        arr = -arr  # a direction's sign is arbitrary: lead with a positive weight
    terms = [
        f"{v:+.{digits}f} {name}" for v, name in zip(arr, names, strict=True)
        if math.isfinite(v) and abs(v) >= threshold
    ]
    return " ".join(terms) if terms else UNDETERMINED
