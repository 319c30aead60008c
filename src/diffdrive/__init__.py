"""diffdrive: differential-drive robot simulation, estimation and control.

``import diffdrive as dd`` gives the top-level API (:mod:`diffdrive.api`): ``dd.load``,
``dd.simulate``, ``dd.montecarlo``, ``dd.compare``, ``dd.presets``. They are loaded on first
use, so ``import diffdrive`` stays light (no numba, no matplotlib).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

__all__ = ["MonteCarlo", "Result", "Scenario", "ScenarioError", "Variant", "__version__",
           "compare", "load", "montecarlo", "presets", "simulate"]
# the names of diffdrive.api served from here
_API = frozenset(__all__) - {"__version__"}

if TYPE_CHECKING:
    from diffdrive.api import (
        MonteCarlo,
        Result,
        Scenario,
        ScenarioError,
        Variant,
        compare,
        load,
        montecarlo,
        presets,
        simulate,
    )


def __getattr__(name: str) -> Any:
    if name in _API:
        import importlib

        value = getattr(importlib.import_module("diffdrive.api"), name)
        globals()[name] = value  # later look-ups skip this function
        return value
    raise AttributeError(f"module 'diffdrive' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
