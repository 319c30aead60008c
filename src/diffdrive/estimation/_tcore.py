"""Component-major batched kernels (internal).

Layout ("T-layout"): a stack of N vectors, public shape (N, n), is stored as (n, N); a stack
of matrices (N, p, q) as (p, q, N); sigma points (N, S, n) as (n, S, N). The member axis is
last, so every entry of every member is a contiguous row of length N and each kernel below is
a handful of long vector passes. numpy is several times slower on stacks of tiny matrices
with a trailing axis of length 2 or 3 (per-row loop overhead in matmul and broadcasting).

Shared matrices (the same for every member) are plain 2-D arrays (p, q); every kernel accepts
them in place of a (p, q, N) stack.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Relative eigenvalue floor (times the largest |eigenvalue|) used by the repair on top of
#: ``min_eig``: below a few ulps of the spectrum's scale, V diag(λ) Vᵀ would not reliably stay
#: positive definite.
REL_FLOOR = 64.0 * np.finfo(np.float64).eps
_MAX_ESCALATIONS = 6


class CovarianceError(FloatingPointError):
    """A covariance (or state) became non-finite or could not be repaired.

    Attributes
    ----------
    step : int or None
        Filter step at which it happened (``None`` outside a filter).
    member : int or None
        Index of the first offending batch member (``None`` if unknown / unbatched).
    reason : str
        The message without the location.
    """

    def __init__(self, message: str, step: int | None = None, member: int | None = None):
        where = []
        if step is not None:
            where.append(f"step {step}")
        if member is not None:
            where.append(f"member {member}")
        super().__init__(f"{message} (at {', '.join(where)})" if where else message)
        self.reason = message
        self.step = step
        self.member = member


# ----------------------------------------------------------------------------- layout


def vec_T(v: ArrayLike) -> Array:
    """(N, n) → contiguous (n, N)."""
    return np.ascontiguousarray(np.asarray(v, dtype=np.float64).T)


def mat_T(M: ArrayLike) -> Array:
    """(N, p, q) → contiguous (p, q, N); a shared (p, q) is returned as is."""
    a = np.asarray(M, dtype=np.float64)
    if a.ndim == 2:
        return a
    return np.ascontiguousarray(a.transpose(1, 2, 0))


def pts_T(s: ArrayLike) -> Array:
    """Sigma points (N, S, k) → contiguous (k, S, N); free if already such a view."""
    return np.ascontiguousarray(np.asarray(s, dtype=np.float64).transpose(2, 1, 0))


def pts_N(T: Array) -> Array:
    """(k, S, N) → the (N, S, k) view."""
    return T.transpose(2, 1, 0)


def mat_N(T: Array) -> Array:
    """(p, q, N) → the (N, p, q) view (a shared (p, q) is returned as is)."""
    return T if T.ndim == 2 else T.transpose(2, 0, 1)


def bcast(C: Array) -> Array:
    """A shared (p, q) as (p, q, 1) for broadcasting against (p, q, N)."""
    return C[:, :, None] if C.ndim == 2 else C


# ----------------------------------------------------------------------------- algebra


def _sub(A: Array, first: str, second: str) -> str:
    return first + second + ("n" if A.ndim == 3 else "")


def mm(A: Array, B: Array) -> Array:
    """A B for A: (p, q[, N]), B: (q, r[, N]) → (p, r[, N])."""
    out = "ij" + ("n" if A.ndim == 3 or B.ndim == 3 else "")
    return np.einsum(f"{_sub(A, 'i', 'k')},{_sub(B, 'k', 'j')}->{out}", A, B)


def mm_t(A: Array, B: Array) -> Array:
    """A Bᵀ for A: (p, q[, N]), B: (r, q[, N]) → (p, r[, N])."""
    out = "ij" + ("n" if A.ndim == 3 or B.ndim == 3 else "")
    return np.einsum(f"{_sub(A, 'i', 'k')},{_sub(B, 'j', 'k')}->{out}", A, B)


def mv(A: Array, v: Array) -> Array:
    """A v for A: (p, q[, N]), v: (q, N) → (p, N)."""
    if A.ndim == 2:
        return A @ v
    return np.einsum("ikn,kn->in", A, v)


def quad(v: Array, A: Array) -> Array:
    """vᵀ A v per member for v: (m, N), A: (m, m[, N]) → (N,)."""
    if A.ndim == 2:
        return np.einsum("in,in->n", v, A @ v)
    return np.einsum("in,ijn,jn->n", v, A, v)


def sym(A: Array) -> Array:
    """(A + Aᵀ)/2 of a (p, p[, N]) stack (new array)."""
    out = A + A.swapaxes(0, 1)
    out *= 0.5
    return out


def wouter_sym(D: Array, W: Array) -> Array:
    """Σₛ Wₛ dₛ dₛᵀ for D: (p, S, N) → (p, p, N), exactly symmetric."""
    p, S, N = D.shape
    out = np.empty((p, p, N))
    tmp = np.empty((S, N))
    for i in range(p):
        for j in range(i, p):
            np.multiply(D[i], D[j], out=tmp)
            np.matmul(W, tmp, out=out[i, j])
            if j != i:
                out[j, i] = out[i, j]
    return out


def wouter(A: Array, W: Array, B: Array) -> Array:
    """Σₛ Wₛ aₛ bₛᵀ for A: (p, S, N), B: (q, S, N) → (p, q, N)."""
    return np.einsum("isn,jsn->ijn", A * W[:, None], B)


# ----------------------------------------------------------------------------- checks


def check_finite(A: Array, what: str, step: int | None = None) -> None:
    """Raise :class:`CovarianceError` if any member (last axis) of A is non-finite."""
    if A.size <= 1024:  # small (few members): a direct test is cheaper than an errstate
        if np.isfinite(A).all():
            return
    else:
        with np.errstate(over="ignore", invalid="ignore"):
            if np.isfinite(np.sum(A)):  # fast path: a finite sum implies finite entries
                return
    finite = np.isfinite(A).reshape(-1, A.shape[-1]).all(axis=0)
    if not finite.all():
        member = int(np.flatnonzero(~finite)[0])
        raise CovarianceError(f"non-finite {what}", step=step, member=member)


# ----------------------------------------------------------------------------- Cholesky


def _chol_small(A: Array) -> tuple[Array, BoolArray]:
    """Closed-form lower Cholesky of A: (n, n, N), n <= 3; reads the lower triangle."""
    n, _, N = A.shape
    L = np.zeros((n, n, N))
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        d0 = A[0, 0]
        l00 = np.sqrt(d0, out=L[0, 0])
        ok = d0 > 0.0  # NaN compares False
        if n >= 2:
            l10 = np.divide(A[1, 0], l00, out=L[1, 0])
            d1 = A[1, 1] - l10 * l10
            l11 = np.sqrt(d1, out=L[1, 1])
            ok &= d1 > 0.0
            if n == 3:
                l20 = np.divide(A[2, 0], l00, out=L[2, 0])
                l21 = np.divide(A[2, 1] - l20 * l10, l11, out=L[2, 1])
                d2 = A[2, 2] - l20 * l20 - l21 * l21
                np.sqrt(d2, out=L[2, 2])
                ok &= d2 > 0.0
        ok &= np.isfinite(L[n - 1]).all(axis=0)  # overflow inside the factorisation
    return L, ok


def _chol_columns(A: Array) -> tuple[Array, BoolArray]:
    """Column-by-column lower Cholesky of A: (n, n, N), vectorised over N, with success mask.

    Used for n > 3 when LAPACK fails on the stack: it says *which* members failed.
    """
    n, _, N = A.shape
    L = np.zeros((n, n, N))
    ok = np.ones(N, dtype=bool)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        for j in range(n):
            d = A[j, j] - np.einsum("kn,kn->n", L[j, :j], L[j, :j])
            ok &= np.isfinite(d) & (d > 0.0)
            ljj = np.sqrt(np.where(ok, d, 1.0))
            L[j, j] = ljj
            if j + 1 < n:
                s = A[j + 1 :, j] - np.einsum("ikn,kn->in", L[j + 1 :, :j], L[j, :j])
                L[j + 1 :, j] = s / ljj
    return L, ok


def chol(A: Array) -> tuple[Array, BoolArray]:
    """Lower Cholesky of A: (n, n, N) with a per-member success mask (no repair)."""
    n = A.shape[0]
    if n <= 3:
        return _chol_small(A)
    try:
        L = np.linalg.cholesky(np.ascontiguousarray(A.transpose(2, 0, 1)))
    except np.linalg.LinAlgError:
        return _chol_columns(A)
    return np.ascontiguousarray(np.asarray(L, dtype=np.float64).transpose(1, 2, 0)), np.ones(
        A.shape[-1], dtype=bool
    )


def pd(A: Array) -> BoolArray:
    """Per-member numerical positive definiteness of A: (n, n, N)."""
    return chol(A)[1]


def eig_clip(A: Array, min_eig: float, step: int | None) -> Array:
    """Clip the eigenvalues of the symmetric members A: (n, n, M) to a floor.

    The floor is ``max(min_eig, 64·eps·max|λ|)``, raised 100-fold (a few times at most) for
    members that still fail Cholesky after reconstruction.
    """
    out = A.copy()
    todo = np.arange(A.shape[-1])
    scale = 1.0
    for _ in range(_MAX_ESCALATIONS):
        w, V = np.linalg.eigh(np.ascontiguousarray(A[..., todo].transpose(2, 0, 1)))
        floor = scale * np.maximum(min_eig, REL_FLOOR * np.abs(w).max(axis=1))
        w = np.maximum(w, floor[:, None])
        B = np.matmul(V * w[:, None, :], np.swapaxes(V, -1, -2)).transpose(1, 2, 0)
        B = sym(B)
        out[..., todo] = B
        ok = pd(B)
        if ok.all():
            return out
        todo = todo[~ok]
        scale *= 100.0
    raise CovarianceError("covariance could not be repaired", step=step, member=int(todo[0]))


def chol_repair(
    A: Array, step: int | None = None, min_eig: float = 1e-12, symmetric: bool = False
) -> tuple[Array, Array, BoolArray]:
    """Symmetrise, factorise and, where needed, repair a covariance stack A: (n, n, N).

    Returns ``(A_repaired, L, repaired)``: the symmetrised (and, for failed members,
    eigenvalue-clipped) covariance, its lower Cholesky factor (n, n, N) and the repair mask.
    ``symmetric=True`` skips the symmetrisation for input that is symmetric by construction.

    Raises
    ------
    CovarianceError
        Non-finite member (or irreparable).
    """
    check_finite(A, "covariance", step)
    As = A if symmetric else sym(A)
    L, ok = chol(As)
    bad = ~ok
    if bad.any():
        As = As.copy() if symmetric else As  # do not modify the caller's array
        fixed = eig_clip(As[..., bad], min_eig, step)
        As[..., bad] = fixed
        Lb, okb = chol(fixed)
        if not okb.all():  # pragma: no cover - eig_clip verified these
            raise CovarianceError("covariance could not be repaired", step=step)
        L[..., bad] = Lb
    return As, L, bad


def factor(A: Array, step: int | None = None, min_eig: float = 1e-12) -> tuple[Array, BoolArray]:
    """Lower Cholesky factor of A: (n, n, N), repairing members that are not PD.

    Reads only the lower triangle of members that factorise. Returns ``(L, repaired)``.
    """
    check_finite(A, "covariance", step)
    L, ok = chol(A)
    bad = ~ok
    if bad.any():
        fixed = eig_clip(sym(A[..., bad]), min_eig, step)
        Lb, okb = chol(fixed)
        if not okb.all():  # pragma: no cover - eig_clip verified these
            raise CovarianceError("covariance could not be repaired", step=step)
        L[..., bad] = Lb
    return L, bad


# ----------------------------------------------------------------------------- inverse


def _inv_small(A: Array) -> tuple[Array, Array, BoolArray]:
    """Closed-form inverse, determinant and PD test (Sylvester) of symmetric A: (m, m, N)."""
    m, _, N = A.shape
    out = np.empty((m, m, N))
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        if m == 1:
            det = A[0, 0].copy()
            np.divide(1.0, det, out=out[0, 0])
            ok = det > 0.0
        elif m == 2:
            a, b, d = A[0, 0], A[0, 1], A[1, 1]
            det = a * d - b * b
            r = 1.0 / det
            np.multiply(d, r, out=out[0, 0])
            np.multiply(a, r, out=out[1, 1])
            np.multiply(b, -r, out=out[0, 1])
            out[1, 0] = out[0, 1]
            ok = (a > 0.0) & (det > 0.0)
        else:
            a, b, c = A[0, 0], A[0, 1], A[0, 2]
            d, e, f = A[1, 1], A[1, 2], A[2, 2]
            c00 = d * f - e * e
            c01 = c * e - b * f
            c02 = b * e - c * d
            minor2 = a * d - b * b
            det = a * c00 + b * c01 + c * c02
            r = 1.0 / det
            np.multiply(c00, r, out=out[0, 0])
            np.multiply(a * f - c * c, r, out=out[1, 1])
            np.multiply(minor2, r, out=out[2, 2])
            np.multiply(c01, r, out=out[0, 1])
            np.multiply(c02, r, out=out[0, 2])
            np.multiply(b * c - a * e, r, out=out[1, 2])
            out[1, 0] = out[0, 1]
            out[2, 0] = out[0, 2]
            out[2, 1] = out[1, 2]
            ok = (a > 0.0) & (minor2 > 0.0) & (det > 0.0)
        ok &= np.isfinite(out).reshape(-1, N).all(axis=0)
    return out, det, ok


def inv(A: Array) -> tuple[Array, BoolArray]:
    """Inverse of symmetric A: (m, m, N) with a positive-definiteness mask."""
    if A.shape[0] <= 3:
        out, _, ok = _inv_small(A)
        return out, ok
    ok = pd(A)
    An = np.ascontiguousarray(A.transpose(2, 0, 1))
    out = np.zeros_like(An)
    if ok.any():
        out[ok] = np.linalg.inv(An[ok])
    return np.ascontiguousarray(out.transpose(1, 2, 0)), ok


def det(A: Array) -> Array:
    """Determinant of A: (m, m, N) → (N,)."""
    if A.shape[0] <= 3:
        return _inv_small(A)[1]
    return np.asarray(np.linalg.det(A.transpose(2, 0, 1)), dtype=np.float64)


def inv_repair(
    S: Array, step: int | None = None, min_eig: float = 1e-12, symmetric: bool = False
) -> tuple[Array, Array, BoolArray]:
    """Symmetrise S: (m, m, N), repair members that are not PD, and invert.

    Returns ``(S_repaired, S⁻¹, repaired)``; ``symmetric=True`` skips the symmetrisation.
    """
    check_finite(S, "innovation covariance", step)
    Ss = S if symmetric else sym(S)
    SI, ok = inv(Ss)
    bad = ~ok
    if bad.any():
        Ss = Ss.copy() if symmetric else Ss  # do not modify the caller's array
        fixed = eig_clip(Ss[..., bad], min_eig, step)
        Ss[..., bad] = fixed
        SI[..., bad] = inv(fixed)[0]
    return Ss, SI, bad


def solve(A: Array, B: Array) -> Array:
    """A⁻¹ B for symmetric PD A: (m, m, N), B: (m, k, N) (m <= 3 closed form)."""
    if A.shape[0] <= 3:
        return mm(_inv_small(A)[0], B)
    X = np.linalg.solve(A.transpose(2, 0, 1), B.transpose(2, 0, 1))
    return np.ascontiguousarray(np.asarray(X, dtype=np.float64).transpose(1, 2, 0))
