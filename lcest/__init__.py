"""lcest: contact location and link-geometry calibration from logged joint angles.

The library is importable without the CLI.  Heavy modules (pinocchio, coal, matplotlib) are
imported only by the functions that need them.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

# A library logs and leaves the handling to its user: without a handler of theirs, nothing shows.
logging.getLogger(__name__).addHandler(logging.NullHandler())

__all__ = [
    "JointLog", "LcestError", "__version__", "estimate_log", "estimate_many", "load_geometry",
    "read_log",
]

if TYPE_CHECKING:
    from lcest.errors import LcestError
    from lcest.estimate import estimate_log, estimate_many
    from lcest.formats import read_log
    from lcest.geometry import load_geometry
    from lcest.jointlog import JointLog

_LAZY = {
    "JointLog": ("lcest.jointlog", "JointLog"),
    "LcestError": ("lcest.errors", "LcestError"),
    "read_log": ("lcest.formats", "read_log"),
    "estimate_log": ("lcest.estimate", "estimate_log"),
    "estimate_many": ("lcest.estimate", "estimate_many"),
    "load_geometry": ("lcest.geometry", "load_geometry"),
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'lcest' has no attribute {name!r}")
