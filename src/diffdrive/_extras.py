"""Optional dependencies (``diffdrive[dask]``, ``diffdrive[tune]``): one clear line if missing."""

from __future__ import annotations

import importlib
from typing import Any


class MissingExtra(RuntimeError):
    """An optional dependency is not installed; the message says which extra to install."""


def require(module: str, extra: str) -> Any:
    """Import ``module`` or raise :class:`MissingExtra` with the one-line install hint."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise MissingExtra(f"{module} is not installed: pip install 'diffdrive[{extra}]'"
                           ) from None
