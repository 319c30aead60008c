"""Batched small-matrix linear algebra for the filters.

Every function accepts a single matrix ``(n, n)`` or a stack ``(N, n, n)`` of ``N``
independent matrices (one per robot) and returns the same layout. For ``n <= 3`` the
Cholesky factor, the inverse and the determinant are written out in closed form: on a stack
of 10 000 tiny matrices, a dozen long vector passes are several times cheaper than LAPACK's
per-matrix overhead (the kernels live in the internal ``_tcore`` module and work on a
component-major layout, see there).

"Positive definite" here means numerically positive definite: a Cholesky factorisation
succeeds with strictly positive pivots (for the inverse, all leading principal minors are
positive). A member that fails is *repaired* by clipping its eigenvalues to a floor (see
:func:`repair_covariance`); only non-finite input is irreparable and raises
:class:`CovarianceError`. A raw ``LinAlgError`` never escapes.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from diffdrive.estimation import _tcore as tc
from diffdrive.estimation._tcore import CovarianceError

__all__ = [
    "CovarianceError",
    "cholesky",
    "det_spd",
    "inv_spd",
    "is_positive_definite",
    "repair_covariance",
    "solve_spd",
    "symmetrize",
]

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


def _as_T(P: ArrayLike) -> tuple[Array, bool]:
    """(n, n) or (N, n, n) → ((n, n, N) contiguous, was_batched)."""
    A = np.asarray(P, dtype=np.float64)
    if A.ndim == 2:
        return np.ascontiguousarray(A[:, :, None]), False
    if A.ndim == 3:
        return tc.mat_T(A), True
    raise ValueError(f"expected a matrix (n, n) or a stack (N, n, n), got shape {A.shape}")


def _from_T(T: Array, batched: bool) -> Array:
    return np.ascontiguousarray(T.transpose(2, 0, 1)) if batched else T[:, :, 0].copy()


def _mask(m: BoolArray, batched: bool) -> BoolArray:
    return m if batched else m[0]  # type: ignore[return-value]


def symmetrize(P: ArrayLike) -> Array:
    """(P + Pᵀ)/2 for P: (n, n) or (N, n, n)."""
    A = np.asarray(P, dtype=np.float64)
    out = A + np.swapaxes(A, -1, -2)
    out *= 0.5
    return out


def is_positive_definite(P: ArrayLike) -> BoolArray:
    """Per-member numerical positive definiteness of P: (n, n) or (N, n, n) → () or (N,) bool."""
    T, batched = _as_T(P)
    return _mask(tc.pd(T), batched)


def repair_covariance(
    P: ArrayLike, min_eig: float = 1e-12, step: int | None = None
) -> tuple[Array, BoolArray]:
    """Symmetrise a covariance and repair members that are not positive definite.

    Parameters
    ----------
    P : (n, n) or (N, n, n)
        Covariance(s).
    min_eig : float
        Absolute eigenvalue floor for repaired members (a relative floor of 64·eps·max|λ|
        also applies so that the result is numerically positive definite).
    step : int, optional
        Filter step, reported in the error.

    Returns
    -------
    P_repaired : (n, n) or (N, n, n)
        (P + Pᵀ)/2, with eigenvalues clipped to the floor where the member was not positive
        definite (other members are only symmetrised).
    repaired : () or (N,) bool
        Which members were repaired.

    Raises
    ------
    CovarianceError
        If a member is non-finite.
    """
    T, batched = _as_T(P)
    As, _, bad = tc.chol_repair(T, step, min_eig)
    return _from_T(As, batched), _mask(bad, batched)


def cholesky(
    P: ArrayLike, step: int | None = None, min_eig: float = 1e-12
) -> tuple[Array, BoolArray]:
    """Lower Cholesky factor L (L Lᵀ = P) of P: (n, n) or (N, n, n), repairing on failure.

    Closed form for n <= 3, ``np.linalg.cholesky`` otherwise. Only the lower triangle of a
    member that factorises is read; a member that does not is symmetrised and repaired with
    :func:`repair_covariance` semantics, then factorised.

    Returns
    -------
    L : (n, n) or (N, n, n)
        Lower-triangular factors (of the repaired matrix where a repair happened).
    repaired : () or (N,) bool
        Which members needed a repair.

    Raises
    ------
    CovarianceError
        If a member is non-finite; the message names ``step``.
    """
    T, batched = _as_T(P)
    L, bad = tc.factor(T, step, min_eig)
    return _from_T(L, batched), _mask(bad, batched)


def inv_spd(S: ArrayLike) -> Array:
    """Inverse of symmetric positive definite S: (m, m) or (N, m, m).

    Closed form (adjugate over determinant, exactly symmetric output) for m <= 3,
    ``np.linalg.inv`` otherwise. No repair: see :func:`repair_covariance` first.
    """
    T, batched = _as_T(S)
    if T.shape[0] <= 3:
        out = tc._inv_small(T)[0]
    else:
        out = tc.mat_T(np.linalg.inv(T.transpose(2, 0, 1)))
    return _from_T(out, batched)


def det_spd(S: ArrayLike) -> Array:
    """Determinant of S: (m, m) or (N, m, m) → () or (N,); closed form for m <= 3."""
    T, batched = _as_T(S)
    d = tc.det(T)
    return d if batched else d[0]


def solve_spd(S: ArrayLike, B: ArrayLike) -> Array:
    """S⁻¹ B for symmetric positive definite S.

    Parameters
    ----------
    S : (m, m) or (N, m, m)
    B : (m,) / (m, k) for a single S, (N, m) / (N, m, k) for a stack.

    Returns
    -------
    X : same shape as B.

    Closed-form inverse for m <= 3, ``np.linalg.solve`` otherwise.
    """
    T, batched = _as_T(S)
    Bv = np.asarray(B, dtype=np.float64)
    vec = Bv.ndim == (2 if batched else 1)
    Bs = Bv if batched else Bv[None]
    if vec:
        Bs = Bs[..., None]
    X = tc.solve(T, tc.mat_T(Bs)).transpose(2, 0, 1)
    if vec:
        X = X[..., 0]
    return np.ascontiguousarray(X if batched else X[0])
