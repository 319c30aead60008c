"""A batched particle filter: N independent filters × M particles in one array.

Sequential importance resampling (Gordon, Salmond & Smith 1993), the bootstrap proposal:
particles move through the process model with their own noise draws, and are weighted by the
measurement likelihood. Weights are kept as logarithms and normalised with logsumexp, so a
likelihood that underflows in linear scale still ranks particles. Resampling (systematic,
stratified or residual; Douc, Cappé & Moulines 2005) runs when the effective sample size
ESS = 1/Σ w² falls below ``ess_threshold · M``. The regularised option (Musso, Oudjane & Le
Gland 2001) adds, after each resampling, a Gaussian kernel jitter of bandwidth
h = (4/(M(n + 2)))^{1/(n+4)} scaled by the Cholesky factor of the weighted covariance.

Degeneracy is counted, never hidden: an update whose every likelihood is zero (or non-finite)
leaves the weights as they were (code 3) and counts in ``zero_weights``; an update after which
ESS < ``collapse_ess`` (the weight sits on about one particle) counts in ``collapses``. The
estimates stay finite in both cases.

Two classes share the kernels below:

* :class:`ParticleFilter`: any state, a user's numpy process model ``fx`` and likelihoods
  (through :class:`~diffdrive.components.MeasurementModel` or a log-likelihood array);
* :class:`PoseParticleFilter`: the loop's pose filter (the
  :class:`~diffdrive.components.PoseEstimator` protocol): its motion is the loop's own kernel
  :func:`diffdrive.estimation.loop.motion` (Euler on (v, ω), or the exact arc of the wheel rates
  (u + w_m)(1 + w_s)), compiled per particle.

Random numbers: filter i owns ``numpy.random.default_rng(SeedSequence([seed_i, 0x9F]))``, so
its particles do not depend on N, on the other filters, or on the loop's own noise stream.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from diffdrive._jit import entry, kernel
from diffdrive.angles import wrap, wrap_angle
from diffdrive.components import MeasurementModel
from diffdrive.estimation.loop import ARC_WHEEL_RATES, EULER_VELOCITY, cholesky, motion
from diffdrive.models.kernels import wheels_to_body

Array = NDArray[np.float64]
Resampling = Literal["systematic", "stratified", "residual"]
SCHEMES: dict[str, int] = {"systematic": 0, "stratified": 1, "residual": 2}
# the particle filter's random stream of a member (docs/step.md has the loop's own)
PF_STREAM = 0x9F
_LOG_2PI = math.log(2.0 * math.pi)
# update codes, as PoseEstimator.update returns them
USED, NOTHING, ALL_ZERO = 0, 2, 3


# ---------------------------------------------------------------- per-filter kernels


@kernel
def _reweight(logw: Array, ll: Array, out: Array) -> int:
    """logw ← normalised(logw + ll) by logsumexp, in place (M,). NaN likelihoods count as 0.

    out[0] ← log Σ_j w_j p(z | x_j), the log of the likelihood's increment (Gordon et al.'s
    estimate of p(z_k | z_{1:k−1}) with normalised prior weights); out[1] ← ESS.
    Returns USED, or ALL_ZERO (weights left unchanged) when no particle has a finite, non-zero
    likelihood.
    """
    M = logw.shape[0]
    m = -math.inf
    for j in range(M):
        a = logw[j] + ll[j]
        if a == a and a > m:  # a == a: not NaN
            m = a
    if not (m > -math.inf and m < math.inf):
        out[0] = -math.inf
        out[1] = _ess(logw)
        return ALL_ZERO
    s = 0.0
    for j in range(M):
        a = logw[j] + ll[j]
        if a == a:
            s += math.exp(a - m)
    lse = m + math.log(s)
    for j in range(M):
        a = logw[j] + ll[j]
        logw[j] = a - lse if a == a else -math.inf
    out[0] = lse
    out[1] = _ess(logw)
    return USED


@kernel
def _ess(logw: Array) -> float:
    """1 / Σ w² of normalised log-weights."""
    s = 0.0
    for j in range(logw.shape[0]):
        w = math.exp(logw[j])
        s += w * w
    return 1.0 / s if s > 0.0 else 0.0


@kernel
def _moments(X: Array, logw: Array, angular: NDArray[np.bool_], x: Array, P: Array,
             S: Array) -> None:
    """Weighted mean x (n,) and covariance P (n, n) of particles X (M, n): angles by their
    circular mean atan2(Σ w sin, Σ w cos), residuals wrapped. S (3, n) scratch. One pass for
    the mean and one for the covariance, each weight exponentiated once per pass."""
    M, n = X.shape
    for a in range(n):
        S[0, a] = 0.0
        S[1, a] = 0.0
        for b in range(n):
            P[a, b] = 0.0
    for j in range(M):
        w = math.exp(logw[j])
        for a in range(n):
            if angular[a]:
                S[0, a] += w * math.sin(X[j, a])
                S[1, a] += w * math.cos(X[j, a])
            else:
                S[0, a] += w * X[j, a]
    for a in range(n):
        x[a] = math.atan2(S[0, a], S[1, a]) if angular[a] else S[0, a]
    for j in range(M):
        w = math.exp(logw[j])
        if w == 0.0:
            continue
        for a in range(n):
            S[2, a] = wrap(X[j, a] - x[a]) if angular[a] else X[j, a] - x[a]
        for a in range(n):
            wa = w * S[2, a]
            for b in range(a + 1):
                P[a, b] += wa * S[2, b]
    for a in range(n):
        for b in range(a):
            P[b, a] = P[a, b]


@kernel
def _indices(logw: Array, u: Array, scheme: int, idx: NDArray[np.int64], cum: Array) -> None:
    """Ancestor indices idx (M,) of a resampling of weights exp(logw), from uniforms u (M,):
    systematic (one uniform u[0]), stratified (one per stratum), residual (⌊M w⌋ copies,
    the rest multinomial on the residual weights by inverse CDF; Liu & Chen 1998)."""
    M = logw.shape[0]
    if scheme == 2:
        n = 0
        tot = 0.0
        for j in range(M):
            mw = M * math.exp(logw[j])
            c = int(math.floor(mw))
            for _ in range(c):
                if n < M:
                    idx[n] = j
                    n += 1
            tot += mw - c
            cum[j] = tot
        R = M - n
        for q in range(R):
            t = u[q] * tot
            lo, hi = 0, M - 1
            while lo < hi:  # first j with cum[j] > t
                mid = (lo + hi) // 2
                if cum[mid] > t:
                    hi = mid
                else:
                    lo = mid + 1
            idx[n + q] = lo
        return
    acc = 0.0
    for j in range(M):
        acc += math.exp(logw[j])
        cum[j] = acc
    cum[M - 1] = max(cum[M - 1], 1.0)  # rounding: the last bin closes at 1
    j = 0
    for q in range(M):
        t = (q + (u[0] if scheme == 0 else u[q])) / M
        while j < M - 1 and cum[j] <= t:
            j += 1
        idx[q] = j


@kernel
def _resample_one(X: Array, logw: Array, u: Array, scheme: int, reg_h: float,
                  eps: Array, angular: NDArray[np.bool_], tmp: Array, idx: NDArray[np.int64],
                  cum: Array, x: Array, P: Array, L: Array) -> None:
    """Resample X (M, n) in place (equal weights after), then, if reg_h > 0, jitter every
    particle by reg_h · L eps_j with L the Cholesky factor of the weighted covariance before
    the resampling (x (n,), P (n, n), L (n + 3, n) scratch; a covariance that does not
    factorise gets no jitter)."""
    M, n = X.shape
    jitter = False
    if reg_h > 0.0:
        _moments(X, logw, angular, x, P, L[n:n + 3])
        jitter = cholesky(P, n, L)
    _indices(logw, u, scheme, idx, cum)
    for q in range(M):
        for a in range(n):
            tmp[q, a] = X[idx[q], a]
    lw = -math.log(M)
    for q in range(M):
        logw[q] = lw
        for a in range(n):
            v = tmp[q, a]
            if jitter:
                for b in range(a + 1):
                    v += reg_h * L[a, b] * eps[q, b]
            X[q, a] = wrap(v) if angular[a] else v


# ---------------------------------------------------------------- batched entries


@entry
def pf_reweight(logw: Array, ll: Array, ok: NDArray[np.bool_], codes: NDArray[np.int64],
                log_inc: Array, ess: Array, out: Array) -> None:
    """:func:`_reweight` of every filter with a reading: logw, ll (N, M); codes, log_inc, ess
    (N,) out; out (2,) scratch. Filters without one get code NOTHING and keep their weights."""
    for i in range(logw.shape[0]):
        if not ok[i]:
            codes[i] = NOTHING
            log_inc[i] = 0.0
            ess[i] = _ess(logw[i])
            continue
        codes[i] = _reweight(logw[i], ll[i], out)
        log_inc[i] = out[0] if codes[i] == USED else -math.inf
        ess[i] = out[1]


@entry
def pf_resample(X: Array, logw: Array, which: NDArray[np.bool_], u: Array, scheme: int,
                reg_h: float, eps: Array, angular: NDArray[np.bool_], tmp: Array,
                idx: NDArray[np.int64], cum: Array, x: Array, P: Array, L: Array) -> None:
    """:func:`_resample_one` of the filters ``which`` (N,): X (N, M, n), logw (N, M), u (N, M)
    uniforms, eps (N, M, n) normals; tmp (M, n), idx (M,), cum (M,), x (n,), P (n, n),
    L (n + 3, n) scratch."""
    for i in range(X.shape[0]):
        if which[i]:
            _resample_one(X[i], logw[i], u[i], scheme, reg_h, eps[i], angular, tmp, idx, cum,
                          x, P, L)


@entry
def pf_moments(X: Array, logw: Array, angular: NDArray[np.bool_], x: Array, P: Array,
               S: Array) -> None:
    """:func:`_moments` of every filter: X (N, M, n), logw (N, M) → x (N, n), P (N, n, n);
    S (3, n) scratch."""
    for i in range(X.shape[0]):
        _moments(X[i], logw[i], angular, x[i], P[i], S)


@kernel
def pose_motion_one(X: Array, eps: Array, Lq: Array, u0: float, u1: float, model: int,
                    l: float, r: float, dt: float, qp: Array, e3: Array, additive: bool,
                    S: Array, out: Array) -> None:
    """One filter's particles X (M, 3) through :func:`pf_pose_motion`'s move: eps (M, nw)
    normals, Lq (nw, nw), e3 (M, 3) the pose noise's normals when ``additive``."""
    M = X.shape[0]
    nw = eps.shape[1]
    for j in range(M):
        S[0, 0] = X[j, 0]
        S[0, 1] = X[j, 1]
        S[0, 2] = X[j, 2]
        for a in range(nw):
            acc = 0.0
            for b in range(a + 1):
                acc += Lq[a, b] * eps[j, b]
            S[0, 3 + a] = acc
        motion(model, S, 0, nw, u0, u1, l, r, dt, out, 0)
        if additive:
            X[j, 0] = out[0, 0] + qp[0] * e3[j, 0]
            X[j, 1] = out[0, 1] + qp[1] * e3[j, 1]
            X[j, 2] = wrap(out[0, 2] + qp[2] * e3[j, 2])
        else:
            X[j, 0] = out[0, 0]
            X[j, 1] = out[0, 1]
            X[j, 2] = wrap(out[0, 2])


@entry
def pf_pose_motion(X: Array, eps: Array, Lq: Array, u: Array, model: int, l: float, r: float,
                   dt: float, qp: Array, e3: Array, S: Array, out: Array) -> None:
    """Particles X (N, M, 3) moved in place by the loop's process model
    :func:`~diffdrive.estimation.loop.motion` with their own noise w = Lq eps (eps (N, M, nw)
    standard normals, Lq (N, nw, nw) the lower Cholesky factor of the input noise: motor noise
    and slip (m_L, m_R, s_L, s_R) of the wheel rates, or δ(v, ω)), plus an additive pose noise
    qp (3,) std · e3 (N, M, 3); u (N, 2). S (1, 3 + nw) and out (1, 3) scratch. θ wrapped."""
    N, M, _ = X.shape
    additive = e3.shape[1] == M  # else no pose noise (e3 a placeholder)
    for i in range(N):
        pose_motion_one(X[i], eps[i], Lq[i], u[i, 0], u[i, 1], model, l, r, dt, qp,
                        e3[i] if additive else e3[0], additive, S, out)


@kernel
def _tempered_ess(logw: Array, ll: Array, lam: float) -> float:
    """ESS of the weights ∝ exp(logw + λ ll) (M,), without forming them."""
    m = -math.inf
    for j in range(logw.shape[0]):
        a = logw[j] + lam * ll[j] if lam > 0.0 else logw[j]
        if a > m:
            m = a
    if not m > -math.inf:
        return 0.0
    s1 = 0.0
    s2 = 0.0
    for j in range(logw.shape[0]):
        a = logw[j] + lam * ll[j] if lam > 0.0 else logw[j]
        e = math.exp(a - m)
        s1 += e
        s2 += e * e
    return s1 * s1 / s2


@kernel
def tempering_lambda(logw: Array, ll: Array, target: float, below: float,
                     iters: int) -> float:
    """One filter's λ of :func:`pf_tempering_step` (logw, ll (M,))."""
    if _tempered_ess(logw, ll, 1.0) >= below:
        return 1.0
    lo = math.log(1e-8)
    hi = 0.0
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if _tempered_ess(logw, ll, math.exp(mid)) >= target:
            lo = mid
        else:
            hi = mid
    return math.exp(lo)


@entry
def pf_tempering_step(logw: Array, ll: Array, act: NDArray[np.bool_], target: float,
                      below: float, iters: int, lam: Array) -> None:
    """Per filter i with act[i]: λ_i = 1 when the whole likelihood keeps ESS ≥ below, else
    about the largest λ ∈ [1e-8, 1] with ESS(logw + λ ll) ≥ target, by bisection on log λ
    (the stages' λ span decades). logw, ll (N, M); lam (N,) out."""
    for i in range(logw.shape[0]):
        if act[i]:
            lam[i] = tempering_lambda(logw[i], ll[i], target, below, iters)


def resample_indices(weights: ArrayLike, u: ArrayLike, scheme: Resampling = "systematic"
                     ) -> NDArray[np.int64]:
    """The ancestors (M,) that a resampling of one filter's weights (M,) draws from the
    uniforms u (M,) (systematic reads u[0] only)."""
    w = np.asarray(weights, float)
    with np.errstate(divide="ignore"):
        lw = np.ascontiguousarray(np.log(w / w.sum()))
    idx = np.zeros(w.size, np.int64)
    _indices(lw, np.ascontiguousarray(u, dtype=float), SCHEMES[scheme], idx, np.zeros(w.size))
    return idx


@kernel
def heading_proposal_one(X: Array, eps: Array, Lq: Array, u0: float, u1: float, l: float,
                         r: float, dt: float, z: float, sig: float, S: Array, out: Array,
                         ll: Array, A: Array, L: Array, v: Array) -> None:
    """One filter of :func:`pf_heading_proposal`: X (M, 3), eps (M, 4), Lq (4, 4), the input
    (u0, u1), the reading z; ll (M,) out."""
    M = X.shape[0]
    c = dt * r / (2.0 * l)
    v[0, 0], v[0, 1], v[0, 2], v[0, 3] = -c, c, -c * u0, c * u1
    for a in range(4):  # Qg
        acc = 0.0
        for b in range(4):
            q = 0.0
            for k in range(4):
                q += Lq[a, k] * Lq[b, k]
            A[a, b] = q
            acc += q * v[0, b]
        v[1, a] = acc
    s2 = sig * sig
    for a in range(4):
        s2 += v[0, a] * v[1, a]
    for a in range(4):
        for b in range(4):
            A[a, b] -= v[1, a] * v[1, b] / s2
    if not cholesky(A, 4, L):
        for a in range(4):
            for b in range(4):
                L[a, b] = Lq[a, b]
    logdet = 0.0  # log |L_Σ| − log |L_Q|
    for a in range(4):
        logdet += math.log(L[a, a]) - math.log(Lq[a, a])
    _, w0 = wheels_to_body(u0, u1, l, r)
    for j in range(M):
        gain = wrap(z - (X[j, 2] + dt * w0)) / s2
        q2 = 0.0  # |eps|²
        for a in range(4):
            acc = v[1, a] * gain
            for b in range(a + 1):
                acc += L[a, b] * eps[j, b]
            v[2, a] = acc
            q2 += eps[j, a] * eps[j, a]
        p2 = 0.0  # |Lq⁻¹ w|², forward substitution
        for a in range(4):
            t = v[2, a]
            for b in range(a):
                t -= Lq[a, b] * S[0, 3 + b]
            t /= Lq[a, a]
            S[0, 3 + a] = t  # temporarily Lq⁻¹ w
            p2 += t * t
        S[0, 0] = X[j, 0]
        S[0, 1] = X[j, 1]
        S[0, 2] = X[j, 2]
        for a in range(4):
            S[0, 3 + a] = v[2, a]
        motion(ARC_WHEEL_RATES, S, 0, 4, u0, u1, l, r, dt, out, 0)
        X[j, 0] = out[0, 0]
        X[j, 1] = out[0, 1]
        X[j, 2] = wrap(out[0, 2])
        y = wrap(z - out[0, 2]) / sig
        ll[j] = (-0.5 * y * y - math.log(sig) - 0.5 * _LOG_2PI
                 - 0.5 * p2 + 0.5 * q2 + logdet)


@entry
def pf_heading_proposal(X: Array, eps: Array, Lq: Array, u: Array, l: float, r: float,
                        dt: float, z: Array, sig: float, S: Array, out: Array, ll: Array,
                        A: Array, L: Array, v: Array) -> None:
    """The kinematic pose particles X (N, M, 3) moved through the loop's wheel-rate motion
    with the noise w drawn from the heading reading's locally optimal proposal (Doucet,
    Godsill & Andrieu 2000, §II.D), and their incremental log-weights into ll (N, M).

    θ' = θ + dt ω(w) is linear in w to first order with a gradient g the same for every
    particle, g = dt r/(2l) (−1, 1, −u_L, u_R) over (m_L, m_R, s_L, s_R). With Q = Lq Lqᵀ,
    s² = gᵀQg + σ², the proposal is w ~ N(Qg (z − θ'₀)/s², Q − Qg gᵀQ/s²) (θ'₀ the particle's
    heading at w = 0, residual wrapped), and the weight is the exact importance ratio
    p(z | θ'(w)) N(w; 0, Q) / q(w) (the ms terms of (u + m)(1 + s) make θ' not quite linear).
    eps (N, M, 4) standard normals; z (N,) readings; S (1, 7), out (1, 3), A, L (4, 4),
    v (3, 4) scratch."""
    for i in range(X.shape[0]):
        heading_proposal_one(X[i], eps[i], Lq[i], u[i, 0], u[i, 1], l, r, dt, z[i], sig, S,
                             out, ll[i], A, L, v)


# ---------------------------------------------------------------- the loop's random stream

# The compiled stage's random numbers (docs/step.md, The particle filter): counter-based, so
# that member i's numbers at step k depend on (key_i, k, purpose, index) only. SplitMix64's
# output function (Steele, Lea & Flood 2014) of the counter key + (n + 1)·γ.
_GAMMA = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_TWO_M53 = 2.0 ** -53
# purposes of a step's streams: the motion's normals, the additive pose noise's, then per
# resampling e of the step its uniforms (PURPOSE_RESAMPLE + 2e) and jitter (… + 2e + 1)
PURPOSE_MOTION, PURPOSE_POSE_NOISE, PURPOSE_RESAMPLE = 0, 1, 2
# augmented MCL's injection (sim/loop.py, _pf_augment): its uniforms, then its normals; far
# above the resamplings' purposes, whose count per step is bounded by readings × stages
PURPOSE_INJECT = 1 << 20


@kernel
def _mix64(z: np.uint64) -> np.uint64:
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


@kernel
def stream_key(key: np.uint64, step: int, purpose: int) -> np.uint64:
    """The key of member ``key``'s stream ``purpose`` at ``step``."""
    a = _mix64(key + np.uint64(step + 1) * _GAMMA)
    return _mix64(a ^ (np.uint64(purpose + 1) * _M2))


@kernel
def stream_uniform(sk: np.uint64, n: int) -> float:
    """Number n of stream ``sk``, uniform on [0, 1) (53 bits)."""
    return float(_mix64(sk + np.uint64(n + 1) * _GAMMA) >> _S11) * _TWO_M53


@kernel
def stream_uniforms(sk: np.uint64, out: Array) -> None:
    """out (K,) ← numbers 0 … K − 1 of stream ``sk``."""
    for q in range(out.shape[0]):
        out[q] = stream_uniform(sk, q)


def _ziggurat_tables() -> tuple[Array, Array]:
    """Doornik's (2005) ZIGNOR tables of 128 layers: the layers' edges x (129,) and the
    ratios x[i+1]/x[i] (128,) under which a draw is accepted at once."""
    C, R, V = 128, 3.442619855899, 9.91256303526217e-3
    x = np.zeros(C + 1)
    f = math.exp(-0.5 * R * R)
    x[0] = V / f
    x[1] = R
    for i in range(2, C):
        x[i] = math.sqrt(-2.0 * math.log(V / x[i - 1] + f))
        f = math.exp(-0.5 * x[i] * x[i])
    return x, x[1:] / x[:-1]


_ZIG_X, _ZIG_R = _ziggurat_tables()
_ZIG_TAIL = 3.442619855899
_M7 = np.uint64(0x7F)


@kernel
def _bits(sk: np.uint64, n: int) -> np.uint64:
    return _mix64(sk + np.uint64(n + 1) * _GAMMA)


@kernel
def _open01(b: np.uint64) -> float:
    """A uniform on (0, 1) from the top 53 bits."""
    return (float(b >> _S11) + 0.5) * _TWO_M53


@kernel
def stream_normals(sk: np.uint64, out: Array) -> None:
    """out (M, d) ← standard normals of stream ``sk`` in row-major order, from its consecutive
    numbers by the ziggurat method (Marsaglia & Tsang 2000, Doornik's 2005 ZIGNOR form: one
    64-bit number gives the layer, its low 7 bits, and the abscissa, its top 53; the rare
    wedge and tail draws take the next numbers)."""
    M, d = out.shape
    X, Rt = _ZIG_X, _ZIG_R
    c = 0
    for q in range(M * d):
        while True:
            b = _bits(sk, c)
            c += 1
            u = 2.0 * float(b >> _S11) * _TWO_M53 - 1.0
            i = int(b & _M7)
            if abs(u) < Rt[i]:
                z = u * X[i]
                break
            if i == 0:  # the tail beyond R (Marsaglia 1964)
                while True:
                    xt = math.log(_open01(_bits(sk, c))) / _ZIG_TAIL
                    yt = math.log(_open01(_bits(sk, c + 1)))
                    c += 2
                    if -2.0 * yt >= xt * xt:
                        break
                z = xt - _ZIG_TAIL if u < 0.0 else _ZIG_TAIL - xt
                break
            x = u * X[i]
            f0 = math.exp(-0.5 * (X[i] * X[i] - x * x))
            f1 = math.exp(-0.5 * (X[i + 1] * X[i + 1] - x * x))
            w = _open01(_bits(sk, c))
            c += 1
            if f1 + w * (f0 - f1) < 1.0:
                z = x
                break
        out[q // d, q % d] = z


@entry
def pf_stream_normals(key: np.uint64, step: int, purpose: int, out: Array) -> None:
    """:func:`stream_normals` of member ``key``'s stream at (step, purpose), out (M, d)."""
    stream_normals(stream_key(key, step, purpose), out)


@entry
def pf_stream_uniforms(key: np.uint64, step: int, purpose: int, out: Array) -> None:
    """:func:`stream_uniforms` of member ``key``'s stream at (step, purpose), out (K,)."""
    stream_uniforms(stream_key(key, step, purpose), out)


def member_key(seed: int) -> np.uint64:
    """Member ``seed``'s particle-filter key: ``SeedSequence([seed, 0x9F])``'s first word."""
    return np.random.SeedSequence([int(seed), PF_STREAM]).generate_state(1, np.uint64)[0]


def regularisation_bandwidth(M: int, n: int) -> float:
    """The Gaussian kernel's optimal bandwidth (Musso, Oudjane & Le Gland 2001, eq. 2.8):
    h = A M^{−1/(n+4)}, A = (4/(n + 2))^{1/(n+4)}."""
    return float((4.0 / (n + 2)) ** (1.0 / (n + 4)) * M ** (-1.0 / (n + 4)))


# ---------------------------------------------------------------- the classes


class ParticleFilter:
    """N filters × M particles of a state of dimension n, numpy-facing.

    Args:
        dim_x: n.
        particles: M per filter.
        seeds: N member seeds; filter i draws from ``SeedSequence([seeds[i], 0x9F])``.
        angular: (n,) which state components are angles (circular mean, wrapped residuals).
        resampling: "systematic", "stratified" or "residual".
        ess_threshold: resample when ESS < ess_threshold · M (1 resamples at every update,
            0 never).
        regularise: jitter after resampling (regularised PF); ``bandwidth`` overrides h.
        collapse_ess: an update leaving ESS below this counts as a collapse.
        tempering: progressive correction (Oudjane & Musso 2000; Musso, Oudjane & Le Gland
            2001, §3): a reading that would leave ESS < temper_below · M (its likelihood much
            narrower than the particles' spread) is applied as p(z | x)^λ₁ … p(z | x)^λ_s,
            Σ λ = 1, each λ the largest that keeps the ESS at the resampling threshold
            (bisection), with a resampling and a kernel jitter between stages; at most
            ``max_stages``, the last taking what remains.

    Attributes:
        particles: (N, M, n); logw: (N, M) normalised log-weights.
        x: (N, n), P: (N, n, n): the weighted mean and covariance, computed when read.
        log_likelihood: (N,) Σ_k log p̂(z_k | z_{1:k−1}) over the updates (the bootstrap
            filter's estimate; with tempering, whose jitter moves do not leave the tempered
            posterior exactly invariant, an approximation of it).
        ess: (N,) after the last update; resamples, collapses, zero_weights: (N,) counts.
    """

    def __init__(self, dim_x: int, particles: int, seeds: Sequence[int],
                 angular: ArrayLike | None = None, resampling: Resampling = "systematic",
                 ess_threshold: float = 0.5, regularise: bool = False,
                 bandwidth: float | None = None, collapse_ess: float = 1.5,
                 tempering: bool = False, max_stages: int = 16,
                 temper_below: float = 0.05) -> None:
        if resampling not in SCHEMES:
            raise ValueError(f"resampling must be one of {sorted(SCHEMES)}, got {resampling!r}")
        if particles < 1 or dim_x < 1:
            raise ValueError("need at least one particle and one state component")
        self.n, self.M, self.N = int(dim_x), int(particles), len(seeds)
        self.angular = np.zeros(self.n, bool) if angular is None else np.asarray(angular, bool)
        self.scheme = SCHEMES[resampling]
        self.ess_threshold = float(ess_threshold)
        h = regularisation_bandwidth(self.M, self.n) if bandwidth is None else float(bandwidth)
        # the jitter after an ordinary resampling (regularised PF), and after a tempering
        # stage's, which always moves: without a move the stages would only duplicate
        self.reg_h = h if regularise else 0.0
        self.stage_h = h
        self.collapse_ess = float(collapse_ess)
        self.tempering, self.max_stages = bool(tempering), int(max_stages)
        self.temper_below = float(temper_below)
        self.rngs = [np.random.default_rng(np.random.SeedSequence([int(s), PF_STREAM]))
                     for s in seeds]
        N, M, n = self.N, self.M, self.n
        self.particles = np.zeros((N, M, n))
        self.logw = np.full((N, M), -math.log(M))
        self._x = np.zeros((N, n))
        self._P = np.zeros((N, n, n))
        self._stale = True
        self.log_likelihood = np.zeros(N)
        self.ess = np.full(N, float(M))
        self.resamples = np.zeros(N, np.int64)
        self.collapses = np.zeros(N, np.int64)
        self.zero_weights = np.zeros(N, np.int64)
        # scratch of the kernels
        self._tmp = np.zeros((M, n))
        self._idx = np.zeros(M, np.int64)
        self._cum = np.zeros(M)
        self._sx = np.zeros(n)
        self._sP = np.zeros((n, n))
        self._sL = np.zeros((n + 3, n))
        self._sS = np.zeros((3, n))
        self._out = np.zeros(2)

    # -- drawing

    def normals(self, d: int) -> Array:
        """(N, M, d) standard normals, each filter from its own stream."""
        return np.stack([g.standard_normal((self.M, d)) for g in self.rngs])

    def reset(self, x0: ArrayLike, P0: ArrayLike) -> None:
        """Particles drawn from N(x0, P0): x0 (N, n), P0 (N, n, n); counters cleared."""
        x0a = np.broadcast_to(np.asarray(x0, float), (self.N, self.n))
        L = np.linalg.cholesky(np.broadcast_to(np.asarray(P0, float), (self.N, self.n, self.n)))
        X = x0a[:, None, :] + np.einsum("nab,nmb->nma", L, self.normals(self.n))
        X[..., self.angular] = _wrap_all(X[..., self.angular])
        self.particles = np.ascontiguousarray(X)
        self.logw[:] = -math.log(self.M)
        for a in (self.log_likelihood, self.resamples, self.collapses, self.zero_weights):
            a[:] = 0
        self.ess[:] = self.M
        self._moments()

    # -- the filter

    def predict_with(self, fx: Callable[[Array, Array], Array], Q: ArrayLike) -> None:
        """Bootstrap proposal with a user's model: particles ← fx(particles (N, M, n),
        w (N, M, q)), w ~ N(0, Q), Q (q, q) or (N, q, q)."""
        Qa = np.asarray(Q, float)
        q = Qa.shape[-1]
        L = np.linalg.cholesky(np.broadcast_to(Qa, (self.N, q, q)))
        w = np.einsum("nab,nmb->nma", L, self.normals(q))
        X = np.asarray(fx(self.particles, w), float)
        X[..., self.angular] = _wrap_all(X[..., self.angular])
        self.particles = np.ascontiguousarray(X)
        self._moments()

    def update_loglik(self, ll: ArrayLike, ok: ArrayLike | None = None) -> NDArray[np.int64]:
        """Reweight by log-likelihoods ll (N, M) of the current particles where ok (N,), then
        resample where the ESS is below the threshold (one stage: tempering needs the
        likelihood as a function, see :meth:`update_with`). Returns (N,) codes: 0 used,
        2 no reading, 3 every likelihood zero (weights kept)."""
        lla = np.asarray(ll, float)
        return self.update_with(lambda: lla, ok, stages=1)

    def update_with(self, loglik: Callable[[], ArrayLike], ok: ArrayLike | None = None,
                    stages: int | None = None) -> NDArray[np.int64]:
        """:meth:`update_loglik` with ``loglik()`` → (N, M) evaluated on the current
        particles, once per stage of the tempering (``stages`` defaults to ``max_stages`` with
        tempering on, else 1)."""
        oka = np.ones(self.N, bool) if ok is None else np.asarray(ok, bool).reshape(self.N)
        left = np.where(oka, 1.0, 0.0)  # the likelihood's exponent still to apply
        codes = np.where(oka, USED, NOTHING).astype(np.int64)
        if stages is None:
            stages = self.max_stages if self.tempering else 1
        for stage in range(stages):
            act = left > 0.0
            if not act.any():
                break
            lla = np.array(np.broadcast_to(np.asarray(loglik(), float), (self.N, self.M)))
            lla[np.isnan(lla)] = -np.inf
            lam = left.copy()
            if stage < stages - 1:  # the last stage takes what remains
                step = np.ones(self.N)
                pf_tempering_step(self.logw, np.where(np.isfinite(lla), lla, -1e300), act,
                                  self.ess_threshold * self.M, self.temper_below * self.M,
                                  14, step)
                lam = np.where(act, np.minimum(left, step), lam)
            scaled = np.where(act[:, None] & (lam[:, None] > 0), lla, 0.0) * lam[:, None]
            # between stages every filter resamples (and moves, when regularised): the next
            # stage starts from equal weights on particles that have spread again
            zero = self._stage(np.ascontiguousarray(scaled), act, codes, act & (lam < left))
            left = np.where(act & ~zero, left - lam, 0.0)
            left[left < 1e-12] = 0.0
        self._moments()
        return codes

    def _stage(self, ll: Array, act: NDArray[np.bool_], codes: NDArray[np.int64],
               force: NDArray[np.bool_]) -> NDArray[np.bool_]:
        """One reweighting by ll (N, M) of the filters ``act``, then their resampling where
        the ESS is low. Returns (N,) the filters whose weights were all zero."""
        c = np.zeros(self.N, np.int64)
        inc = np.zeros(self.N)
        pf_reweight(self.logw, ll, np.ascontiguousarray(act), c, inc, self.ess, self._out)
        used = c == USED
        zero = act & (c == ALL_ZERO)
        self.log_likelihood[used] += inc[used]
        self.zero_weights += zero
        codes[zero] = ALL_ZERO
        self.collapses += used & (self.ess < self.collapse_ess)
        self._maybe_resample(used, force)
        return zero

    def update(self, k: int, z: ArrayLike, ok: ArrayLike, model: MeasurementModel
               ) -> NDArray[np.int64]:
        """Reweight by the sensor ``model``'s Gaussian likelihood of readings z (N, m), with
        the σ it gives at each particle's predicted reading (so a range-dependent σ carries
        its normalisation), angular residuals wrapped, and saturated ranges (≥ max_range)
        left out, as in the other filters. See :meth:`update_loglik` for the codes."""
        return self.update_with(lambda: gaussian_loglik(self.particles, z, model), ok)

    def _maybe_resample(self, used: NDArray[np.bool_], force: NDArray[np.bool_]) -> None:
        """Resample the filters used whose ESS is low (jitter reg_h), and the filters
        ``force``d between tempering stages (jitter stage_h)."""
        low = used & (self.ess < self.ess_threshold * self.M) & ~force
        for which, h in ((low, self.reg_h), (used & force, self.stage_h)):
            if not which.any():
                continue
            u = np.zeros((self.N, self.M))
            eps = np.zeros((self.N, self.M, self.n)) if h > 0 else np.zeros((self.N, 1, 1))
            for i in np.flatnonzero(which):
                u[i], e = self.resample_draws(int(i), h > 0)
                if e is not None:
                    eps[i] = e
            pf_resample(self.particles, self.logw, which, u, self.scheme, h, eps,
                        self.angular, self._tmp, self._idx, self._cum, self._sx, self._sP,
                        self._sL)
            self.resamples += which
            self.ess[which] = self.M

    def resample_draws(self, i: int, jitter: bool) -> tuple[Array, Array | None]:
        """Filter i's numbers of one resampling: M uniforms, and with ``jitter`` (M, n)
        normals for the kernel jitter (from its own generator, in that order)."""
        u = self.rngs[i].random(self.M)
        return u, (self.rngs[i].standard_normal((self.M, self.n)) if jitter else None)

    def _moments(self) -> None:
        self._stale = True

    def _refresh(self) -> None:
        if self._stale:
            pf_moments(self.particles, self.logw, self.angular, self._x, self._P, self._sS)
            self._stale = False

    @property
    def x(self) -> Array:
        """(N, n) the weighted mean (circular for angles), computed when read."""
        self._refresh()
        return self._x

    @property
    def P(self) -> Array:
        """(N, n, n) the weighted covariance (wrapped residuals), computed when read."""
        self._refresh()
        return self._P


class PoseParticleFilter(ParticleFilter):
    """The pose (x, y, θ) particle filter of the loop (:class:`~diffdrive.components.
    PoseEstimator`).

    Args:
        particles: as :class:`ParticleFilter`, and so are ``seeds``, ``resampling``,
            ``ess_threshold``, ``regularise``, ``bandwidth``, ``collapse_ess``,
            ``tempering``, ``max_stages`` and ``temper_below``.
        kinematic: the input is the commanded wheel rates (φ̇_L, φ̇_R) with noise
            (m_L, m_R, s_L, s_R), Q_u (N, 4, 4), rates (u + m)(1 + s) on the exact arc;
            otherwise the input is (v, ω) with Q_u (N, 2, 2), on the Euler step.
        l, r: the robot's half track and wheel radius.
        process_pose_std: (3,) an additive pose noise per step (``estimation.process_pose_std``).
    """

    def __init__(self, particles: int, seeds: Sequence[int], kinematic: bool, l: float,
                 r: float, process_pose_std: ArrayLike = (0.0, 0.0, 0.0),
                 resampling: Resampling = "systematic", ess_threshold: float = 0.5,
                 regularise: bool = False, bandwidth: float | None = None,
                 collapse_ess: float = 1.5, tempering: bool = False,
                 max_stages: int = 16, temper_below: float = 0.05) -> None:
        super().__init__(3, particles, seeds, (False, False, True), resampling, ess_threshold,
                         regularise, bandwidth, collapse_ess, tempering, max_stages,
                         temper_below)
        self.kinematic = bool(kinematic)
        self.model = ARC_WHEEL_RATES if kinematic else EULER_VELOCITY
        self.l, self.r = float(l), float(r)
        self.qp = np.ascontiguousarray(np.asarray(process_pose_std, float).reshape(3))
        nw = 4 if kinematic else 2
        self._S = np.zeros((1, 3 + nw))
        self._o = np.zeros((1, 3))

    def predict_with_heading(self, k: int, u: ArrayLike, Q_u: ArrayLike, dt: float,
                             z: ArrayLike, sigma: float, ok: ArrayLike | None = None
                             ) -> NDArray[np.int64]:
        """:meth:`predict` and the heading reading z (N, 1) of the step's end in one: the
        noise drawn from the reading's locally optimal proposal (:func:`pf_heading_proposal`,
        kinematic mode), then the weights by the exact importance ratio. Filters without a
        reading (ok False) take the plain prediction. Returns the update's codes."""
        if not self.kinematic:
            raise ValueError("the heading proposal is for the kinematic (wheel-rate) model")
        oka = np.ones(self.N, bool) if ok is None else np.asarray(ok, bool).reshape(self.N)
        Qa = np.broadcast_to(np.asarray(Q_u, float), (self.N, 4, 4))
        L = np.ascontiguousarray(np.linalg.cholesky(Qa + 1e-300 * np.eye(4)))
        ua = np.ascontiguousarray(np.broadcast_to(np.asarray(u, float), (self.N, 2)))
        za = np.ascontiguousarray(np.asarray(z, float).reshape(self.N))
        eps = self.normals(4)
        ll = np.zeros((self.N, self.M))
        X0 = self.particles.copy() if not oka.all() else None
        pf_heading_proposal(self.particles, eps, L, ua, self.l, self.r, float(dt), za,
                            float(sigma), self._S, self._o, ll, np.zeros((4, 4)),
                            np.zeros((4, 4)), np.zeros((3, 4)))
        if X0 is not None:  # no reading: the bootstrap move with the same normals
            Xn = X0[~oka]
            pf_pose_motion(Xn, np.ascontiguousarray(eps[~oka]), L[~oka], ua[~oka], self.model,
                           self.l, self.r, float(dt), self.qp, np.zeros((Xn.shape[0], 1, 3)),
                           self._S, self._o)
            self.particles[~oka] = Xn
        self._moments()
        return self.update_loglik(ll, oka)

    def predict(self, k: int, u: ArrayLike, Q_u: ArrayLike, dt: float) -> None:
        """Every particle through the loop's motion with its own draw of the input noise
        w ~ N(0, Q_u): u (N, 2), Q_u (N, nw, nw) (nw = 4 kinematic, 2 dynamic)."""
        nw = self._S.shape[1] - 3
        Qa = np.broadcast_to(np.asarray(Q_u, float), (self.N, nw, nw))
        L = np.ascontiguousarray(np.linalg.cholesky(Qa + 1e-300 * np.eye(nw)))
        e3 = self.normals(3) if np.any(self.qp > 0) else np.zeros((self.N, 1, 3))
        ua = np.ascontiguousarray(np.broadcast_to(np.asarray(u, float), (self.N, 2)))
        pf_pose_motion(self.particles, self.normals(nw), L, ua, self.model, self.l, self.r,
                       float(dt), self.qp, e3, self._S, self._o)
        self._moments()


def gaussian_loglik(X: Array, z: ArrayLike, model: MeasurementModel) -> Array:
    """Σ_b log N(z_b; h_b(x), σ_b(h(x))²) of particles X (N, M, n) for readings z (N, m)
    → (N, M). Angular residuals wrapped; components with z ≥ max_range (saturated beams,
    and NaN readings) left out."""
    N, M, n = X.shape
    za = np.ascontiguousarray(np.asarray(z, float).reshape(N, model.dim))
    Z = np.ascontiguousarray(np.asarray(model.h(X.reshape(N * M, n)), float)
                             .reshape(N, M, model.dim))
    sig = np.ascontiguousarray(np.broadcast_to(np.asarray(model.sigma(Z), float), Z.shape))
    out = np.zeros((N, M))
    pf_gaussian_loglik(Z, sig, za, np.ascontiguousarray(model.angular, dtype=bool),
                       float(model.max_range), out)
    return out


@entry
def pf_gaussian_loglik(Z: Array, sig: Array, z: Array, angular: NDArray[np.bool_],
                       max_range: float, out: Array) -> None:
    """out[i, j] = Σ_b log N(z[i, b]; Z[i, j, b], sig[i, j, b]²) over the components b with
    z[i, b] < max_range; angular residuals wrapped."""
    N, M, m = Z.shape
    for i in range(N):
        for j in range(M):
            acc = 0.0
            for b in range(m):
                zb = z[i, b]
                if not zb < max_range:
                    continue
                y = zb - Z[i, j, b]
                if angular[b]:
                    y = wrap(y)
                sg = sig[i, j, b]
                acc += -0.5 * (y / sg) ** 2 - math.log(sg) - 0.5 * _LOG_2PI
            out[i, j] = acc


def _wrap_all(a: Array) -> Array:
    return wrap_angle(a)
