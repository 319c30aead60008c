"""The posterior Cramér–Rao lower bound (PCRLB) of filtering, by its recursive information form.

Tichavský, Muravchik & Nehorai (1998), "Posterior Cramér–Rao bounds for discrete-time
nonlinear filtering", IEEE Trans. Signal Process. 46(5), eq. (21): the Bayesian information
J_k of the state x_k (E[(x̂_k − x_k)(x̂_k − x_k)ᵀ] ⪰ J_k⁻¹ for any estimator) obeys

    J_{k+1} = D22_k − D21_k (J_k + D11_k)⁻¹ D12_k,

with, for x_{k+1} = f_k(x_k) + w_k, w_k ~ N(0, Q_k), z_{k+1} = h(x_{k+1}) + v, v ~ N(0, R)
(their eqs. (33)–(35)), F_k = ∂f_k/∂x at the true x_k and H = ∂h/∂x at the true x_{k+1}:

    D11 = E[F_kᵀ Q_k⁻¹ F_k],  D12 = D21ᵀ = −E[F_kᵀ] Q_k⁻¹,  D22 = Q_k⁻¹ + E[Hᵀ R⁻¹ H],

the expectations over the true trajectories (Monte Carlo: one set of Jacobians per simulated
run). ``form="tichavsky"`` evaluates this. It needs Q_k invertible.

The loop's process noise enters through the wheel rates (motor noise and slip, (u + w_m)(1 +
w_s)), non-additive and of rank 2 in the 3-D pose: its linearisation Q_k = G_w Q_w G_wᵀ
(G_w = ∂f/∂w at w = 0, evaluated on each true trajectory) is singular, and D11, D22 do not
exist. ``form="singular"`` then uses the form that the matrix-inversion lemma gives for a
deterministic Jacobian (Tichavský et al. 1998, Sec. IV; Ristic, Arulampalam & Gordon 2004,
"Beyond the Kalman Filter", eq. (4.37) for singular Q):

    J_{k+1} = (E[Q_k] + F̄_k J_k⁻¹ F̄_kᵀ)⁻¹ + E[Hᵀ R⁻¹ H],   F̄_k = E[F_k],

which needs only J_k and E[Q_k] + F̄ J⁻¹ F̄ᵀ invertible. Both forms equal the Kalman filter's
information P⁻¹ on a linear-Gaussian model; they differ only by how the Jacobians' spread
over the trajectories enters (docs/model.md). ``form="auto"`` takes "tichavsky" when every
Q_k is well conditioned, "singular" otherwise.

A measurement whose σ depends on the state (the range finders, σ(ρ) = hypot(σ_abs, σ_rel ρ))
carries the Gaussian's full Fisher information, Hᵀ H (1/σ² + 2 σ'(ρ)²/σ²) per beam.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from diffdrive.angles import wrap_angle
from diffdrive.models.kinematics import arc_jacobians, wheels_to_body
from diffdrive.models.params import RobotParams
from diffdrive.sensors import kernels as sk
from diffdrive.sensors.kernels import RangeParams

Array = NDArray[np.float64]
Form = Literal["auto", "tichavsky", "singular"]
# a Q_k whose condition number exceeds this counts as singular for form="auto"
COND_MAX = 1e12


def information_recursion(J0: ArrayLike, F: ArrayLike, Q: ArrayLike, Jz: ArrayLike,
                          form: Form = "auto") -> tuple[Array, str]:
    """The Bayesian information J_k, k = 0 … T, of the recursion above.

    Args:
        J0: (n, n) the information at step 0 (the prior's P0⁻¹ plus any reading at step 0).
        F: (T, R, n, n) ∂f_k/∂x on R true trajectories, for the steps k → k + 1.
        Q: (T, R, n, n) the process noise covariance of those steps.
        Jz: (T, R, n, n) the readings' Fisher information Hᵀ R⁻¹ H at step k + 1.
        form: "tichavsky", "singular" or "auto" (see the module).
    Returns:
        (J (T + 1, n, n), the form used).
    """
    Fa, Qa, Jza = (np.asarray(a, float) for a in (F, Q, Jz))
    T, _, n, _ = Fa.shape
    if form == "auto":
        cond = np.linalg.cond(Qa.reshape(-1, n, n)) if T else np.zeros(1)
        form = "tichavsky" if bool(np.all(cond < COND_MAX)) else "singular"
    J = np.zeros((T + 1, n, n))
    J[0] = np.asarray(J0, float)
    Jz_mean = Jza.mean(axis=1)
    if form == "tichavsky":
        Qi = np.linalg.inv(Qa)
        for k in range(T):
            d11 = np.mean(np.swapaxes(Fa[k], -1, -2) @ Qi[k] @ Fa[k], axis=0)
            d12 = -np.mean(np.swapaxes(Fa[k], -1, -2) @ Qi[k], axis=0)
            d22 = np.mean(Qi[k], axis=0) + Jz_mean[k]
            J[k + 1] = _sym(d22 - d12.T @ np.linalg.solve(J[k] + d11, d12))
        return J, form
    if form != "singular":
        raise ValueError(f"form must be 'auto', 'tichavsky' or 'singular', got {form!r}")
    Fm = Fa.mean(axis=1)
    Qm = Qa.mean(axis=1)
    for k in range(T):
        pred = Qm[k] + Fm[k] @ np.linalg.solve(J[k], Fm[k].T)
        J[k + 1] = _sym(np.linalg.inv(_sym(pred)) + Jz_mean[k])
    return J, form


def _sym(A: Array) -> Array:
    return 0.5 * (A + np.swapaxes(A, -1, -2))


@dataclass
class PoseBound:
    """The PCRLB of the pose over a run.

    Attributes:
        J: (T + 1, 3, 3) the Bayesian information per step; bound: its inverse.
        std: (T + 1, 3) √diag(bound): the lowest achievable RMSE of x, y, θ per step.
        position: (T + 1,) √(bound_xx + bound_yy): the lowest position RMSE.
        form: the recursion's form used.
    """

    J: Array
    bound: Array
    std: Array
    position: Array
    form: str


def wheel_noise_jacobian(u: Array, l: float, r: float) -> Array:
    """∂(v, ω)/∂(m_L, m_R, s_L, s_R) at w = 0 of the rates (u + m)(1 + s): u (K, 2) → (K, 2, 4).
    ∂φ̇/∂m = I, ∂φ̇/∂s = diag(u), times ∂(v, ω)/∂φ̇ of the wheel model."""
    K = u.shape[0]
    dV = np.array([[0.5 * r, 0.5 * r], [-0.5 * r / l, 0.5 * r / l]])
    Gw = np.zeros((K, 2, 4))
    Gw[:, :, 0:2] = dV
    Gw[:, :, 2] = dV[:, 0] * u[:, 0:1]
    Gw[:, :, 3] = dV[:, 1] * u[:, 1:2]
    return Gw


def pose_pcrlb(truth: ArrayLike, u: ArrayLike, dt: float, robot: RobotParams, P0: ArrayLike,
               Q_w: ArrayLike, process_pose_std: ArrayLike = (0.0, 0.0, 0.0),
               heading_sigma: float | None = None,
               ranges: tuple[Array, Array, Array, Array, Array, RangeParams] | None = None,
               form: Form = "auto") -> PoseBound:
    """The PCRLB of the kinematic-mode pose (the problem set's model): the exact arc of the
    wheel rates (u + w_m)(1 + w_s), w = (m_L, m_R, s_L, s_R) ~ N(0, Q_w), plus an additive
    pose noise, observed by a heading sensor and range finders.

    Args:
        truth: (T + 1, R, 3) true poses of R runs (the Monte Carlo over trajectories).
        u: (T, 2) or (T, R, 2) the commanded wheel rates (φ̇_L, φ̇_R) of the steps k → k + 1.
        dt: the step; robot: its l and r.
        P0: (3, 3) the prior's covariance at step 0.
        Q_w: (4, 4) the true motor-noise and slip covariance.
        process_pose_std: (3,) a true additive pose noise per step.
        heading_sigma: the heading sensor's true σ (None: no heading sensor).
        ranges: (beams (B,), starts, ends, lengths, normals, RangeParams with the true
            σ_abs, σ_rel in sigma_abs, sigma_rel) or None.
        form: the recursion's form.
    """
    X = np.asarray(truth, float)
    T1, R, _ = X.shape
    T = T1 - 1
    ua = np.broadcast_to(np.asarray(u, float).reshape(T, -1, 2), (T, R, 2)).reshape(T * R, 2)
    Vb = wheels_to_body(ua, robot)
    F, G = arc_jacobians(X[:-1].reshape(T * R, 3), Vb[:, 0], Vb[:, 1], dt)
    Gw = G @ wheel_noise_jacobian(ua, robot.l, robot.r)
    Q = Gw @ np.asarray(Q_w, float) @ np.swapaxes(Gw, 1, 2)
    Q = Q + np.diag(np.asarray(process_pose_std, float) ** 2)
    Jz = measurement_information(X[1:].reshape(T * R, 3), heading_sigma, ranges)
    J0 = np.linalg.inv(np.asarray(P0, float))
    J, used = information_recursion(J0, F.reshape(T, R, 3, 3), Q.reshape(T, R, 3, 3),
                                    Jz.reshape(T, R, 3, 3), form)
    bound = np.asarray(np.linalg.inv(J), np.float64)  # numpy 2's stubs: floating[Any]
    std = np.sqrt(np.maximum(np.diagonal(bound, axis1=1, axis2=2), 0.0))
    return PoseBound(J, bound, std, np.sqrt(np.maximum(bound[:, 0, 0] + bound[:, 1, 1], 0.0)),
                     used)


def measurement_information(poses: Array, heading_sigma: float | None,
                            ranges: tuple[Array, Array, Array, Array, Array, RangeParams] | None
                            ) -> Array:
    """Σ over sensors of the Fisher information of one reading at each pose (K, 3) → (K, 3, 3):
    the heading's e_θ e_θᵀ/σ², each unsaturated beam's Hᵀ H (1/σ² + 2 σ'²/σ²) with
    σ = hypot(σ_abs, σ_rel ρ), σ' = σ_rel² ρ/σ (a Gaussian whose variance depends on x)."""
    K = poses.shape[0]
    Jz = np.zeros((K, 3, 3))
    if heading_sigma is not None:
        Jz[:, 2, 2] += 1.0 / heading_sigma**2
    if ranges is not None:
        beams, starts, ends, lengths, normals, rp = ranges
        B = beams.shape[0]
        rho = np.zeros((K, B))
        H = np.zeros((K, B, 3))
        sk.ranges_jacobian_all(np.ascontiguousarray(poses), beams, starts, ends, lengths,
                               normals, rp, rho, H, np.zeros(3))
        sig = np.hypot(rp.sigma_abs, rp.sigma_rel * rho)
        dsig = rp.sigma_rel**2 * rho / sig
        info = np.where(np.isfinite(rho) & (rho < rp.max_range),
                        (1.0 + 2.0 * dsig**2) / sig**2, 0.0)
        Jz += np.einsum("kb,kbi,kbj->kij", info, H, H)
    return Jz


def efficiency(est: ArrayLike, truth: ArrayLike, bound: PoseBound,
               alive: ArrayLike | None = None, first: int = 1) -> dict[str, float]:
    """RMSE over √bound, averaged over the steps k ≥ first (1 is the best possible).

    Args:
        est, truth: (T + 1, R, 3) estimates and true poses (θ errors wrapped).
        bound: the PCRLB of those runs.
        alive: (T + 1, R) the runs counted at each step (default all).
    Returns:
        {"position", "x", "y", "theta"}: the time-averaged RMSE(k)/√bound(k).
    """
    e = np.asarray(est, float) - np.asarray(truth, float)
    e[..., 2] = wrap_angle(e[..., 2])
    a = np.ones(e.shape[:2], bool) if alive is None else np.asarray(alive, bool)
    cnt = np.maximum(a.sum(axis=1), 1)
    ms = np.where(a[..., None], e**2, 0.0).sum(axis=1) / cnt[:, None]  # (T + 1, 3)
    out: dict[str, float] = {}
    sl = slice(first, None)
    out["position"] = float(np.mean(np.sqrt(ms[sl, 0] + ms[sl, 1]) / bound.position[sl]))
    for i, c in enumerate(("x", "y", "theta")):
        out[c] = float(np.mean(np.sqrt(ms[sl, i]) / bound.std[sl, i]))
    return out


def rmse_per_step(est: ArrayLike, truth: ArrayLike, alive: ArrayLike | None = None
                  ) -> Array:
    """(T + 1, 4) RMSE over the runs per step of position, x, y, θ (θ wrapped)."""
    e = np.asarray(est, float) - np.asarray(truth, float)
    e[..., 2] = wrap_angle(e[..., 2])
    a = np.ones(e.shape[:2], bool) if alive is None else np.asarray(alive, bool)
    cnt = np.maximum(a.sum(axis=1), 1)
    ms = np.where(a[..., None], e**2, 0.0).sum(axis=1) / cnt[:, None]
    return np.sqrt(np.column_stack([ms[:, 0] + ms[:, 1], ms]))


__all__: Sequence[str] = ("PoseBound", "efficiency", "information_recursion",
                          "measurement_information", "pose_pcrlb", "rmse_per_step",
                          "wheel_noise_jacobian")
