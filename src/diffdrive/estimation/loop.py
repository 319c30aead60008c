"""The loop's filters, once, as compiled kernels on one member's small arrays.

The closed loop (``diffdrive.sim.loop``) runs its KF on V, its UKF (additive or augmented) and
its EKF on the pose through these functions. The general-purpose batched filters of this
package (:mod:`diffdrive.estimation.kf`, ``ukf``, ``ekf``), which take a user's own Python
models, are the public API; they are a separate implementation, and the tests compare the two.

Conventions: matrices are 2-D arrays at least as large as the dimension passed (``n``, ``m``);
only their leading n × n / m × n block is read or written. Return codes: 0 fine, 1 a covariance
was repaired (eigenvalues clipped), −1 non-finite or irreparable.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from diffdrive._jit import B1, F8, I8, M2, V1, typed_kernel
from diffdrive.angles import wrap
from diffdrive.models.kernels import arc_step, wheels_to_body

Array = NDArray[np.float64]

# Eigenvalue floor of a repair: max(MIN_EIG, REL_FLOOR · max|λ|), raised 100-fold up to
# MAX_ESCALATIONS times until the matrix factorises.
MIN_EIG = 1e-12
REL_FLOOR = 64.0 * float(np.finfo(np.float64).eps)
MAX_ESCALATIONS = 6
LOG_2PI = math.log(2.0 * math.pi)

# pose motion models of the pose filter
EULER_VELOCITY, ARC_WHEEL_RATES = 0, 1


@typed_kernel(f"boolean({M2}, {I8}, {M2})")
def cholesky(A: Array, n: int, L: Array) -> bool:
    """Lower Cholesky factor of A[:n, :n] (its lower triangle read) into L; False unless PD.

    n ≤ 3 (the pose, V and most measurements) take the same formulas written out, without the
    loops' bookkeeping: the loop spends a fifth of its time here.
    """
    if n <= 3:
        d0 = A[0, 0]
        if not d0 > 0.0:  # also NaN
            return False
        l00 = math.sqrt(d0)
        L[0, 0] = l00
        if n == 1:
            return True
        l10 = A[1, 0] / l00
        d1 = A[1, 1] - l10 * l10
        if not d1 > 0.0:
            return False
        l11 = math.sqrt(d1)
        L[0, 1] = 0.0
        L[1, 0] = l10
        L[1, 1] = l11
        if n == 2:
            return True
        l20 = A[2, 0] / l00
        l21 = (A[2, 1] - l20 * l10) / l11
        d2 = A[2, 2] - l20 * l20 - l21 * l21
        if not d2 > 0.0:
            return False
        L[0, 2] = 0.0
        L[1, 2] = 0.0
        L[2, 0] = l20
        L[2, 1] = l21
        L[2, 2] = math.sqrt(d2)
        return True
    for i in range(n):
        for j in range(i + 1):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                if not s > 0.0:  # also NaN
                    return False
                L[i, i] = math.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
        for j in range(i + 1, n):
            L[i, j] = 0.0
    return True


@typed_kernel(f"void({M2}, {I8})")
def symmetrize(A: Array, n: int) -> None:
    """A ← (A + Aᵀ)/2 in place."""
    for i in range(n):
        for j in range(i + 1, n):
            s = 0.5 * (A[i, j] + A[j, i])
            A[i, j] = s
            A[j, i] = s


@typed_kernel(f"boolean({M2}, {I8}, {I8})")
def all_finite(A: Array, n: int, m: int) -> bool:
    for i in range(n):
        for j in range(m):
            if not math.isfinite(A[i, j]):
                return False
    return True


@typed_kernel(f"void({M2}, {I8}, {M2}, {I8})")
def jacobi_eigen(A: Array, n: int, V: Array, vo: int) -> None:
    """Eigen-decomposition of the symmetric A[:n, :n] in place by cyclic Jacobi rotations: A
    becomes diag(λ), the eigenvectors (columns) go to V[vo:vo + n, 0:n]."""
    for i in range(n):
        for j in range(n):
            V[vo + i, j] = 1.0 if i == j else 0.0
    for _ in range(50):
        off = 0.0
        for p in range(n):
            for q in range(p + 1, n):
                off += A[p, q] * A[p, q]
        if off < 1e-300:
            return
        for p in range(n - 1):
            for q in range(p + 1, n):
                apq = A[p, q]
                if apq == 0.0:
                    continue
                theta = (A[q, q] - A[p, p]) / (2.0 * apq)
                if abs(theta) > 1e150:
                    t = 0.5 / theta
                else:
                    t = 1.0 / (abs(theta) + math.sqrt(theta * theta + 1.0))
                    if theta < 0.0:
                        t = -t
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for k in range(n):  # A ← Jᵀ A J
                    akp = A[k, p]
                    akq = A[k, q]
                    A[k, p] = c * akp - s * akq
                    A[k, q] = s * akp + c * akq
                for k in range(n):
                    apk = A[p, k]
                    aqk = A[q, k]
                    A[p, k] = c * apk - s * aqk
                    A[q, k] = s * apk + c * aqk
                for k in range(n):  # V ← V J
                    vkp = V[vo + k, p]
                    vkq = V[vo + k, q]
                    V[vo + k, p] = c * vkp - s * vkq
                    V[vo + k, q] = s * vkp + c * vkq


@typed_kernel(f"int64({M2}, {I8}, {M2})")
def repair(A: Array, n: int, L: Array) -> int:
    """Symmetrise A in place and factor it into L; clip its eigenvalues if it is not PD.

    L needs 2n + 1 rows: rows n … 2n − 1 hold the eigenvectors and the last row the eigenvalues
    during a repair. Returns 0 (positive definite), 1 (repaired) or −1 (not finite, or
    irreparable).
    """
    if not all_finite(A, n, n):
        return -1
    symmetrize(A, n)
    if cholesky(A, n, L):
        return 0
    last = L.shape[0] - 1
    jacobi_eigen(A, n, L, n)
    big = 0.0
    for k in range(n):
        L[last, k] = A[k, k]
        big = max(big, abs(A[k, k]))
    scale = 1.0
    for _ in range(MAX_ESCALATIONS):
        floor = scale * max(MIN_EIG, REL_FLOOR * big)
        for i in range(n):
            for j in range(n):
                acc = 0.0
                for k in range(n):
                    acc += L[n + i, k] * max(L[last, k], floor) * L[n + j, k]
                A[i, j] = acc
        symmetrize(A, n)
        if cholesky(A, n, L):
            return 1
        scale *= 100.0
    return -1


@typed_kernel(f"void({M2}, {I8}, {M2}, {M2})")
def inverse_from_cholesky(L: Array, n: int, out: Array, tmp: Array) -> None:
    """(L Lᵀ)⁻¹ = L⁻ᵀ L⁻¹ into out; tmp (≥ n × n) holds L⁻¹ (n ≤ 3 written out, as in
    :func:`cholesky`)."""
    if n <= 3:
        a = 1.0 / L[0, 0]  # L⁻¹ = [[a, 0, 0], [b, c, 0], [d, e, f]]
        if n == 1:
            out[0, 0] = a * a
            return
        c = 1.0 / L[1, 1]
        b = -L[1, 0] * a * c
        if n == 2:
            out[0, 0] = a * a + b * b
            out[0, 1] = b * c
            out[1, 0] = b * c
            out[1, 1] = c * c
            return
        f = 1.0 / L[2, 2]
        e = -L[2, 1] * c * f
        d = -(L[2, 0] * a + L[2, 1] * b) * f
        out[0, 0] = a * a + b * b + d * d
        out[1, 1] = c * c + e * e
        out[2, 2] = f * f
        out[0, 1] = out[1, 0] = b * c + d * e
        out[0, 2] = out[2, 0] = d * f
        out[1, 2] = out[2, 1] = e * f
        return
    for j in range(n):  # L⁻¹ column by column, forward substitution
        for i in range(n):
            if i < j:
                tmp[i, j] = 0.0
                continue
            s = 1.0 if i == j else 0.0
            for k in range(j, i):
                s -= L[i, k] * tmp[k, j]
            tmp[i, j] = s / L[i, i]
    for i in range(n):
        for j in range(i, n):
            acc = 0.0
            for k in range(j, n):
                acc += tmp[k, i] * tmp[k, j]
            out[i, j] = acc
            out[j, i] = acc


@typed_kernel(f"int64({V1}, {M2}, {I8}, {F8}, {M2}, {M2}, {M2})")
def merwe_points(x: Array, P: Array, n: int, c: float, L: Array, A: Array, X: Array) -> int:
    """Merwe scaled sigma points of (x, P) into X (2n + 1, ≥ n): X₀ = x, X_i = x + L_i,
    X_{n+i} = x − L_i, L the lower factor of c P with c = n + λ (Wan & van der Merwe 2000).

    A is scratch for c P (repaired if not PD). Returns the repair code.
    """
    for i in range(n):
        for j in range(n):
            A[i, j] = c * P[i, j]
    rc = repair(A, n, L)
    if rc < 0:
        return rc
    for i in range(n):
        X[0, i] = x[i]
    for k in range(n):
        for i in range(n):
            X[1 + k, i] = x[i] + L[i, k]
            X[1 + n + k, i] = x[i] - L[i, k]
    return rc


@typed_kernel(f"void({M2}, {I8}, {I8}, {V1}, {B1}, {V1}, boolean)")
def points_mean(X: Array, S: int, n: int, Wm: Array, angles: NDArray[np.bool_],
                out: Array, symmetric: bool) -> None:
    """Weighted mean of S points (S, ≥ n), centred on the first: X₀ + Σ_{s≥1} W_s (X_s − X₀)
    for linear components, wrap(θ₀ + atan2(Σ W_s sin δ_s, 1 − Σ W_s (1 − cos δ_s))) with
    δ_s = θ_s − θ₀ for angles. Centring keeps the digits that W₀ ≈ −10⁶ (α = 1e-3) would cancel
    in the plain sum, and equals it because Σ W = 1 (docs/model.md).

    ``symmetric``: the angles are symmetric about the first point's (Merwe points moved or
    measured alike), so their circular mean is that angle itself (Σ W sin(±δ) = 0), taken
    without trigonometry.
    """
    for i in range(n):
        x0 = X[0, i]
        if angles[i] and symmetric:
            out[i] = wrap(x0)
        elif angles[i]:
            ss = 0.0
            sc = 0.0
            for s in range(1, S):
                d = X[s, i] - x0
                ss += Wm[s] * math.sin(d)
                sc += Wm[s] * (1.0 - math.cos(d))
            out[i] = wrap(x0 + math.atan2(ss, 1.0 - sc))
        else:
            acc = 0.0
            for s in range(1, S):
                acc += Wm[s] * (X[s, i] - x0)
            out[i] = x0 + acc


@typed_kernel(f"void({M2}, {I8}, {I8}, {V1}, {B1}, {M2})")
def residuals(X: Array, S: int, n: int, mean: Array, angles: NDArray[np.bool_],
              out: Array) -> None:
    """out[s] = X[s] − mean, angle components wrapped."""
    for s in range(S):
        for i in range(n):
            d = X[s, i] - mean[i]
            out[s, i] = wrap(d) if angles[i] else d


@typed_kernel(f"void({I8}, {M2}, {I8}, {I8}, {F8}, {F8}, {F8}, {F8}, {F8}, {M2}, {I8})")
def motion(model: int, X: Array, s: int, nw: int, u0: float, u1: float, l: float, r: float,
           dt: float, out: Array, o: int) -> None:
    """The pose filter's process model for the point X[s, 0:3] with process noise
    X[s, 3:3 + nw], into out[o, 0:3] (rows, not views: a view per point costs more than the
    arithmetic).

    EULER_VELOCITY (dynamic mode, model.md §7): x + dt (v cos θ, v sin θ, ω) with
    (v, ω) = u + w. ARC_WHEEL_RATES (the problem set): the exact arc of the body velocity of the
    wheel rates (u + w_m)(1 + w_s).
    """
    if model == EULER_VELOCITY:
        v = u0 + (X[s, 3] if nw > 0 else 0.0)
        om = u1 + (X[s, 4] if nw > 0 else 0.0)
        th = X[s, 2]
        out[o, 0] = X[s, 0] + dt * v * math.cos(th)
        out[o, 1] = X[s, 1] + dt * v * math.sin(th)
        out[o, 2] = th + dt * om
    else:
        left = u0
        right = u1
        if nw > 0:
            left = (u0 + X[s, 3]) * (1.0 + X[s, 5])
            right = (u1 + X[s, 4]) * (1.0 + X[s, 6])
        v, om = wheels_to_body(left, right, l, r)
        out[o, 0], out[o, 1], out[o, 2] = arc_step(X[s, 0], X[s, 1], X[s, 2], v, om, dt)


@typed_kernel(f"void({V1}, {M2}, {F8}, {F8}, {F8}, {M2}, {M2})")
def _euler_symmetric(x: Array, L: Array, u0: float, u1: float, dt: float, X: Array,
                     Y: Array) -> None:
    """:func:`motion` (EULER_VELOCITY, no noise) of the 7 Merwe points of the pose: their
    headings are θ₀ ± δ_k (X_{1+k}, X_{4+k} = x ± L_k, δ_k = L[2, k]), so cos and sin follow by
    angle addition from those of θ₀ and δ_k (4 sincos instead of 7). The moved headings stay
    symmetric about θ₀ + dt ω (see ``points_mean(symmetric=True)``)."""
    c0 = math.cos(x[2])
    s0 = math.sin(x[2])
    a = dt * u0
    b = dt * u1
    Y[0, 0] = X[0, 0] + a * c0
    Y[0, 1] = X[0, 1] + a * s0
    Y[0, 2] = X[0, 2] + b
    for k in range(3):
        ck = math.cos(L[2, k])
        sk = math.sin(L[2, k])
        p = 1 + k
        q = 4 + k
        Y[p, 0] = X[p, 0] + a * (c0 * ck - s0 * sk)  # cos(θ₀ + δ)
        Y[p, 1] = X[p, 1] + a * (s0 * ck + c0 * sk)  # sin(θ₀ + δ)
        Y[p, 2] = X[p, 2] + b
        Y[q, 0] = X[q, 0] + a * (c0 * ck + s0 * sk)  # cos(θ₀ − δ)
        Y[q, 1] = X[q, 1] + a * (s0 * ck - c0 * sk)  # sin(θ₀ − δ)
        Y[q, 2] = X[q, 2] + b


@typed_kernel(f"int64({V1}, {M2}, {M2}, {M2}, {I8}, {I8}, {F8}, {F8}, {F8}, {F8}, {F8}, {F8}, "
              f"{V1}, {V1}, {B1}, {V1}, {M2}, {M2}, {M2}, {M2}, {M2}, {V1})")
def ukf_predict(x: Array, P: Array, Q: Array, Qw: Array, nw: int, model: int, u0: float,
                u1: float, l: float, r: float, dt: float, c: float, Wm: Array, Wc: Array,
                ang: NDArray[np.bool_], wk: Array, L: Array, A: Array, X: Array,
                Y: Array, D: Array, m_out: Array) -> int:
    """UKF time update of the pose (x (3,), P (3, 3)) in place.

    nw = 0: additive, points of (x, P), P ← Σ W_c d dᵀ + Q. nw > 0: augmented (Wan & van der
    Merwe 2000), points of ([x; 0], blockdiag(P, Qw)) with n = 3 + nw, then + Q.
    wk: (3 + nw,) scratch for the augmented mean; X, Y, D: (2n + 1, n) scratch.
    Returns the repair code (−1: nothing changed).
    """
    n = 3 + nw
    S = 2 * n + 1
    for i in range(n):  # the (augmented) mean and covariance, in wk and D
        wk[i] = x[i] if i < 3 else 0.0
        for j in range(n):
            if i < 3 and j < 3:
                D[i, j] = P[i, j]
            elif i >= 3 and j >= 3:
                D[i, j] = Qw[i - 3, j - 3]
            else:
                D[i, j] = 0.0
    rc = merwe_points(wk, D, n, c, L, A, X)
    if rc < 0:
        return rc
    symmetric = nw == 0 and model == EULER_VELOCITY
    if symmetric:
        _euler_symmetric(x, L, u0, u1, dt, X, Y)
    else:
        for s in range(S):
            motion(model, X, s, nw, u0, u1, l, r, dt, Y, s)
    points_mean(Y, S, 3, Wm, ang, m_out, symmetric)
    if not (math.isfinite(m_out[0]) and math.isfinite(m_out[1]) and math.isfinite(m_out[2])):
        return -1
    residuals(Y, S, 3, m_out, ang, D)
    for i in range(3):
        for j in range(i, 3):
            acc = 0.0
            for s in range(S):
                acc += Wc[s] * (D[s, i] * D[s, j])
            A[i, j] = acc + 0.5 * (Q[i, j] + Q[j, i])
            A[j, i] = A[i, j]
    rc2 = repair(A, 3, L)
    if rc2 < 0:
        return -1
    for i in range(3):
        x[i] = m_out[i]
        for j in range(3):
            P[i, j] = A[i, j]
    return 1 if (rc > 0 or rc2 > 0) else 0


@typed_kernel(f"Tuple((int64, float64))({M2}, {I8}, {M2}, {M2}, {M2}, {V1})")
def _inverse_and_nis(Sm: Array, m: int, Sinv: Array, L: Array, tmp: Array,
                     y: Array) -> tuple[int, float]:
    rc = repair(Sm, m, L)
    if rc < 0:
        return -1, math.nan
    inverse_from_cholesky(L, m, Sinv, tmp)
    nis = 0.0
    for i in range(m):
        for j in range(m):
            nis += y[i] * Sinv[i, j] * y[j]
    return rc, nis


@typed_kernel(f"Tuple((int64, float64))({V1}, {M2}, {I8}, {I8}, {M2}, {I8}, {V1}, {M2}, {V1}, "
              f"{V1}, {B1}, {B1}, {V1}, {M2}, {M2}, {V1}, {M2}, {M2}, {M2}, {M2}, {M2}, "
              f"boolean)")
def ukf_innovation(x: Array, X: Array, S: int, n: int, Z: Array, m: int, z: Array,
                   R: Array, Wm: Array, Wc: Array, ang_x: NDArray[np.bool_],
                   ang_z: NDArray[np.bool_], zhat: Array, dX: Array, dZ: Array, y: Array,
                   Sm: Array, Sinv: Array, C: Array, L: Array, tmp: Array,
                   symmetric: bool) -> tuple[int, float]:
    """Innovation of an unscented update from points X (S, n) around x and their measurements
    Z (S, m): ẑ, y = z − ẑ, S = Σ W_c (Z − ẑ)(Z − ẑ)ᵀ + R and its inverse, the cross-covariance
    C = Σ W_c (X − x)(Z − ẑ)ᵀ. Returns (repair code of S, NIS = yᵀ S⁻¹ y).

    ``symmetric``: the measured angles are symmetric about the first point's (a heading read
    directly off Merwe points), passed on to :func:`points_mean`.
    """
    points_mean(Z, S, m, Wm, ang_z, zhat, symmetric)
    residuals(Z, S, m, zhat, ang_z, dZ)
    residuals(X, S, n, x, ang_x, dX)
    for i in range(m):
        for j in range(m):
            acc = 0.0
            for s in range(S):
                acc += Wc[s] * (dZ[s, i] * dZ[s, j])
            Sm[i, j] = acc + R[i, j]
    for i in range(n):
        for j in range(m):
            acc = 0.0
            for s in range(S):
                acc += Wc[s] * (dX[s, i] * dZ[s, j])
            C[i, j] = acc
    for i in range(m):
        d = z[i] - zhat[i]
        y[i] = wrap(d) if ang_z[i] else d
    return _inverse_and_nis(Sm, m, Sinv, L, tmp, y)


@typed_kernel(f"Tuple((int64, float64))({M2}, {I8}, {M2}, {I8}, {M2}, {V1}, {M2}, {M2}, {M2}, "
              f"{M2}, {M2})")
def linear_innovation(P: Array, n: int, H: Array, m: int, R: Array, y: Array, Sm: Array,
                      Sinv: Array, C: Array, L: Array, tmp: Array) -> tuple[int, float]:
    """Innovation covariance of a (linearised) update: C = P Hᵀ, S = H C + R, its inverse and
    the NIS of the innovation y (given). Returns (repair code of S, NIS)."""
    for i in range(n):
        for j in range(m):
            acc = 0.0
            for k in range(n):
                acc += P[i, k] * H[j, k]
            C[i, j] = acc
    for i in range(m):
        for j in range(m):
            acc = 0.0
            for k in range(n):
                acc += H[i, k] * C[k, j]
            Sm[i, j] = acc + R[i, j]
    return _inverse_and_nis(Sm, m, Sinv, L, tmp, y)


@typed_kernel(f"void({M2}, {I8}, {M2}, {I8}, {M2})")
def gain(C: Array, n: int, Sinv: Array, m: int, K: Array) -> None:
    """K = C S⁻¹ (n × m)."""
    for i in range(n):
        for j in range(m):
            acc = 0.0
            for k in range(m):
                acc += C[i, k] * Sinv[k, j]
            K[i, j] = acc


@typed_kernel(f"int64({V1}, {M2}, {I8}, {M2}, {M2}, {I8}, {V1}, {I8}, {M2}, {M2})")
def correct_unscented(x: Array, P: Array, n: int, K: Array, C: Array, m: int, y: Array,
                      angle_index: int, A: Array, L: Array) -> int:
    """x ← x + K y, P ← P − K Cᵀ (repaired if needed); the angle component wrapped."""
    for i in range(n):
        acc = 0.0
        for k in range(m):
            acc += K[i, k] * y[k]
        A[i, 0] = x[i] + acc
    for i in range(n):
        if not math.isfinite(A[i, 0]):
            return -1
    for i in range(n):
        x[i] = wrap(A[i, 0]) if i == angle_index else A[i, 0]
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(m):
                acc += K[i, k] * C[j, k]
            A[i, j] = P[i, j] - acc
    rc = repair(A, n, L)
    if rc < 0:
        return -1
    for i in range(n):
        for j in range(n):
            P[i, j] = A[i, j]
    return rc


@typed_kernel(f"int64({V1}, {M2}, {I8}, {M2}, {M2}, {M2}, {I8}, {V1}, {I8}, {M2}, {M2}, {M2})")
def correct_joseph(x: Array, P: Array, n: int, K: Array, H: Array, R: Array, m: int,
                   y: Array, angle_index: int, A: Array, B: Array, L: Array) -> int:
    """x ← x + K y, P ← (I − K H) P (I − K H)ᵀ + K R Kᵀ (Joseph form, repaired if needed)."""
    for i in range(n):
        acc = 0.0
        for k in range(m):
            acc += K[i, k] * y[k]
        v = x[i] + acc
        if not math.isfinite(v):
            return -1
        A[i, 0] = v
    for i in range(n):
        x[i] = wrap(A[i, 0]) if i == angle_index else A[i, 0]
    for i in range(n):  # B = I − K H
        for j in range(n):
            acc = 0.0
            for k in range(m):
                acc += K[i, k] * H[k, j]
            B[i, j] = (1.0 if i == j else 0.0) - acc
    for i in range(n):  # A = (I − K H) P
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += B[i, k] * P[k, j]
            A[i, j] = acc
    for i in range(n):
        for j in range(n):
            a1 = 0.0
            for k in range(n):
                a1 += A[i, k] * B[j, k]
            a2 = 0.0
            for k in range(m):
                kr = 0.0
                for q in range(m):
                    kr += K[i, q] * R[q, k]
                a2 += kr * K[j, k]
            P[i, j] = a1 + a2
    return repair(P, n, L)


# The contaminated normal (1 − ε) N(0, S) + ε N(0, κ² S) of an innovation y (Box & Tiao 1968):
# an inlier with the filter's S, or with probability ε a misread, κ times as spread. With d =
# yᵀS⁻¹y its two densities differ only through d and the dimension m, so the log-likelihood of
# a reading and the posterior odds that it is an inlier are functions of (d, log det S).


@typed_kernel(f"float64({F8}, {I8}, {F8}, {F8})")
def inlier_logit(nis: float, m: int, log_eps: float, k2: float) -> float:
    """log [(1 − ε) N(y; 0, S) / (ε N(y; 0, κ² S))] for a reading of m components and NIS
    d = yᵀS⁻¹y: log(1 − ε) − log ε + ½ m log κ² − ½ d (1 − 1/κ²). ``log_eps`` = log ε
    (−inf: no outliers, +inf), ``k2`` = κ²."""
    if log_eps == -math.inf:
        return math.inf
    return (math.log1p(-math.exp(log_eps)) - log_eps + 0.5 * m * math.log(k2)
            - 0.5 * nis * (1.0 - 1.0 / k2))


@typed_kernel(f"float64({F8}, {I8}, {F8}, {F8})")
def inlier_probability(nis: float, m: int, log_eps: float, k2: float) -> float:
    """The posterior probability that a reading is an inlier of the contaminated normal,
    w = (1 − ε) N / ((1 − ε) N + ε N_out) = 1 / (1 + e^−a), a = :func:`inlier_logit`; 1 without
    outliers (``log_eps`` = −inf); 0 for a NaN NIS."""
    a = inlier_logit(nis, m, log_eps, k2)
    if not a == a:
        return 0.0
    if a >= 0.0:
        return 1.0 / (1.0 + math.exp(-a))
    e = math.exp(a)
    return e / (1.0 + e)


@typed_kernel(f"float64({F8}, {F8}, {I8}, {F8}, {F8})")
def contaminated_loglik(nis: float, logdet: float, m: int, log_eps: float,
                        k2: float) -> float:
    """log [(1 − ε) N(y; 0, S) + ε N(y; 0, κ² S)] from d = yᵀS⁻¹y and log det S, m components:
    log(1 − ε) + log N(y; 0, S) + log(1 + e^−a), a = :func:`inlier_logit` (the Gaussian's
    −½(d + log det S + m log 2π), Harvey 1989 eq. 3.4.7, alone when ``log_eps`` = −inf)."""
    ln = -0.5 * (nis + logdet + m * LOG_2PI)
    if log_eps == -math.inf:
        return ln
    t = -inlier_logit(nis, m, log_eps, k2)  # log(1 + e^t), without overflow
    soft = (t if t > 0.0 else 0.0) + math.log1p(math.exp(-abs(t)))
    return math.log1p(-math.exp(log_eps)) + ln + soft


@typed_kernel(f"void({V1}, {M2}, {I8}, {M2})")
def keep_prior(x: Array, P: Array, n: int, G: Array) -> None:
    """(x, P) into G: P in its first n rows, x in row n (for :func:`collapse_update`)."""
    for i in range(n):
        G[n, i] = x[i]
        for j in range(n):
            G[i, j] = P[i, j]


@typed_kernel(f"int64({V1}, {M2}, {I8}, {M2}, {F8}, {I8}, {M2})")
def collapse_update(x: Array, P: Array, n: int, G: Array, w: float, angle_index: int,
                    L: Array) -> int:
    """The updated (x, P) and the prior kept in G (:func:`keep_prior`) collapsed into the one
    Gaussian of the mixture w N(x, P) + (1 − w) N(x₀, P₀), by its moments, into (x, P):
    x ← x₀ + w Δ, P ← w P + (1 − w) P₀ + w(1 − w) Δ Δᵀ with Δ = x − x₀ = K y. The update of a
    reading that is an inlier with probability w and otherwise tells nothing of the state: the
    probabilistic data association filter's with one reading (Bar-Shalom & Tse 1975; Bar-Shalom,
    Daum & Huang 2009). Component ``angle_index`` wrapped. Returns the repair code
    of P."""
    for i in range(n):
        d = x[i] - G[n, i]
        G[n + 1, i] = wrap(d) if i == angle_index else d
    for i in range(n):
        v = G[n, i] + w * G[n + 1, i]
        x[i] = wrap(v) if i == angle_index else v
    c = w * (1.0 - w)
    for i in range(n):
        for j in range(n):
            P[i, j] = w * P[i, j] + (1.0 - w) * G[i, j] + c * G[n + 1, i] * G[n + 1, j]
    return repair(P, n, L)


@typed_kernel(f"int64({M2}, {I8}, {M2}, {M2}, {M2}, {M2}, {M2})")
def covariance_predict(P: Array, n: int, F: Array, Q: Array, A: Array, B: Array,
                       L: Array) -> int:
    """The covariance of a (linearised) time update into B: F P Fᵀ + Q, repaired if needed
    (P is not changed). A: (≥ n, ≥ n) scratch, L as :func:`repair`'s. Returns the repair
    code."""
    for i in range(n):  # A = F P
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += F[i, k] * P[k, j]
            A[i, j] = acc
    for i in range(n):  # B = A Fᵀ + Q
        for j in range(n):
            acc = 0.0
            for k in range(n):
                acc += A[i, k] * F[j, k]
            B[i, j] = acc + Q[i, j]
    return repair(B, n, L)


@typed_kernel(f"int64({V1}, {M2}, {I8}, {M2}, {V1}, {M2}, {M2}, {M2}, {M2})")
def linear_predict(x: Array, P: Array, n: int, F: Array, bu: Array, Q: Array, A: Array,
                   B: Array, L: Array) -> int:
    """Kalman time update in place: x ← F x + b (b = B u, given), P ← F P Fᵀ + Q
    (:func:`covariance_predict`). A, B: (≥ n, ≥ n) scratch. Returns the repair code; on −1
    (non-finite, irreparable) x and P are unchanged."""
    rc = covariance_predict(P, n, F, Q, A, B, L)
    if rc < 0:
        return -1
    for i in range(n):  # the new mean in A's first row (A is free again)
        acc = 0.0
        for k in range(n):
            acc += F[i, k] * x[k]
        v = acc + bu[i]
        if not math.isfinite(v):
            return -1
        A[0, i] = v
    for i in range(n):
        x[i] = A[0, i]
        for j in range(n):
            P[i, j] = B[i, j]
    return rc


@typed_kernel(f"Tuple((int64, float64, float64))({V1}, {M2}, {I8}, {M2}, {M2}, {I8}, {V1}, "
              f"{M2}, {M2}, {M2}, {M2}, {M2}, {M2}, {M2}, {M2})")
def linear_update(x: Array, P: Array, n: int, H: Array, R: Array, m: int, y: Array, S: Array,
                  Sinv: Array, C: Array, K: Array, L: Array, tmp: Array, A: Array,
                  B: Array) -> tuple[int, float, float]:
    """A Kalman measurement update in place from the innovation y = z − H x (given):
    :func:`linear_innovation`, :func:`gain`, :func:`correct_joseph` (no angle component), with
    S, Sinv, C, K holding S, S⁻¹, P Hᵀ and the gain afterwards. Returns (repair code, NIS,
    log N(y; 0, S) = −(NIS + log det S + m log 2π)/2); on −1 the log-likelihood is NaN."""
    rc, nis = linear_innovation(P, n, H, m, R, y, S, Sinv, C, L, tmp)
    if rc < 0:
        return -1, nis, math.nan
    logdet = 0.0
    for a in range(m):  # L is the Cholesky factor of the (repaired) S
        logdet += 2.0 * math.log(L[a, a])
    gain(C, n, Sinv, m, K)
    rc2 = correct_joseph(x, P, n, K, H, R, m, y, -1, A, B, L)
    if rc2 < 0:
        return -1, nis, math.nan
    return (1 if (rc > 0 or rc2 > 0) else 0), nis, -0.5 * (nis + logdet + m * LOG_2PI)


@typed_kernel(f"int64({V1}, {M2}, {M2}, {M2}, {I8}, {F8}, {F8}, {F8}, {F8}, {F8}, {M2}, {M2}, "
              f"{M2})")
def ekf_predict(x: Array, P: Array, F: Array, Q: Array, model: int, u0: float, u1: float,
                l: float, r: float, dt: float, A: Array, L: Array, tmp: Array) -> int:
    """EKF time update in place: x ← f(x, u), P ← F P Fᵀ + Q (:func:`covariance_predict`) with
    F = ∂f/∂x at the posterior (given by the caller). tmp: (≥ 5, 3) scratch."""
    tmp[4, 0], tmp[4, 1], tmp[4, 2] = x[0], x[1], x[2]
    motion(model, tmp, 4, 0, u0, u1, l, r, dt, tmp, 0)
    x0, x1, x2 = tmp[0, 0], tmp[0, 1], tmp[0, 2]
    if not (math.isfinite(x0) and math.isfinite(x1) and math.isfinite(x2)):
        return -1
    rc = covariance_predict(P, 3, F, Q, A, tmp, L)
    if rc < 0:
        return -1
    x[0], x[1], x[2] = x0, x1, wrap(x2)
    for i in range(3):
        for j in range(3):
            P[i, j] = tmp[i, j]
    return rc


@typed_kernel(f"float64({V1}, {M2}, {I8}, {M2}, {M2})")
def nees(e: Array, P: Array, n: int, L: Array, tmp: Array) -> float:
    """eᵀ P⁻¹ e = |L⁻¹ e|² with P = L Lᵀ, by forward substitution (NaN if P is not positive
    definite); tmp's first row holds L⁻¹ e."""
    if not cholesky(P, n, L):
        return math.nan
    acc = 0.0
    for i in range(n):  # w = L⁻¹ e, row by row; tmp[0] holds w
        s = e[i]
        for k in range(i):
            s -= L[i, k] * tmp[0, k]
        w = s / L[i, i]
        tmp[0, i] = w
        acc += w * w
    return acc
