"""The closed loop compiled with numba: scalar code per member, the batch looped inside.

The numpy engine (:func:`diffdrive.sim.engine.simulate`) is the reference. At N = 1 its cost is
numpy's per-call overhead (hundreds of tiny array operations per step); here one compiled call
runs a chunk of steps for every member, with the small dense algebra written out (3×3 Cholesky,
2×2 / 3×3 / 1×1 inverses in closed form, Jacobi for the rare eigenvalue repair) and no
allocation inside the step loop.

What stays in Python, shared with the numpy engine so that both see the same inputs:

- the reference, evaluated by ``Reference.__call__`` in the numpy engine's blocks of 1024
  steps and handed to the kernel chunk by chunk;
- the random numbers, drawn from the same per-member generators of :class:`NoiseStream` one
  chunk (N, steps, dim) at a time; the kernel consumes a chunk and returns, the state lives in
  preallocated arrays between calls;
- the initial conditions (``noise.initial``, ``EstimatorFeedback.start``) and the filter
  constants (Q, R, sigma-point weights), taken from the numpy feedback object itself;
- the reductions over the batch (envelope percentiles, the per-step NEES / NIS sums of the
  consistency extras), computed with the same numpy calls on per-step buffers the kernel
  fills.

Every operation follows the numpy code's formula and evaluation order, and the kernel's sin,
cos, atan2 and hypot are numpy's (both glibc's), so the true-state loop agrees with the numpy
engine to the last few bits (exp, which numpy vectorises, differs in the last bit now and
then). The estimated loop agrees to 1e-12 after one step; over a run with α = 1e-3 the UKF
weighs the sigma points' deviations by 1/(2(n + λ)) ≈ 1.7·10⁵, which magnifies any last-bit
difference (that exp, BLAS's summation order in numpy's small products) 10⁵-fold, and full
runs agree to ~1e-8 — as closely as the numpy engine agrees with itself between N = 1 and
N = 8. Here a member's result does not depend on N at all.

Members are independent, so large batches spread them over threads (``prange``); a member's
arithmetic is the same on any thread, so results are bit-identical to a serial run. One
deliberate difference: when a filter produces a non-finite value, the numpy engine catches a
batch-wide ``CovarianceError`` and leaves *every* member's estimate unchanged for that step;
here only that member is affected (it is stopped, with the same status and reason).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from diffdrive.scenario.schema import Scenario

if TYPE_CHECKING:
    from diffdrive.sim.engine import Result

_nb: Any
try:  # numba is optional: without it supports() is False and the numpy engine runs
    import numba as _nb
except ImportError:  # pragma: no cover - exercised only where numba is missing
    _nb = None

Array = NDArray[np.float64]
_F = TypeVar("_F", bound=Callable[..., Any])

HAVE_NUMBA = _nb is not None

# Batches at least this large run the member loop on all threads (see module docstring).
PARALLEL_MIN_MEMBERS = 64


def _jit(sig: str | None = None, parallel: bool = False,
         entry: bool = False) -> Callable[[_F], _F]:
    """``numba.njit`` with on-disk caching and numpy's float semantics (x/0 → inf, no raise).

    Helpers get an explicit signature: the scratch offsets are passed as constants, and
    without one numba would compile a version per constant (eight of some helpers). Only the
    ``entry`` points get the wrappers that make them callable from Python.
    """

    def deco(f: _F) -> _F:
        if _nb is None:
            return f
        opts: dict[str, Any] = {"cache": True, "error_model": "numpy", "parallel": parallel}
        if not entry:
            opts.update(no_cpython_wrapper=True, no_cfunc_wrapper=True)
        jit = _nb.njit(sig, **opts) if sig is not None else _nb.njit(**opts)
        return jit(f)  # type: ignore[no-any-return]

    return deco


# signature pieces
_WK = "float64[::1]"
_I = "int64"
_prange = range if _nb is None else _nb.prange

# ---------------------------------------------------------------------------------- layout
# Per-member float state sf[i, :]
_X, _Y, _TH, _V, _W, _VS = 0, 1, 2, 3, 4, 5  # true pose, velocity, shunting neuron
_XH = 6  # estimate x̂, ŷ, θ̂ (3)
_P = 9  # its covariance, row-major (9)
_VH = 18  # V̂ (2)
_PV = 20  # its covariance, row-major (4)
_NEES = 24  # NEES of the last recorded step
_SUMSQ, _PEAK, _FINAL, _MAXV, _MAXW, _MAXTAU = 25, 26, 27, 28, 29, 30  # Recorder
_VSMIN, _VSMAX, _V1PREV, _V1INC = 31, 32, 33, 34
_ESUMSQ, _EMAX, _ESUMTH, _ESUMNEES, _ESUMNIS = 35, 36, 37, 38, 39  # EstimatorFeedback
NF = 40
# Per-member int state si[i, :]
_ALIVE, _STATUS, _END, _REASON, _COUNT, _LASTUN, _NISCOUNT, _ECOUNT, _REPAIRS = range(9)
NI = 9
STATUSES = ("ok", "diverged", "left_arena")
REASONS = ("", "state not finite or unbounded", "robot outside the arena",
           "estimate not finite or unbounded")
# Float parameters prm[:]
(_DT, _HDT, _DT6, _C1, _C2, _C3, _A, _B, _D, _C4, _C5, _TWOB, _VMAX, _WMAX, _TAUMAX, _KLIN,
 _KROT, _MR, _IR, _L, _R, _TWOL, _WRMAX, _TQ, _SLIP, _AX0, _AX1, _AY0, _AY1, _ATOL, _SCALE,
 _SHEAD) = range(32)
_QKF, _BKF, _SENC, _SPOSE = 32, 36, 40, 42
NPRM = 45
# Int flags ipr[:]
(_KIN, _EXACT, _BIO, _EST, _POSEON, _HEADON, _PENC, _PPOSE, _PHEAD, _MID, _ARENA, _SLIPON,
 _WRLIM, _ENV, _T, _EKF, _DEC, _STREAM, _STUCKON) = range(19)
NIPR = 19

# Per-member scratch wk: one flat buffer (reference-counted array views per step would cost
# more than the arithmetic). A matrix at offset o is row-major with row stride 3 whatever its
# size, M[i, j] = wk[o + 3 i + j]; sigma points (7, 3) likewise; vectors wk[o + i].
_OA, _OL, _OSG, _OFG, _OD, _ODZ = 0, 9, 18, 39, 60, 81
_OM, _OZP, _OK, _OPXZ, _OSI, _OS1, _OSI1, _OL1 = 102, 105, 108, 117, 126, 135, 144, 153
_OF, _OFP = 162, 171
_OPHT, _OJS, _OJSI, _OJK, _OIKH, _OJM, _OKR, _OXN = 180, 189, 198, 207, 216, 225, 234, 243
_OLS, _OLP, _OL2 = 246, 255, 264
_OXW, _OPW, _OVW, _OPVW, _OQS, _OQR, _OZ, _OY = 273, 276, 285, 288, 297, 306, 315, 318
_OWM, _OWC = 321, 328  # sigma-point weights (7 each)
_OEW, _OEV, _OEB = 335, 338, 347  # eigen-decomposition of a repair
# constant matrices, copied from cm: I₂, R_enc, R_pose (symmetrised), R_head, I₃, H_heading,
# Q_slip
_CI2, _CRENC, _CRPOSE, _CRHEAD, _CI3, _CH1, _CQSLIP = 356, 365, 374, 383, 392, 401, 410
NCM = 63
SCRATCH = 419

# Mirrors of the numpy code's constants
DIVERGENCE_POSITION_M = 1e6  # engine
DIVERGENCE_VELOCITY = 1e6  # engine
DIVERGENCE_M = 1e6  # estimator_feedback
SETTLING_TOLERANCE_M = 0.05  # recorder
SMALL_TURN = 1e-4  # models.kinematics
MIN_EIG = 1e-12  # estimation._tcore repair floor
REL_FLOOR = 64.0 * float(np.finfo(np.float64).eps)
MAX_ESCALATIONS = 6
ARENA_ATOL = 1e-12  # WallMap.contains
TWO_PI = 2.0 * math.pi
INV_TWO_PI = 1.0 / TWO_PI
PI = math.pi


# ---------------------------------------------------------------------------- scalar helpers
@_jit("float64(float64)")
def _wrap_c(a: float) -> float:
    """control.wrap_angle: π − mod(π − a, 2π), numpy's mod (sign of the divisor)."""
    m = np.fmod(PI - a, TWO_PI)
    if m < 0.0:
        m += TWO_PI
    return PI - m


@_jit("float64(float64)")
def _wrap_a(x: float) -> float:
    """estimation.angles.wrap_angle: x + 2π ⌊(π − x)/2π⌋."""
    return np.floor((PI - x) * INV_TWO_PI) * TWO_PI + x


@_jit("float64(float64, float64)")
def _nmax(a: float, b: float) -> float:
    """np.maximum: NaN-propagating."""
    if a != a or b != b:
        return np.nan
    return a if a >= b else b


@_jit("float64(float64, float64)")
def _nmin(a: float, b: float) -> float:
    """np.minimum: NaN-propagating."""
    if a != a or b != b:
        return np.nan
    return a if a <= b else b


@_jit("float64(float64)")
def _pos(x: float) -> float:
    """np.maximum(x, 0.0)."""
    return x if (x >= 0.0 or x != x) else 0.0


@_jit("float64(float64, float64)")
def _clip(x: float, lim: float) -> float:
    """np.clip(x, −lim, lim); an infinite limit is a no-op, NaN stays NaN."""
    if x > lim:
        return lim
    if x < -lim:
        return -lim
    return x


@_jit(f"boolean({_WK}, {_I}, {_I}, {_I})")
def _finite(wk: Array, o: int, n: int, m: int) -> bool:
    """Every entry of the n × m matrix at offset o is finite."""
    for i in range(n):
        for j in range(m):
            if not np.isfinite(wk[o + 3 * i + j]):
                return False
    return True


# --------------------------------------------------------------------- small dense algebra
@_jit(f"boolean({_WK}, {_I}, {_I}, {_I})")
def _chol_ok(wk: Array, oA: int, oL: int, n: int) -> bool:
    """Lower Cholesky of the n × n (n ≤ 3) matrix at oA, reading its lower triangle, into oL.

    Same formulas as ``_tcore._chol_small``: False unless the pivots are positive and the
    last row is finite.
    """
    d0 = wk[oA]
    l00 = np.sqrt(d0)
    wk[oL] = l00
    if n == 1:
        return d0 > 0.0 and np.isfinite(l00)
    l10 = wk[oA + 3] / l00
    d1 = wk[oA + 4] - l10 * l10
    l11 = np.sqrt(d1)
    wk[oL + 1] = 0.0
    wk[oL + 3] = l10
    wk[oL + 4] = l11
    ok = d0 > 0.0 and d1 > 0.0
    if n == 2:
        return ok and np.isfinite(l10) and np.isfinite(l11)
    l20 = wk[oA + 6] / l00
    l21 = (wk[oA + 7] - l20 * l10) / l11
    d2 = wk[oA + 8] - l20 * l20 - l21 * l21
    l22 = np.sqrt(d2)
    wk[oL + 2] = 0.0
    wk[oL + 5] = 0.0
    wk[oL + 6] = l20
    wk[oL + 7] = l21
    wk[oL + 8] = l22
    return ok and d2 > 0.0 and np.isfinite(l20) and np.isfinite(l21) and np.isfinite(l22)


@_jit(f"boolean({_WK}, {_I}, {_I}, {_I})")
def _inv_ok(wk: Array, oA: int, oO: int, n: int) -> bool:
    """Closed-form inverse of the symmetric n × n (n ≤ 3) matrix at oA into oO.

    Same formulas as ``_tcore._inv_small``; False unless positive definite (Sylvester).
    """
    if n == 1:
        det = wk[oA]
        wk[oO] = 1.0 / det
        return det > 0.0 and np.isfinite(wk[oO])
    if n == 2:
        a, b, d = wk[oA], wk[oA + 1], wk[oA + 4]
        det = a * d - b * b
        r = 1.0 / det
        wk[oO] = d * r
        wk[oO + 4] = a * r
        wk[oO + 1] = b * -r
        wk[oO + 3] = wk[oO + 1]
        return a > 0.0 and det > 0.0 and _finite(wk, oO, 2, 2)
    a, b, c = wk[oA], wk[oA + 1], wk[oA + 2]
    d, e, f = wk[oA + 4], wk[oA + 5], wk[oA + 8]
    c00 = d * f - e * e
    c01 = c * e - b * f
    c02 = b * e - c * d
    minor2 = a * d - b * b
    det = a * c00 + b * c01 + c * c02
    r = 1.0 / det
    wk[oO] = c00 * r
    wk[oO + 4] = (a * f - c * c) * r
    wk[oO + 8] = minor2 * r
    wk[oO + 1] = c01 * r
    wk[oO + 2] = c02 * r
    wk[oO + 5] = (b * c - a * e) * r
    wk[oO + 3] = wk[oO + 1]
    wk[oO + 6] = wk[oO + 2]
    wk[oO + 7] = wk[oO + 5]
    return a > 0.0 and minor2 > 0.0 and det > 0.0 and _finite(wk, oO, 3, 3)


@_jit(f"void({_WK}, {_I}, {_I})")
def _sym(wk: Array, o: int, n: int) -> None:
    """(A + Aᵀ)/2 in place."""
    for i in range(n):
        for j in range(i, n):
            s = (wk[o + 3 * i + j] + wk[o + 3 * j + i]) * 0.5
            wk[o + 3 * i + j] = s
            wk[o + 3 * j + i] = s


@_jit(f"void({_WK}, {_I}, {_I})")
def _jacobi(wk: Array, oA: int, n: int) -> None:
    """Eigen-decomposition of the symmetric n × n matrix at oA by cyclic Jacobi rotations:
    eigenvalues into _OEW, eigenvectors (columns) into _OEV; the matrix is left untouched."""
    for i in range(n):
        for j in range(n):
            wk[_OEB + 3 * i + j] = wk[oA + 3 * i + j]
            wk[_OEV + 3 * i + j] = 1.0 if i == j else 0.0
    for _ in range(30):
        done = True
        for p in range(n - 1):
            for q in range(p + 1, n):
                apq = wk[_OEB + 3 * p + q]
                if abs(apq) < 1e-300:
                    continue
                done = False
                theta = (wk[_OEB + 4 * q] - wk[_OEB + 4 * p]) / (2.0 * apq)
                if abs(theta) > 1e150:
                    t = 0.5 / theta
                else:
                    t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
                    if theta < 0.0:
                        t = -t
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for k in range(n):  # B ← Jᵀ B J, V ← V J
                    bp = wk[_OEB + 3 * k + p]
                    bq = wk[_OEB + 3 * k + q]
                    wk[_OEB + 3 * k + p] = c * bp - s * bq
                    wk[_OEB + 3 * k + q] = s * bp + c * bq
                for k in range(n):
                    bp = wk[_OEB + 3 * p + k]
                    bq = wk[_OEB + 3 * q + k]
                    wk[_OEB + 3 * p + k] = c * bp - s * bq
                    wk[_OEB + 3 * q + k] = s * bp + c * bq
                for k in range(n):
                    vp = wk[_OEV + 3 * k + p]
                    vq = wk[_OEV + 3 * k + q]
                    wk[_OEV + 3 * k + p] = c * vp - s * vq
                    wk[_OEV + 3 * k + q] = s * vp + c * vq
        if done:
            break
    for i in range(n):
        wk[_OEW + i] = wk[_OEB + 4 * i]


@_jit(f"boolean({_WK}, {_I}, {_I}, {_I})")
def _eig_clip(wk: Array, oA: int, oL: int, n: int) -> bool:
    """Repair the symmetric matrix at oA in place as ``_tcore.eig_clip``; its factor into oL.

    Eigenvalues are clipped to max(1e-12, 64 ε max|λ|), the floor raised 100-fold (up to six
    times) until the reconstruction factorises. The eigen-decomposition is Jacobi's instead
    of LAPACK's (the same to rounding). False: irreparable.
    """
    _jacobi(wk, oA, n)
    big = 0.0
    for k in range(n):
        big = max(big, abs(wk[_OEW + k]))
    scale = 1.0
    for _ in range(MAX_ESCALATIONS):
        floor = scale * max(MIN_EIG, REL_FLOOR * big)
        for i in range(n):
            for j in range(n):
                acc = 0.0
                for k in range(n):
                    acc += wk[_OEV + 3 * i + k] * max(wk[_OEW + k], floor) * wk[_OEV + 3 * j + k]
                wk[oA + 3 * i + j] = acc
        _sym(wk, oA, n)
        if _chol_ok(wk, oA, oL, n):
            return True
        scale *= 100.0
    return False


@_jit(f"int64({_WK}, {_I}, {_I}, {_I}, boolean)")
def _chol_repair(wk: Array, oA: int, oL: int, n: int, symmetric: bool) -> int:
    """``_tcore.chol_repair`` on one member: −1 non-finite or irreparable, 1 repaired, 0 fine.

    The matrix at oA is symmetrised in place (unless ``symmetric``), repaired if not PD.
    """
    if not _finite(wk, oA, n, n):
        return -1
    if not symmetric:
        _sym(wk, oA, n)
    if _chol_ok(wk, oA, oL, n):
        return 0
    return 1 if _eig_clip(wk, oA, oL, n) else -1


@_jit(f"int64({_WK}, {_I}, {_I}, {_I}, {_I})")
def _inv_repair(wk: Array, oS: int, oSI: int, oL: int, n: int) -> int:
    """``_tcore.inv_repair`` of symmetric input on one member: −1 / 1 repaired / 0 fine."""
    if not _finite(wk, oS, n, n):
        return -1
    if _inv_ok(wk, oS, oSI, n):
        return 0
    if not _eig_clip(wk, oS, oL, n):
        return -1
    _inv_ok(wk, oS, oSI, n)
    return 1


@_jit(f"int64({_WK}, {_I}, float64)")
def _factor_scaled(wk: Array, oP: int, c: float) -> int:
    """Lower factor of c·P into _OL (``_tcore.factor``; c·P in _OA): −1 / 1 repaired / 0."""
    for i in range(9):
        wk[_OA + i] = c * wk[oP + i]
    if not _finite(wk, _OA, 3, 3):
        return -1
    if _chol_ok(wk, _OA, _OL, 3):
        return 0
    _sym(wk, _OA, 3)  # eig_clip(sym(c P))
    return 1 if _eig_clip(wk, _OA, _OL, 3) else -1


# --------------------------------------------------------------------------------- filters
@_jit(f"void({_WK})")
def _sigmas(wk: Array) -> None:
    """Merwe points of (x at _OXW, factor at _OL) into _OSG: x, x + L[:, k], x − L[:, k]."""
    for i in range(3):
        wk[_OSG + i] = wk[_OXW + i]
    for k in range(3):
        for i in range(3):
            wk[_OSG + 3 * (1 + k) + i] = wk[_OXW + i] + wk[_OL + 3 * i + k]
            wk[_OSG + 3 * (4 + k) + i] = wk[_OXW + i] - wk[_OL + 3 * i + k]


@_jit(f"void({_WK}, {_I}, {_I})")
def _pose_mean(wk: Array, oPts: int, oM: int) -> None:
    """circular_mean(2) of 7 points, centred on the first (``angles.circular_mean``):
    x₀ + Σₛ Wₛ (xₛ − x₀) for x, y and wrap(θ₀ + atan2(Σ Wₛ sin δₛ, 1 − Σ Wₛ (1 − cos δₛ)))."""
    x0 = wk[oPts]
    y0 = wk[oPts + 1]
    t0 = wk[oPts + 2]
    s0 = 0.0
    s1 = 0.0
    ss = 0.0
    sc = 0.0
    for s in range(1, 7):
        w = wk[_OWM + s]
        o = oPts + 3 * s
        s0 += (wk[o] - x0) * w
        s1 += (wk[o + 1] - y0) * w
        d = wk[o + 2] - t0
        ss += math.sin(d) * w
        sc += (1.0 - math.cos(d)) * w
    wk[oM] = x0 + s0
    wk[oM + 1] = y0 + s1
    wk[oM + 2] = _wrap_a(t0 + math.atan2(ss, 1.0 - sc))


@_jit(f"void({_WK}, {_I}, {_I}, {_I})")
def _resid(wk: Array, oPts: int, oM: int, oD: int) -> None:
    """angle_residual(2) of 7 points: D[s] = Pts[s] − m with the heading wrapped."""
    for s in range(7):
        o = 3 * s
        wk[oD + o] = wk[oPts + o] - wk[oM]
        wk[oD + o + 1] = wk[oPts + o + 1] - wk[oM + 1]
        wk[oD + o + 2] = _wrap_a(wk[oPts + o + 2] - wk[oM + 2])


@_jit(f"void({_WK}, {_I}, {_I})")
def _wcov(wk: Array, oD: int, oC: int) -> None:
    """Σₛ Wcₛ dₛ dₛᵀ of 7 residuals (``_tcore.wouter_sym``), exactly symmetric, into oC."""
    for i in range(3):
        for j in range(i, 3):
            acc = 0.0
            for s in range(7):
                acc += wk[_OWC + s] * (wk[oD + 3 * s + i] * wk[oD + 3 * s + j])
            wk[oC + 3 * i + j] = acc
            wk[oC + 3 * j + i] = acc


@_jit(f"boolean({_WK}, {_I})")
def _finite3(wk: Array, o: int) -> bool:
    return bool(np.isfinite(wk[o]) and np.isfinite(wk[o + 1]) and np.isfinite(wk[o + 2]))


@_jit(f"int64({_WK}, float64, float64, float64)")
def _ukf_predict(wk: Array, du: float, dw: float, c: float) -> int:
    """UKF time update of (x, P) at (_OXW, _OPW), in place, Euler unicycle (``fx_pose``).

    Args:
        wk: member scratch; the symmetrised process noise at _OQS.
        du, dw: Δt v̂ and Δt ω̂.
        c: the spread n + λ.
    Returns:
        −1 if non-finite (x, P untouched), else 1 if a covariance was repaired, 0 if not.
    """
    r = _factor_scaled(wk, _OPW, c)
    if r < 0:
        return -1
    _sigmas(wk)
    for s in range(7):
        o = 3 * s
        th = wk[_OSG + o + 2]
        wk[_OFG + o] = wk[_OSG + o] + du * math.cos(th)
        wk[_OFG + o + 1] = wk[_OSG + o + 1] + du * math.sin(th)
        wk[_OFG + o + 2] = th + dw
    _pose_mean(wk, _OFG, _OM)
    if not _finite3(wk, _OM):
        return -1
    _resid(wk, _OFG, _OM, _OD)
    _wcov(wk, _OD, _OA)
    for i in range(9):
        wk[_OA + i] += wk[_OQS + i]
    r2 = _chol_repair(wk, _OA, _OL, 3, True)
    if r2 < 0:
        return -1
    for i in range(3):
        wk[_OXW + i] = wk[_OM + i]
    for i in range(9):
        wk[_OPW + i] = wk[_OA + i]
    return 1 if (r > 0 or r2 > 0) else 0


@_jit(f"Tuple((int64, float64))({_WK}, boolean, float64)")
def _ukf_update(wk: Array, heading: bool, c: float) -> tuple[int, float]:
    """UKF measurement update of (x, P) at (_OXW, _OPW), points redrawn from them.

    ``heading``: z = θ (z[0] at _OZ, R at _CRHEAD); else z = pose (3 at _OZ, R at _CRPOSE).
    The predicted measurement is the centred circular mean, as in ``angles.circular_mean``.
    Returns (−1 non-finite / 1 repaired / 0, NIS).
    """
    r = _factor_scaled(wk, _OPW, c)
    if r < 0:
        return -1, 0.0
    _sigmas(wk)
    if heading:  # hx = θ, circular_mean(0), angle_residual(0)
        t0 = wk[_OSG + 2]
        ss = 0.0
        sc = 0.0
        for s in range(1, 7):
            d = wk[_OSG + 3 * s + 2] - t0
            ss += math.sin(d) * wk[_OWM + s]
            sc += (1.0 - math.cos(d)) * wk[_OWM + s]
        zp = _wrap_a(t0 + math.atan2(ss, 1.0 - sc))
        if not np.isfinite(zp):
            return -1, 0.0
        acc = 0.0
        for s in range(7):
            d = _wrap_a(wk[_OSG + 3 * s + 2] - zp)
            wk[_ODZ + 3 * s] = d
            acc += wk[_OWC + s] * (d * d)
        wk[_OS1] = acc + wk[_CRHEAD]
        rs = _inv_repair(wk, _OS1, _OSI1, _OL1, 1)
        if rs < 0:
            return -1, 0.0
        _resid(wk, _OSG, _OXW, _OD)
        si = wk[_OSI1]
        for i in range(3):
            acc = 0.0
            for s in range(7):
                acc += (wk[_OD + 3 * s + i] * wk[_OWC + s]) * wk[_ODZ + 3 * s]
            wk[_OPXZ + 3 * i] = acc
            wk[_OK + 3 * i] = acc * si
        y = _wrap_a(wk[_OZ] - zp)
        for i in range(3):
            wk[_OM + i] = wk[_OXW + i] + wk[_OK + 3 * i] * y
        for i in range(3):
            for j in range(3):
                wk[_OA + 3 * i + j] = wk[_OPW + 3 * i + j] - wk[_OK + 3 * i] * wk[_OPXZ + 3 * j]
        nis = (y * si) * y
    else:  # hx = identity, circular_mean(2), angle_residual(2)
        _pose_mean(wk, _OSG, _OZP)
        if not _finite3(wk, _OZP):
            return -1, 0.0
        _resid(wk, _OSG, _OZP, _ODZ)
        _wcov(wk, _ODZ, _OA)
        for i in range(9):
            wk[_OA + i] += wk[_CRPOSE + i]
        rs = _inv_repair(wk, _OA, _OSI, _OL, 3)
        if rs < 0:
            return -1, 0.0
        _resid(wk, _OSG, _OXW, _OD)
        for i in range(3):
            for j in range(3):
                acc = 0.0
                for s in range(7):
                    acc += (wk[_OD + 3 * s + i] * wk[_OWC + s]) * wk[_ODZ + 3 * s + j]
                wk[_OPXZ + 3 * i + j] = acc
        for i in range(3):
            for j in range(3):
                acc = 0.0
                for k in range(3):
                    acc += wk[_OPXZ + 3 * i + k] * wk[_OSI + 3 * k + j]
                wk[_OK + 3 * i + j] = acc
        wk[_OY] = wk[_OZ] - wk[_OZP]
        wk[_OY + 1] = wk[_OZ + 1] - wk[_OZP + 1]
        wk[_OY + 2] = _wrap_a(wk[_OZ + 2] - wk[_OZP + 2])
        for i in range(3):
            acc = 0.0
            for k in range(3):
                acc += wk[_OK + 3 * i + k] * wk[_OY + k]
            wk[_OM + i] = wk[_OXW + i] + acc
        for i in range(3):
            for j in range(3):
                acc = 0.0
                for k in range(3):
                    acc += wk[_OK + 3 * i + k] * wk[_OPXZ + 3 * j + k]
                wk[_OA + 3 * i + j] = wk[_OPW + 3 * i + j] - acc
        nis = 0.0
        for i in range(3):
            for j in range(3):
                nis += (wk[_OY + i] * wk[_OSI + 3 * i + j]) * wk[_OY + j]
    if not _finite3(wk, _OM):
        return -1, 0.0
    r2 = _chol_repair(wk, _OA, _OL, 3, False)
    if r2 < 0:
        return -1, 0.0
    for i in range(3):
        wk[_OXW + i] = wk[_OM + i]
    for i in range(9):
        wk[_OPW + i] = wk[_OA + i]
    return (1 if (r > 0 or r2 > 0 or rs > 0) else 0), nis


@_jit(f"Tuple((int64, float64))({_WK}, {_I}, {_I}, {_I}, {_I}, {_I}, {_I}, {_I})")
def _joseph(wk: Array, oX: int, oP: int, oY: int, n: int, m: int, oH: int,
            oR: int) -> tuple[int, float]:
    """``kf.correct_core`` on one member, in place: Joseph form with the innovation at oY.

    x (n) at oX, P (n × n) at oP, y (m) at oY, H (m × n) at oH, R (m × m) at oR.
    Returns (−1 non-finite / 1 repaired / 0, NIS).
    """
    for i in range(n):  # P Hᵀ
        for j in range(m):
            acc = 0.0
            for k in range(n):
                acc += wk[oP + 3 * i + k] * wk[oH + 3 * j + k]
            wk[_OPHT + 3 * i + j] = acc
    for i in range(m):  # S = H P Hᵀ + R, symmetrised by inv_repair
        for j in range(m):
            acc = 0.0
            for k in range(n):
                acc += wk[oH + 3 * i + k] * wk[_OPHT + 3 * k + j]
            wk[_OJS + 3 * i + j] = acc + wk[oR + 3 * i + j]
    _sym(wk, _OJS, m)
    rs = _inv_repair(wk, _OJS, _OJSI, _OLS, m)
    if rs < 0:
        return -1, 0.0
    for i in range(n):  # K = P Hᵀ S⁻¹
        for j in range(m):
            acc = 0.0
            for k in range(m):
                acc += wk[_OPHT + 3 * i + k] * wk[_OJSI + 3 * k + j]
            wk[_OJK + 3 * i + j] = acc
    for i in range(n):
        acc = 0.0
        for k in range(m):
            acc += wk[_OJK + 3 * i + k] * wk[oY + k]
        wk[_OXN + i] = wk[oX + i] + acc
    for i in range(n):  # I − K H
        for j in range(n):
            acc = 0.0
            for k in range(m):
                acc += wk[_OJK + 3 * i + k] * wk[oH + 3 * k + j]
            wk[_OIKH + 3 * i + j] = (1.0 if i == j else 0.0) - acc
    for i in range(n):  # (I − K H) P
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += wk[_OIKH + 3 * i + k] * wk[oP + 3 * k + j]
            wk[_OJM + 3 * i + j] = acc
    for i in range(n):  # K R
        for j in range(m):
            acc = 0.0
            for k in range(m):
                acc += wk[_OJK + 3 * i + k] * wk[oR + 3 * k + j]
            wk[_OKR + 3 * i + j] = acc
    for i in range(n):  # P ← (I − K H) P (I − K H)ᵀ + K R Kᵀ
        for j in range(n):
            a1 = 0.0
            for k in range(n):
                a1 += wk[_OJM + 3 * i + k] * wk[_OIKH + 3 * j + k]
            a2 = 0.0
            for k in range(m):
                a2 += wk[_OKR + 3 * i + k] * wk[_OJK + 3 * j + k]
            wk[_OLP + 3 * i + j] = a1 + a2
    for i in range(n):
        if not np.isfinite(wk[_OXN + i]):
            return -1, 0.0
    r2 = _chol_repair(wk, _OLP, _OL2, n, False)
    if r2 < 0:
        return -1, 0.0
    nis = 0.0
    for i in range(m):
        for j in range(m):
            nis += (wk[oY + i] * wk[_OJSI + 3 * i + j]) * wk[oY + j]
    for i in range(n):
        wk[oX + i] = wk[_OXN + i]
        for j in range(n):
            wk[oP + 3 * i + j] = wk[_OLP + 3 * i + j]
    return (1 if (r2 > 0 or rs > 0) else 0), nis


@_jit(f"Tuple((int64, float64))({_WK},)")
def _kf_update(wk: Array) -> tuple[int, float]:
    """:func:`_joseph` for the KF on V (n = m = 2, H = I) with the products by H written out
    (exact: they only add zeros); V̂ at _OVW, P_V at _OPVW, innovation at _OY, R at _CRENC."""
    p00, p01, p10, p11 = wk[_OPVW], wk[_OPVW + 1], wk[_OPVW + 3], wk[_OPVW + 4]
    r00, r01, r10, r11 = wk[_CRENC], wk[_CRENC + 1], wk[_CRENC + 3], wk[_CRENC + 4]
    wk[_OJS] = p00 + r00
    wk[_OJS + 4] = p11 + r11
    s01 = ((p01 + r01) + (p10 + r10)) * 0.5
    wk[_OJS + 1] = s01
    wk[_OJS + 3] = s01
    rs = _inv_repair(wk, _OJS, _OJSI, _OLS, 2)
    if rs < 0:
        return -1, 0.0
    i00, i01, i10, i11 = wk[_OJSI], wk[_OJSI + 1], wk[_OJSI + 3], wk[_OJSI + 4]
    k00 = p00 * i00 + p01 * i10
    k01 = p00 * i01 + p01 * i11
    k10 = p10 * i00 + p11 * i10
    k11 = p10 * i01 + p11 * i11
    y0, y1 = wk[_OY], wk[_OY + 1]
    x0 = wk[_OVW] + (k00 * y0 + k01 * y1)
    x1 = wk[_OVW + 1] + (k10 * y0 + k11 * y1)
    a00, a01, a10, a11 = 1.0 - k00, 0.0 - k01, 0.0 - k10, 1.0 - k11
    m00 = a00 * p00 + a01 * p10
    m01 = a00 * p01 + a01 * p11
    m10 = a10 * p00 + a11 * p10
    m11 = a10 * p01 + a11 * p11
    kr00 = k00 * r00 + k01 * r10
    kr01 = k00 * r01 + k01 * r11
    kr10 = k10 * r00 + k11 * r10
    kr11 = k10 * r01 + k11 * r11
    wk[_OLP] = (m00 * a00 + m01 * a01) + (kr00 * k00 + kr01 * k01)
    wk[_OLP + 1] = (m00 * a10 + m01 * a11) + (kr00 * k10 + kr01 * k11)
    wk[_OLP + 3] = (m10 * a00 + m11 * a01) + (kr10 * k00 + kr11 * k01)
    wk[_OLP + 4] = (m10 * a10 + m11 * a11) + (kr10 * k10 + kr11 * k11)
    if not (np.isfinite(x0) and np.isfinite(x1)):
        return -1, 0.0
    r2 = _chol_repair(wk, _OLP, _OL2, 2, False)
    if r2 < 0:
        return -1, 0.0
    nis = (((y0 * i00) * y0 + (y0 * i01) * y1) + (y1 * i10) * y0) + (y1 * i11) * y1
    wk[_OVW] = x0
    wk[_OVW + 1] = x1
    wk[_OPVW] = wk[_OLP]
    wk[_OPVW + 1] = wk[_OLP + 1]
    wk[_OPVW + 3] = wk[_OLP + 3]
    wk[_OPVW + 4] = wk[_OLP + 4]
    return (1 if (r2 > 0 or rs > 0) else 0), nis


@_jit(f"int64({_WK}, float64, float64, float64)")
def _ekf_predict(wk: Array, dt: float, u0: float, u1: float) -> int:
    """EKF time update of (_OXW, _OPW) in place: Euler unicycle, F = ∂f/∂P at the posterior,
    P ← F P Fᵀ + Q with the raw (unsymmetrised) Q at _OQR. −1 / 1 repaired / 0."""
    sn = math.sin(wk[_OXW + 2])
    cs = math.cos(wk[_OXW + 2])
    for i in range(3):
        for j in range(3):
            wk[_OF + 3 * i + j] = 1.0 if i == j else 0.0
    wk[_OF + 2] = -dt * u0 * sn
    wk[_OF + 5] = dt * u0 * cs
    x0 = wk[_OXW] + dt * u0 * cs
    x1 = wk[_OXW + 1] + dt * u0 * sn
    x2 = wk[_OXW + 2] + dt * u1
    if not (np.isfinite(x0) and np.isfinite(x1) and np.isfinite(x2)):
        return -1
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for k in range(3):
                acc += wk[_OF + 3 * i + k] * wk[_OPW + 3 * k + j]
            wk[_OFP + 3 * i + j] = acc
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for k in range(3):
                acc += wk[_OFP + 3 * i + k] * wk[_OF + 3 * j + k]
            wk[_OA + 3 * i + j] = acc + wk[_OQR + 3 * i + j]
    r = _chol_repair(wk, _OA, _OL, 3, False)
    if r < 0:
        return -1
    wk[_OXW] = x0
    wk[_OXW + 1] = x1
    wk[_OXW + 2] = x2
    for i in range(9):
        wk[_OPW + i] = wk[_OA + i]
    return r


@_jit(f"void(int64[:, ::1], {_I}, {_I}, {_I}, {_I})")
def _stop(si: Any, i: int, status: int, reason: int, step: int) -> None:
    """Member i stops (engine._stop): status and reason codes (STATUSES, REASONS), step."""
    si[i, _ALIVE] = 0
    si[i, _STATUS] = status
    si[i, _REASON] = reason
    si[i, _END] = step


@_jit(f"float64({_I}, {_I}, float64, float64, float64, float64, float64[:, :, ::1], {_I}, "
      f"float64[::1], int64[::1], float64[:, ::1], int64[:, ::1], {_WK})")
def _filters(i: int, step: int, t0: float, t1: float, cth: float, sth: float, eps: Array,
             kk: int, prm: Array, ipr: Any, sf: Array, si: Any, wk: Array) -> float:
    """``EstimatorFeedback.after_plant`` for member i at ``step``: KF on V, UKF/EKF on P.

    Args:
        t0, t1: the commanded torques (τ_R, τ_L) of the step.
        cth, sth: cos and sin of the θ̂ the step started from.
        eps: (N, chunk, dim) normals; row eps[i, kk], the estimator's from column 4.
    Returns:
        the pose update's NIS, NaN if there was none (or the member's filter failed).
    """
    dt = prm[_DT]
    for a in range(3):
        wk[_OXW + a] = sf[i, _XH + a]
    for a in range(9):
        wk[_OPW + a] = sf[i, _P + a]
    vh0 = sf[i, _VH]
    vh1 = sf[i, _VH + 1]
    # KF predict: V ← V + Δt M⁻¹B̄ τ, P ← P + Q (F = I exactly)
    wk[_OVW] = vh0 + (prm[_BKF] * t0 + prm[_BKF + 1] * t1)
    wk[_OVW + 1] = vh1 + (prm[_BKF + 2] * t0 + prm[_BKF + 3] * t1)
    if not (np.isfinite(wk[_OVW]) and np.isfinite(wk[_OVW + 1])):
        _stop(si, i, 1, 3, step)
        return np.nan
    for a in range(2):
        for b in range(2):
            wk[_OPVW + 3 * a + b] = sf[i, _PV + 2 * a + b] + prm[_QKF + 2 * a + b]
    r = _chol_repair(wk, _OPVW, _OL2, 2, False)
    if r < 0:
        _stop(si, i, 1, 3, step)
        return np.nan
    rep = r > 0
    if step % ipr[_PENC] == 0:
        wk[_OY] = (sf[i, _V] + eps[i, kk, 4] * prm[_SENC]) - wk[_OVW]
        wk[_OY + 1] = (sf[i, _W] + eps[i, kk, 5] * prm[_SENC + 1]) - wk[_OVW + 1]
        r, _ = _kf_update(wk)
        if r < 0:
            _stop(si, i, 1, 3, step)
            return np.nan
        rep = rep or r > 0
    if ipr[_MID] == 1:
        u0 = 0.5 * (vh0 + wk[_OVW])
        u1 = 0.5 * (vh1 + wk[_OVW + 1])
    else:
        u0 = wk[_OVW]
        u1 = wk[_OVW + 1]
    # Q = G P_V Gᵀ + Q_slip with G = Δt [[cos θ̂, 0], [sin θ̂, 0], [0, 1]] (zero terms dropped:
    # they are exact), then symmetrised for the UKF
    gc = dt * cth
    gs = dt * sth
    pv00, pv01, pv10, pv11 = wk[_OPVW], wk[_OPVW + 1], wk[_OPVW + 3], wk[_OPVW + 4]
    g00 = gc * pv00
    g01 = gc * pv01
    g10 = gs * pv00
    g11 = gs * pv01
    g20 = dt * pv10
    g21 = dt * pv11
    q = (g00 * gc, g00 * gs, g01 * dt, g10 * gc, g10 * gs, g11 * dt, g20 * gc, g20 * gs,
         g21 * dt)
    for a in range(9):
        wk[_OQR + a] = q[a] + wk[_CQSLIP + a]
    for a in range(3):
        for b in range(3):
            wk[_OQS + 3 * a + b] = (wk[_OQR + 3 * a + b] + wk[_OQR + 3 * b + a]) * 0.5
    ekf = ipr[_EKF] == 1
    scale = prm[_SCALE]
    if ekf:
        r = _ekf_predict(wk, dt, u0, u1)
    else:
        r = _ukf_predict(wk, dt * u0, dt * u1, scale)
    if r < 0:
        _stop(si, i, 1, 3, step)
        return np.nan
    rep = rep or r > 0
    nis_out = np.nan
    if ipr[_POSEON] == 1 and step % ipr[_PPOSE] == 0:
        wk[_OZ] = sf[i, _X] + eps[i, kk, 6] * prm[_SPOSE]
        wk[_OZ + 1] = sf[i, _Y] + eps[i, kk, 7] * prm[_SPOSE + 1]
        wk[_OZ + 2] = _wrap_c(sf[i, _TH] + eps[i, kk, 8] * prm[_SPOSE + 2])
        if ekf:
            wk[_OY] = wk[_OZ] - wk[_OXW]
            wk[_OY + 1] = wk[_OZ + 1] - wk[_OXW + 1]
            wk[_OY + 2] = _wrap_a(wk[_OZ + 2] - wk[_OXW + 2])
            r, nis = _joseph(wk, _OXW, _OPW, _OY, 3, 3, _CI3, _CRPOSE)
        else:
            r, nis = _ukf_update(wk, False, scale)
        if r < 0:
            _stop(si, i, 1, 3, step)
            return np.nan
        rep = rep or r > 0
        sf[i, _ESUMNIS] += nis
        si[i, _NISCOUNT] += 1
        nis_out = nis
    if ipr[_HEADON] == 1 and step % ipr[_PHEAD] == 0:
        wk[_OZ] = _wrap_c(sf[i, _TH] + eps[i, kk, 9] * prm[_SHEAD])
        if ekf:
            wk[_OY] = _wrap_a(wk[_OZ] - wk[_OXW + 2])
            r, _ = _joseph(wk, _OXW, _OPW, _OY, 3, 1, _CH1, _CRHEAD)
        else:
            r, _ = _ukf_update(wk, True, scale)
        if r < 0:
            _stop(si, i, 1, 3, step)
            return np.nan
        rep = rep or r > 0
    for a in range(3):
        sf[i, _XH + a] = wk[_OXW + a]
    for a in range(9):
        sf[i, _P + a] = wk[_OPW + a]
    sf[i, _VH] = wk[_OVW]
    sf[i, _VH + 1] = wk[_OVW + 1]
    for a in range(2):
        for b in range(2):
            sf[i, _PV + 2 * a + b] = wk[_OPVW + 3 * a + b]
    if rep:
        si[i, _REPAIRS] += 1
    if not _finite3(wk, _OXW) or max(abs(wk[_OXW]), abs(wk[_OXW + 1])) > DIVERGENCE_M:
        _stop(si, i, 1, 3, step)
    return nis_out


@_jit(f"UniTuple(float64, 4)({_I}, float64[:, ::1], {_WK})")
def _nees(i: int, sf: Array, wk: Array) -> tuple[float, float, float, float]:
    """(x̂ − x, ŷ − y, wrap(θ̂ − θ), NEES) of member i, as ``EstimatorFeedback.accumulate``."""
    e0 = sf[i, _XH] - sf[i, _X]
    e1 = sf[i, _XH + 1] - sf[i, _Y]
    e2 = _wrap_c(sf[i, _XH + 2] - sf[i, _TH])
    for a in range(9):
        wk[_OA + a] = sf[i, _P + a]
    _inv_ok(wk, _OA, _OSI, 3)
    nees = 0.0
    for a in range(3):
        ea = e0 if a == 0 else (e1 if a == 1 else e2)
        for b in range(3):
            eb = e0 if b == 0 else (e1 if b == 1 else e2)
            nees += (ea * wk[_OSI + 3 * a + b]) * eb
    return e0, e1, e2, nees


@_jit("boolean(float64, float64, float64[::1])")
def _inside(px: float, py: float, prm: Array) -> bool:
    """WallMap.contains for an axis-aligned rectangle: the closed box, plus 1e-12 outside."""
    dx = max(prm[_AX0] - px, 0.0, px - prm[_AX1])
    dy = max(prm[_AY0] - py, 0.0, py - prm[_AY1])
    if dx == 0.0 and dy == 0.0:
        return True
    return math.hypot(dx, dy) <= prm[_ATOL]


@_jit()
def _run_member(i: int, k0: int, k1: int, ref: Array, eps: Array, pf: Array, prm: Array,
                ipr: Any, cm: Array, sf: Array, si: Any, traj: Array, slot: Any,
                stepf: Array, stepok: Any, sbuf: Array) -> None:
    """Steps k0 … k1 − 1 of member i: record step k, then the plant and filters to k + 1.

    Args:
        ref: (7, k1 − k0) x_d, y_d, θ_d, v_d, ω_d, v̇_d, ω̇_d of these steps.
        eps: (N, ≥ k1 − k0, dim) this chunk's normals.
        pf: (k1 − k0, 5) plant faults per step: left / right wheel stuck (0 or 1), a slip
            episode's left / right factor, and 1 if an episode is active.
        cm: (NCM + 14,) constant matrices then the sigma-point weights Wm, Wc.
        sf, si: (N, NF), (N, NI) member state (see the layout constants).
        traj: (C, rows, K) kept trajectories (every decimate-th step and the last); slot[i]
            is member i's column, or −1.
        stepf, stepok: (3, k1 − k0 + 1, N) per-step values and flags over the batch: position
            error and alive (envelope), NEES and alive, pose-update NIS and used (row r of the
            NIS is step k0 + r).
        sbuf: (C, k1 − k0) every row of the streamed member (ipr[_STREAM]).
    """
    j = slot[i]
    if si[i, _ALIVE] == 0 and j < 0:
        return  # stopped and not kept: nothing left to log
    T = ipr[_T]
    dec = ipr[_DEC]
    streamed = ipr[_STREAM] == i
    est = ipr[_EST] == 1
    bio = ipr[_BIO] == 1
    kin = ipr[_KIN] == 1
    env = ipr[_ENV] == 1
    exact = ipr[_EXACT] == 1
    wrlim = ipr[_WRLIM] == 1
    slip_on = ipr[_SLIPON] == 1
    stuck_on = ipr[_STUCKON] == 1
    arena = ipr[_ARENA] == 1
    dt, hdt, d6 = prm[_DT], prm[_HDT], prm[_DT6]
    C1, C2, C3, A_, B_, D_ = prm[_C1], prm[_C2], prm[_C3], prm[_A], prm[_B], prm[_D]
    C4, C5, two_b = prm[_C4], prm[_C5], prm[_TWOB]
    vmax, wmax, taumax = prm[_VMAX], prm[_WMAX], prm[_TAUMAX]
    klin, krot, mr, ir = prm[_KLIN], prm[_KROT], prm[_MR], prm[_IR]
    ll, rr, two_l, wrmax = prm[_L], prm[_R], prm[_TWOL], prm[_WRMAX]
    tq, slip = prm[_TQ], prm[_SLIP]
    wk = np.empty(SCRATCH)
    if est:
        for a in range(NCM):
            wk[_CI2 + a] = cm[a]
        for a in range(7):
            wk[_OWM + a] = cm[NCM + a]
            wk[_OWC + a] = cm[NCM + 7 + a]
    row = np.empty(32)
    for k in range(k0, k1):
        kk = k - k0
        alive = si[i, _ALIVE] == 1
        if not alive and j < 0:
            return
        x, y, th = sf[i, _X], sf[i, _Y], sf[i, _TH]
        v, om, vs = sf[i, _V], sf[i, _W], sf[i, _VS]
        xd, yd, thd = ref[0, kk], ref[1, kk], ref[2, kk]
        vd, wd, vdd, wdd = ref[3, kk], ref[4, kk], ref[5, kk], ref[6, kk]
        if est:
            px, py, pth = sf[i, _XH], sf[i, _XH + 1], sf[i, _XH + 2]
            pv, pw = sf[i, _VH], sf[i, _VH + 1]
        else:
            px, py, pth, pv, pw = x, y, th, v, om
        # tracking error of the controller's view (control.tracking_error)
        cth = math.cos(pth)
        sth = math.sin(pth)
        ex = xd - px
        ey = yd - py
        eD = cth * ex + sth * ey
        eL = -sth * ex + cth * ey
        eth = _wrap_c(thd - pth)
        vs_u = vs if bio else 0.0
        # kinematic law with analytic derivatives (control.kinematic_command)
        ce = math.cos(eth)
        se = math.sin(eth)
        dD = pw * eL - pv + vd * ce
        dL = -pw * eD + vd * se
        dth = wd - pw
        if bio:
            f = _pos(eD)
            g = _pos(-eD)
            lin = vs_u
            lin_dot = -A_ * vs_u + (B_ - vs_u) * f - (D_ + vs_u) * g
        else:
            lin = C1 * eD
            lin_dot = C1 * dD
        v_r = lin + vd * ce
        w_r = wd + C2 * vd * eL + C3 * vd * se
        v_rd = lin_dot + vdd * ce - vd * se * dth
        w_rd = wdd + C2 * (vdd * eL + vd * dL) + C3 * (vdd * se + vd * ce * dth)
        v_r = _clip(v_r, vmax)
        w_r = _clip(w_r, wmax)
        if kin:
            t0 = 0.0
            t1 = 0.0
        else:  # torque law (control.torque_law), then ±tau_max
            lin_a = klin * (v_rd + C4 * (v_r - pv))
            rot_a = krot * (w_rd + C5 * (w_r - pw))
            t0 = _clip(lin_a + rot_a, taumax)
            t1 = _clip(lin_a - rot_a, taumax)
        # the logged errors are the true ones
        if est:
            c2 = math.cos(th)
            s2 = math.sin(th)
            tex = xd - x
            tey = yd - y
            teD = c2 * tex + s2 * tey
            teL = -s2 * tex + c2 * tey
            teth = _wrap_c(thd - th)
            cte = math.cos(teth)
        else:
            tex, tey, teD, teL, teth, cte = ex, ey, eD, eL, eth, ce
        V1 = 0.5 * (teD * teD) + 0.5 * (teL * teL) + (1.0 - cte) / C2 + (vs_u * vs_u) / two_b
        ev = v_r - v
        ew = w_r - om
        V2 = V1 + 0.5 * (ev * ev) + 0.5 * (ew * ew)
        perr = math.hypot(tex, tey)
        if alive:  # Recorder.record
            sf[i, _SUMSQ] += perr * perr
            si[i, _COUNT] += 1
            sf[i, _PEAK] = _nmax(sf[i, _PEAK], perr)
            sf[i, _FINAL] = perr
            sf[i, _MAXV] = _nmax(sf[i, _MAXV], abs(v_r))
            sf[i, _MAXW] = _nmax(sf[i, _MAXW], abs(w_r))
            sf[i, _MAXTAU] = _nmax(sf[i, _MAXTAU], _nmax(abs(t0), abs(t1)))
            sf[i, _VSMIN] = _nmin(sf[i, _VSMIN], vs)
            sf[i, _VSMAX] = _nmax(sf[i, _VSMAX], vs)
            inc = V1 - sf[i, _V1PREV]
            if np.isfinite(inc):
                sf[i, _V1INC] = _nmax(sf[i, _V1INC], inc)
            sf[i, _V1PREV] = V1
            if perr > SETTLING_TOLERANCE_M:
                si[i, _LASTUN] = k
            if env:
                stepf[0, kk, i] = perr
                stepok[0, kk, i] = 1
        if est:  # EstimatorFeedback.accumulate
            e0, e1, e2, nees = _nees(i, sf, wk)
            sf[i, _NEES] = nees
            if alive:
                d2 = e0 * e0 + e1 * e1
                sf[i, _ESUMSQ] += d2
                sf[i, _EMAX] = _nmax(sf[i, _EMAX], np.sqrt(d2))
                sf[i, _ESUMTH] += e2 * e2
                sf[i, _ESUMNEES] += nees
                si[i, _ECOUNT] += 1
                stepf[1, kk, i] = nees
                stepok[1, kk, i] = 1
        tr_row = -1  # the Recorder's row for step k (decimated), −1: not kept
        if j >= 0 and (k % dec == 0 or k == T):
            tr_row = k // dec + (1 if (k == T and k % dec != 0) else 0)
        if tr_row >= 0 or streamed:
            vals = (k * dt, x, y, th, v, om, xd, yd, thd, teD, teL, teth, v_r, w_r, vs, t0, t1,
                    V1, V2, perr)
            for c in range(20):
                row[c] = vals[c]
            nc = 20
            if est:
                evals = (sf[i, _XH], sf[i, _XH + 1], sf[i, _XH + 2], sf[i, _VH],
                         sf[i, _VH + 1], sf[i, _P], sf[i, _P + 4], sf[i, _P + 8], sf[i, _P + 1],
                         sf[i, _PV], sf[i, _PV + 3], sf[i, _NEES])
                for c in range(12):
                    row[20 + c] = evals[c]
                nc = 32
            if tr_row >= 0:
                for c in range(nc):
                    traj[c, tr_row, j] = row[c]
            if streamed:
                for c in range(nc):
                    sbuf[c, kk] = row[c]
        if k == T or not alive:
            continue
        # plant over [t, t + dt] with the command held
        if kin:
            vn, wn = v_r, w_r
        else:
            tr = t0 + tq * eps[i, kk, 0]
            tl = t1 + tq * eps[i, kk, 1]
            vn = v + dt * ((tr + tl) / mr)
            wn = om + dt * (ll * (tr - tl) / ir)
        if wrlim:  # models.limit_wheel_rates
            left = _clip((vn - ll * wn) / rr, wrmax)
            right = _clip((vn + ll * wn) / rr, wrmax)
            vn = rr * (right + left) / 2.0
            wn = rr * (right - left) / two_l
        if kin:
            va, wa = vn, wn
        else:
            va, wa = v, om
        if stuck_on and (pf[kk, 0] != 0.0 or pf[kk, 1] != 0.0):  # a wheel that does not turn
            left = 0.0 if pf[kk, 0] != 0.0 else (vn - ll * wn) / rr
            right = 0.0 if pf[kk, 1] != 0.0 else (vn + ll * wn) / rr
            vn = rr * (right + left) / 2.0
            wn = rr * (right - left) / two_l
            if kin:
                va, wa = vn, wn
        episode = pf[kk, 4] != 0.0
        if slip_on or episode:  # each wheel's ground speed scaled by (1 + slip ε)(episode)
            fl = 1.0 + slip * eps[i, kk, 2]
            fr = 1.0 + slip * eps[i, kk, 3]
            if episode:
                fl = fl * pf[kk, 2]
                fr = fr * pf[kk, 3]
            left = (va - ll * wa) / rr * fl
            right = (va + ll * wa) / rr * fr
            va = rr * (right + left) / 2.0
            wa = rr * (right - left) / two_l
            left = (vn - ll * wn) / rr * fl
            right = (vn + ll * wn) / rr * fr
            vb = rr * (right + left) / 2.0
            wb = rr * (right - left) / two_l
        else:
            vb, wb = vn, wn
        vm = 0.5 * (va + vb)
        wm = 0.5 * (wa + wb)
        if exact:  # models.arc_step with the step's mean velocity
            dthe = wm * dt
            half = 0.5 * dthe
            if abs(dthe) < SMALL_TURN:
                sc = 1.0 - half * half / 6.0
            else:
                sc = math.sin(half) / half
            dist = vm * dt * sc
            mid = th + half
            xn = x + dist * math.cos(mid)
            yn = y + dist * math.sin(mid)
            thn = th + dthe
        else:  # models.rk4_step_linear_velocity, V linear from (va, wa) to (vb, wb)
            th2 = th + hdt * wa
            th3 = th + hdt * wm
            th4 = th + dt * wm
            xn = x + d6 * (va * math.cos(th) + 2.0 * (vm * math.cos(th2))
                           + 2.0 * (vm * math.cos(th3)) + vb * math.cos(th4))
            yn = y + d6 * (va * math.sin(th) + 2.0 * (vm * math.sin(th2))
                           + 2.0 * (vm * math.sin(th3)) + vb * math.sin(th4))
            thn = th + d6 * (wa + 2.0 * wm + 2.0 * wm + wb)
        if bio:  # control.shunting_step, the controller's e_D held
            f = _pos(eD)
            g = _pos(-eD)
            a = A_ + f + g
            v_inf = (B_ * f - D_ * g) / a
            vsn = v_inf + (vs - v_inf) * math.exp(-a * dt)
        else:
            vsn = vs
        # engine._advance
        step = k + 1
        finite = (np.isfinite(xn) and np.isfinite(yn) and np.isfinite(thn) and np.isfinite(vn)
                  and np.isfinite(wn) and np.isfinite(vsn))
        if not finite or max(abs(xn), abs(yn)) > DIVERGENCE_POSITION_M or max(
                abs(vn), abs(wn)) > DIVERGENCE_VELOCITY:
            _stop(si, i, 1, 1, step)
            continue
        sf[i, _X] = xn
        sf[i, _Y] = yn
        sf[i, _TH] = thn
        sf[i, _V] = vn
        sf[i, _W] = wn
        sf[i, _VS] = vsn
        if arena and not _inside(xn, yn, prm):
            _stop(si, i, 2, 2, step)
            continue
        if est:
            nis = _filters(i, step, t0, t1, cth, sth, eps, kk, prm, ipr, sf, si, wk)
            if nis == nis:
                stepf[2, kk + 1, i] = nis
                stepok[2, kk + 1, i] = 1


@_jit(entry=True)
def _run_serial(k0: int, k1: int, ref: Array, eps: Array, pf: Array, prm: Array, ipr: Any,
                cm: Array, sf: Array, si: Any, traj: Array, slot: Any, stepf: Array,
                stepok: Any, sbuf: Array) -> None:
    """Steps k0 … k1 − 1 for every member, one after the other."""
    for i in range(sf.shape[0]):
        _run_member(i, k0, k1, ref, eps, pf, prm, ipr, cm, sf, si, traj, slot, stepf, stepok,
                    sbuf)


@_jit(parallel=True, entry=True)
def _run_parallel(k0: int, k1: int, ref: Array, eps: Array, pf: Array, prm: Array, ipr: Any,
                  cm: Array, sf: Array, si: Any, traj: Array, slot: Any, stepf: Array,
                  stepok: Any, sbuf: Array) -> None:
    """Steps k0 … k1 − 1 for every member, members spread over threads (each member's
    arithmetic is the same whatever the thread: results are bit-identical to serial)."""
    for i in _prange(sf.shape[0]):
        _run_member(i, k0, k1, ref, eps, pf, prm, ipr, cm, sf, si, traj, slot, stepf, stepok,
                    sbuf)


# ------------------------------------------------------------------------------ Python side
def supports(scenario: Scenario) -> bool:
    """Whether :func:`simulate_fast` covers the scenario (otherwise the numpy engine runs).

    Covered: both robot modes and integrators, torque noise, slip, slip episodes and stuck
    wheels, wheel-rate and torque limits, command saturation, both kinematic laws, every
    reference kind, no arena or a rectangular one, true-state feedback and the estimated loop
    (KF on V with a UKF or an EKF on P; encoders, pose and heading sensors at their rates;
    both velocity inputs). Not covered: polygon arenas, sensor faults (dropouts, bursts,
    outliers) and NIS gating; and nothing at all when numba is not installed.
    """
    if not HAVE_NUMBA:
        return False
    s = scenario
    if s.arena is not None and s.arena.kind != "rectangle":
        return False
    if s.estimation.enabled:
        from diffdrive.sim.faults import any_sensor_faults

        sens = s.sensors
        if s.estimation.gate_prob is not None or any_sensor_faults(
                sens.encoders.faults, sens.pose.faults, sens.heading.faults):
            return False
    return True


def _constants(s: Scenario, p: Any, fb: Any) -> tuple[Array, NDArray[np.int64], Array]:
    """Kernel parameters: prm (NPRM,), ipr (NIPR,) and cm (NCM + 14,).

    cm holds the constant matrices (3 × 3 blocks, see the _C* offsets) and then the sigma-point
    weights Wm, Wc. The filter constants come from the numpy feedback object itself, so both
    engines use the very same Q, R and weights.
    """
    c = s.controller
    prm = np.zeros(NPRM)
    ipr = np.zeros(NIPR, dtype=np.int64)
    dt = s.dt
    prm[_DT], prm[_HDT], prm[_DT6] = dt, 0.5 * dt, dt / 6.0
    prm[_C1], prm[_C2], prm[_C3] = c.C1, c.C2, c.C3
    prm[_A], prm[_B], prm[_D], prm[_C4], prm[_C5] = c.A, c.B, c.D, c.C4, c.C5
    prm[_TWOB] = 2.0 * c.B
    prm[_VMAX] = c.v_max if c.v_max is not None else np.inf
    prm[_WMAX] = c.omega_max if c.omega_max is not None else np.inf
    prm[_TAUMAX] = p.tau_max
    prm[_KLIN] = 0.5 * p.m * p.r
    prm[_KROT] = p.I * p.r / (2.0 * p.l)
    prm[_MR], prm[_IR] = p.m * p.r, p.I * p.r
    prm[_L], prm[_R], prm[_TWOL], prm[_WRMAX] = p.l, p.r, 2.0 * p.l, p.wheel_rate_max
    prm[_TQ], prm[_SLIP] = s.robot.torque_noise_std, s.robot.slip_std
    kinematic = s.robot.mode == "kinematic"
    integrator = s.robot.integrator
    if integrator == "auto":
        integrator = "exact" if kinematic else "rk4"
    ipr[_KIN] = kinematic
    ipr[_EXACT] = integrator == "exact"
    ipr[_BIO] = c.kinematic == "bioinspired"
    ipr[_SLIPON] = s.robot.slip_std > 0.0
    ipr[_STUCKON] = bool(s.robot.faults.stuck)
    ipr[_WRLIM] = bool(np.isfinite(p.wheel_rate_max))
    ipr[_T] = s.steps
    ipr[_STREAM] = -1
    ipr[_DEC] = 1
    if s.arena is not None:
        a = s.arena
        cx, cy = (float(v) for v in a.center)
        hw, hh = 0.5 * a.width, 0.5 * a.height
        ipr[_ARENA] = 1
        prm[_AX0], prm[_AX1], prm[_AY0], prm[_AY1] = cx - hw, cx + hw, cy - hh, cy + hh
        prm[_ATOL] = ARENA_ATOL
    cm = np.zeros(NCM + 14)
    if s.estimation.enabled:
        ipr[_EST] = 1
        ipr[_EKF] = fb.use_ekf
        ipr[_MID] = fb.midpoint
        ipr[_POSEON] = s.sensors.pose.enabled
        ipr[_HEADON] = s.sensors.heading.enabled
        ipr[_PENC], ipr[_PPOSE], ipr[_PHEAD] = fb.per["enc"], fb.per["pose"], fb.per["head"]
        prm[_QKF:_QKF + 4] = fb.Q_kf.ravel()
        prm[_BKF:_BKF + 4] = fb.B_kf.ravel()
        prm[_SENC:_SENC + 2] = fb.sig_enc
        prm[_SPOSE:_SPOSE + 3] = fb.sig_pose
        prm[_SHEAD] = np.sqrt(fb.R_head[0, 0])
        prm[_SCALE] = fb.points.scale
        blocks = np.zeros((7, 3, 3))
        blocks[0, :2, :2] = np.eye(2)
        blocks[1, :2, :2] = fb.R_enc
        blocks[2] = 0.5 * (fb.R_pose + fb.R_pose.T)  # as the UKF gets it (exact: diagonal)
        blocks[3, 0, 0] = fb.R_head[0, 0]
        blocks[4] = np.eye(3)
        blocks[5, 0] = (0.0, 0.0, 1.0)
        blocks[6] = fb.Q_slip
        cm[:NCM] = blocks.ravel()
        cm[NCM:NCM + 7] = fb.points.Wm
        cm[NCM + 7:] = fb.points.Wc
    return prm, ipr, cm


class _ReferenceBlocks:
    """The reference in the numpy engine's blocks of 1024 steps, handed out per chunk."""

    BLOCK = 1024

    def __init__(self, ref: Any, steps: int, dt: float) -> None:
        self.ref, self.steps, self.dt = ref, steps, dt
        self.start = -1
        self.values = np.zeros((7, 0))

    def rows(self, a: int, b: int) -> Array:
        """(7, b − a): x_d, y_d, θ_d, v_d, ω_d, v̇_d, ω̇_d of steps a … b − 1."""
        out = np.empty((7, b - a))
        k = a
        while k < b:
            start = k - k % self.BLOCK
            if start != self.start:
                t = np.arange(start, min(start + self.BLOCK, self.steps + 1),
                              dtype=np.float64) * np.float64(self.dt)
                R = self.ref(t)
                self.values = np.stack([np.broadcast_to(np.asarray(v, float), t.shape)
                                        for v in R])
                self.start = start
            take = min(b, start + self.values.shape[1]) - k
            out[:, k - a:k - a + take] = self.values[:, k - start:k - start + take]
            k += take
        return out


def _plant_faults(faults: Any, a: int, b: int, dt: float) -> Array:
    """(b − a, 5) per step k: left / right stuck, slip-episode factors, episode flag.

    The same rules as ``faults.stuck_wheels`` and ``faults.slip_factor`` at t = k dt
    (``slip_factor`` is not None whenever episodes are configured, active or not).
    """
    out = np.zeros((b - a, 5))
    if not faults.stuck and not faults.slip:
        return out
    t = np.arange(a, b) * dt
    for e in faults.stuck:
        on = (e.t_start <= t) & (t < e.t_end)
        out[on, 0 if e.wheel == "left" else 1] = 1.0
    if faults.slip:
        left = np.ones(b - a)
        right = np.ones(b - a)
        for e in faults.slip:
            on = (e.t_start <= t) & (t < e.t_end)
            if e.wheel in ("left", "both"):
                left = np.where(on, left * (1.0 - e.fraction), left)
            if e.wheel in ("right", "both"):
                right = np.where(on, right * (1.0 - e.fraction), right)
        out[:, 2], out[:, 3], out[:, 4] = left, right, 1.0
    return out


def _batch_sums(vals: Array, ok: NDArray[np.bool_]) -> tuple[Array, NDArray[np.int64]]:
    """Per row, np.sum of the values whose flag is set (as ``np.sum(x[mask])``) and how many.

    vals, ok: (rows, N). Rows with every flag set are summed in one call (the same pairwise
    sum along a contiguous row), the others one by one.
    """
    n = ok.sum(axis=1).astype(np.int64)
    tot = np.zeros(vals.shape[0])
    full = n == vals.shape[1]
    if full.any():
        tot[full] = np.sum(vals[full], axis=1)
    for r in np.flatnonzero(~full & (n > 0)):
        tot[r] = np.sum(vals[r][ok[r]])
    return tot, n


def _percentiles(env: Array, k0: int, err: Array, ok: NDArray[np.bool_]) -> None:
    """Recorder's envelope rows k0 … from a chunk's errors (size, N) and alive flags."""
    full = ok.all(axis=1)
    rows = np.flatnonzero(full)
    if rows.size:
        env[k0 + rows] = np.percentile(err[rows], [5.0, 50.0, 95.0], axis=1).T
    for r in np.flatnonzero(~full & ok.any(axis=1)):
        env[k0 + r] = np.percentile(err[r][ok[r]], [5.0, 50.0, 95.0])


def simulate_fast(scenario: Scenario, seeds: Sequence[int] | None = None,
                  initial_poses: Array | None = None, keep: Sequence[int] | int | None = None,
                  progress: Callable[[int], None] | None = None, envelope: bool = False,
                  stream_to: Path | None = None, decimate: int = 1) -> Result:
    """:func:`diffdrive.sim.engine.simulate` on the compiled kernel; same arguments and Result.

    Raises:
        ValueError: if :func:`supports` is False for the scenario.
    """
    from diffdrive.sim.build import build_reference
    from diffdrive.sim.engine import (
        PLANT_NOISE_DIM,
        Result,
        initial_conditions,
        kept_members,
        robot_params,
    )
    from diffdrive.sim.feedback import make_feedback
    from diffdrive.sim.noise import NoiseStream
    from diffdrive.sim.recorder import BASE_CHANNELS, CsvSink

    s = scenario
    if not supports(s):
        raise ValueError(f"the fast engine does not cover scenario '{s.name}'"
                         + ("" if HAVE_NUMBA else " (numba is not installed)"))
    seeds = [s.seed] if seeds is None else [int(x) for x in seeds]
    N = len(seeds)
    p = robot_params(s)
    T = s.steps
    fb = make_feedback(s, p, N, seeds)
    est = bool(s.estimation.enabled)
    noise = NoiseStream(seeds, PLANT_NOISE_DIM + fb.noise_dim, T + 1)

    # initial conditions exactly as the numpy engine draws them
    pose0, nominal, V0 = initial_conditions(s, N, initial_poses, noise)
    fb.start(pose0, V0, noise.initial[:, 3:6], nominal)

    kept = kept_members(N, keep)
    slot = np.full(N, -1, dtype=np.int64)
    dups: list[tuple[int, int]] = []
    for jj, member in enumerate(kept.tolist()):
        if not -N <= member < N:
            raise IndexError(f"kept member {member} is out of range for {N} members")
        member %= N
        if slot[member] < 0:
            slot[member] = jj
        else:
            dups.append((jj, int(slot[member])))
    channels = BASE_CHANNELS + tuple(fb.channels)
    dec = max(1, int(decimate))
    rows = T // dec + 1 + (1 if T % dec else 0)
    traj = np.zeros((len(channels), rows, len(kept)))
    sink = CsvSink(stream_to, channels) if stream_to is not None and len(kept) > 0 else None

    prm, ipr, cm = _constants(s, p, fb)
    ipr[_ENV] = envelope
    ipr[_DEC] = dec
    if sink is not None:
        ipr[_STREAM] = int(kept[0]) % N
    sf = np.zeros((N, NF))
    si = np.zeros((N, NI), dtype=np.int64)
    sf[:, _X:_X + 3] = pose0
    sf[:, _V:_V + 2] = V0
    sf[:, _V1PREV] = np.nan
    sf[:, _V1INC] = -np.inf
    si[:, _ALIVE] = 1
    si[:, _END] = -1
    si[:, _LASTUN] = -1
    if est:
        sf[:, _XH:_XH + 3] = fb.x
        sf[:, _P:_P + 9] = fb.P.reshape(N, 9)
        sf[:, _VH:_VH + 2] = fb.V
        sf[:, _PV:_PV + 4] = fb.PV.reshape(N, 4)

    refs = _ReferenceBlocks(build_reference(s), T, s.dt)
    chunk = noise.chunk
    eps = np.empty((N, chunk, noise.dim))
    per_step = envelope or est
    stepf = np.zeros((3, chunk + 1, N) if per_step else (3, 1, 1))
    stepok = np.zeros(stepf.shape, dtype=np.uint8)
    sbuf = np.zeros((len(channels), chunk) if sink is not None else (1, 1))
    env = np.full((T + 1, 3), np.nan) if envelope else None
    nees_t, nis_t = np.zeros(T + 1), np.zeros(T + 1)
    nees_n, nis_n = np.zeros(T + 1, dtype=np.int64), np.zeros(T + 1, dtype=np.int64)
    threads = _nb.get_num_threads() if _nb is not None else 1
    run = _run_parallel if (N >= PARALLEL_MIN_MEMBERS and threads > 1) else _run_serial
    for k0 in range(0, T + 1, chunk):
        size = min(chunk, T + 1 - k0)
        for i, gen in enumerate(noise.gens):
            gen.standard_normal(out=eps[i, :size])
        if per_step:
            stepok[:] = 0
        run(k0, k0 + size, refs.rows(k0, k0 + size), eps,
            _plant_faults(s.robot.faults, k0, k0 + size, s.dt), prm, ipr, cm, sf, si, traj,
            slot, stepf, stepok, sbuf)
        if env is not None:
            _percentiles(env, k0, stepf[0, :size], stepok[0, :size].astype(bool))
        if est:
            ok = stepok.astype(bool)
            nees_t[k0:k0 + size], nees_n[k0:k0 + size] = _batch_sums(stepf[1, :size], ok[1, :size])
            hi = min(k0 + size, T)  # the NIS of step k0 + r sits in row r
            nis_t[k0 + 1:hi + 1], nis_n[k0 + 1:hi + 1] = _batch_sums(
                stepf[2, 1:hi - k0 + 1], ok[2, 1:hi - k0 + 1])
        if sink is not None:
            for kk in range(size):
                sink.add(sbuf[:, kk].tolist())
        if progress is not None:
            for k in range(k0 + (-k0) % 100, k0 + size, 100):
                progress(k)
    if sink is not None:
        sink.close()
    for jj, first in dups:
        traj[:, :, jj] = traj[:, :, first]

    status = np.full(N, "ok", dtype=object)
    reasons = [""] * N
    for m in np.flatnonzero(si[:, _STATUS] != 0).tolist():
        status[m] = STATUSES[si[m, _STATUS]]
        reasons[m] = f"{REASONS[si[m, _REASON]]} at step {si[m, _END]}"

    count = si[:, _COUNT].copy()
    cnt = np.maximum(count, 1)
    last = si[:, _LASTUN]
    settle = np.where(last < 0, 0.0, (last + 1) * s.dt)
    inc = sf[:, _V1INC]
    metrics: dict[str, NDArray[Any]] = {
        "final_position_error_m": sf[:, _FINAL].copy(),
        "rmse_position_error_m": np.sqrt(sf[:, _SUMSQ] / cnt),
        "peak_position_error_m": sf[:, _PEAK].copy(),
        "max_abs_v_cmd": sf[:, _MAXV].copy(),
        "max_abs_omega_cmd": sf[:, _MAXW].copy(),
        "max_abs_torque": sf[:, _MAXTAU].copy(),
        "lyapunov_max_increase": np.where(np.isfinite(inc), inc, 0.0),
        "settling_time_s": np.where(last < T, settle, np.nan),
        "v_s_min": sf[:, _VSMIN].copy(),
        "v_s_max": sf[:, _VSMAX].copy(),
        "steps_run": count,
    }
    extras: dict[str, Any] = {}
    if est:
        ec = np.maximum(si[:, _ECOUNT], 1)
        zeros = np.zeros(N, dtype=np.int64)  # sensor faults and gating are not covered
        metrics.update({
            "rmse_estimation_position_m": np.sqrt(sf[:, _ESUMSQ] / ec),
            "max_estimation_position_error_m": sf[:, _EMAX].copy(),
            "rmse_estimation_heading_rad": np.sqrt(sf[:, _ESUMTH] / ec),
            "nees_mean": sf[:, _ESUMNEES] / ec,
            "nis_mean": sf[:, _ESUMNIS] / np.maximum(si[:, _NISCOUNT], 1),
            "covariance_repairs": si[:, _REPAIRS].copy(),
            "dropouts": zeros,
            "outliers_injected": zeros.copy(),
            "gate_rejections": zeros.copy(),
        })
        with np.errstate(invalid="ignore", divide="ignore"):  # EstimatorFeedback.extras
            extras["consistency"] = {
                "nees_avg": np.where(nees_n > 0, nees_t / np.maximum(nees_n, 1), np.nan),
                "nis_avg": np.where(nis_n > 0, nis_t / np.maximum(nis_n, 1), np.nan),
                "runs": int(nees_n.max()), "nees_dof": 3, "nis_dof": 3}
    if env is not None:
        extras["envelope"] = env
        extras["t"] = np.arange(T + 1, dtype=np.float64) * np.float64(s.dt)
    trajectories = {name: traj[c] for c, name in enumerate(channels)}
    return Result(s, seeds, metrics, status, reasons, trajectories, kept, extras=extras)
