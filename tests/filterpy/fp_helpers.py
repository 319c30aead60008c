"""Shared helpers of the drop-in tests: run the same user code on FilterPy and on
diffdrive.filterpy, and compare every array they produce."""

from __future__ import annotations

from typing import Any

import numpy as np

TOL = 1e-10


def close(a: Any, b: Any, tol: float = TOL) -> None:
    """Same shape and |a − b| <= tol·max(1, |b|) entrywise (equal infinities match)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    assert a.shape == b.shape, (a.shape, b.shape)
    scale = np.maximum(1.0, np.abs(b))
    with np.errstate(invalid="ignore"):
        d = np.where(a == b, 0.0, np.abs(a - b) / scale)
    err = np.max(d) if a.size else 0.0
    assert err <= tol, f"relative difference {err:.3g} > {tol}"


def close_attrs(ours: Any, theirs: Any, names: str, tol: float = TOL) -> None:
    for name in names.split():
        try:
            close(getattr(ours, name), getattr(theirs, name), tol)
        except AssertionError as exc:
            raise AssertionError(f"{name}: {exc}") from None
