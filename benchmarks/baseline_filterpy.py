"""Baseline: the paper's closed loop written as a user would, with FilterPy.

One differential-drive robot, a plain Python ``for`` loop over time steps, scalar ``math``
for the controller and the plant, FilterPy's :class:`~filterpy.kalman.KalmanFilter` on the
body velocities V = (v, ω) and :class:`~filterpy.kalman.UnscentedKalmanFilter` with
``MerweScaledSigmaPoints(3, alpha=1e-3, beta=2, kappa=0)`` on the pose P = (x, y, θ).

This module deliberately does **not** import ``diffdrive``: it is an independent
implementation of the formulation in the project's reference model (torque dynamics,
bioinspired backstepping with a shunting neuron, torque controller, KF on V, UKF on P), so
that the batched engine's noise-free numbers can be checked against it, and so that a
benchmark can time it (µs per robot-step) against the engine.

Discretization, per step k (t = k·dt):

1. reference at t (a straight line);
2. estimates P̂, V̂ (filter posteriors, or the true state with ``use_filters=False``);
3. tracking errors from P̂ (e_θ wrapped to (−π, π]), rotated into the robot frame;
4. kinematic law (bioinspired or conventional backstepping);
5. analytic derivatives v̇_r, ω̇_r from the error dynamics evaluated with V̂;
6. torque law;
7. plant: V is Euler-stepped with the accelerations held over the step, the pose is
   integrated with classic RK4 with V varying linearly over the step (θ is not wrapped);
8. shunting neuron: exact solution with e_D held over the step;
9. filters: KF predict (u = commanded τ) and update (encoders), then UKF predict (input V̂,
   process noise from the KF covariance plus slip) and update (pose sensor).

Recorded arrays have ``steps + 1`` rows: row k holds the state at t_k and the quantities the
controller computes from it. The last row (t = steps·dt) is evaluated but not applied.

Random draws use ``numpy.random.default_rng(seed)``; on every applied step, in this order:
the torque disturbance (2 standard normals), the encoder noise (2), the pose-sensor noise
(3), each scaled by its σ. All seven are drawn on every step, whether or not the filters run
and whether or not ``noise`` is on, so the stream does not depend on those switches.

Parameters are the ``xu2020`` preset (Xu, Yang and Gadsden, IEEE Access 8 (2020) 125899, with
the report's garbled "l = 0.1" read as the inertia I): m = 10 kg, I = 0.1 kg·m², l = 1 m
(half the wheel separation), r = 1 m.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable

import numpy as np
from filterpy.kalman import KalmanFilter, MerweScaledSigmaPoints, UnscentedKalmanFilter

__all__ = [
    "DEFAULT_NOISE",
    "GAINS",
    "PARAMS",
    "run_baseline",
    "final_position_error",
    "straight_line_reference",
    "time_baseline",
    "ukf_alone_filterpy",
    "wrap_angle",
]

#: Robot parameters, preset ``xu2020``: mass m, inertia I, half wheel separation l, radius r.
PARAMS: dict[str, float] = {"m": 10.0, "I": 0.1, "l": 1.0, "r": 1.0}

#: Controller gains from the report (C1 only for the conventional law).
GAINS: dict[str, float] = {
    "C1": 5.0,
    "C2": 5.0,
    "C3": 2.0,
    "A": 5.0,
    "B": 3.0,
    "D": 3.0,
    "C4": 5.0,
    "C5": 5.0,
}

#: Default noise standard deviations (keyword arguments of :func:`run_baseline`).
DEFAULT_NOISE: dict[str, float] = {
    "sigma_tau": 0.5,  # torque disturbance per wheel [N·m]
    "sigma_enc_v": 0.02,  # encoder-derived v [m/s]
    "sigma_enc_omega": 0.02,  # encoder-derived ω [rad/s]
    "sigma_p": 0.05,  # pose sensor x, y [m]
    "sigma_p_theta": 0.02,  # pose sensor θ [rad]
    "sigma_slip_xy": 1e-3,  # UKF process noise on x, y per step [m]
    "sigma_slip_theta": 1e-3,  # UKF process noise on θ per step [rad]
}

#: Floor on every σ used in a filter's Q or R (never in the simulated draws).
SIGMA_FLOOR = 1e-6
#: Diagonal floor added to the KF process covariance.
KF_Q_FLOOR = 1e-9

TWO_PI = 2.0 * math.pi

Reference = tuple[float, float, float, float, float, float, float]


def wrap_angle(a: float) -> float:
    """Wrap an angle to the half-open interval (−π, π]."""
    w = math.remainder(a, TWO_PI)
    if w <= -math.pi:
        w += TWO_PI
    return w


def straight_line_reference(
    t: float,
    x0: float = 0.0,
    y0: float = 4.0,
    heading: float = 0.0,
    speed: float = 1.0,
) -> Reference:
    """Straight-line reference from (x0, y0) along ``heading`` at constant ``speed``.

    Returns ``(x_d, y_d, θ_d, v_d, ω_d, v̇_d, ω̇_d)`` at time ``t``. The defaults are the
    "paper-straight" reference: x_d = t, y_d = 4, θ_d = 0, v_d = 1, ω_d = 0.
    """
    c, s = math.cos(heading), math.sin(heading)
    return (x0 + speed * t * c, y0 + speed * t * s, heading, speed, 0.0, 0.0, 0.0)


def _residual_pose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Difference of two poses (or pose measurements) with the θ component wrapped."""
    y = a - b
    y[2] = wrap_angle(float(y[2]))
    return y


def _mean_pose(sigmas: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Weighted mean of pose sigma points, with the circular mean for θ."""
    x = np.empty(3)
    x[0] = np.dot(weights, sigmas[:, 0])
    x[1] = np.dot(weights, sigmas[:, 1])
    x[2] = math.atan2(
        float(np.dot(weights, np.sin(sigmas[:, 2]))),
        float(np.dot(weights, np.cos(sigmas[:, 2]))),
    )
    return x


def _fx_pose(p: np.ndarray, dt: float, v: float = 0.0, omega: float = 0.0) -> np.ndarray:
    """UKF process model: Euler step of the unicycle kinematics driven by V̂ = (v, ω)."""
    th = p[2]
    return np.array([p[0] + dt * v * math.cos(th), p[1] + dt * v * math.sin(th), th + dt * omega])


def _hx_pose(p: np.ndarray) -> np.ndarray:
    """UKF measurement model: the pose sensor measures the pose itself."""
    return p


def _make_pose_ukf(
    dt: float, p0: np.ndarray, p0_cov: np.ndarray, r_cov: np.ndarray
) -> UnscentedKalmanFilter:
    """Build the 3-state pose UKF (scaled sigma points α=1e-3, β=2, κ=0)."""
    points = MerweScaledSigmaPoints(3, alpha=1e-3, beta=2.0, kappa=0.0)
    ukf = UnscentedKalmanFilter(
        dim_x=3,
        dim_z=3,
        dt=dt,
        hx=_hx_pose,
        fx=_fx_pose,
        points=points,
        x_mean_fn=_mean_pose,
        z_mean_fn=_mean_pose,
        residual_x=_residual_pose,
        residual_z=_residual_pose,
    )
    ukf.x = np.array(p0, dtype=float)
    ukf.P = np.array(p0_cov, dtype=float)
    ukf.R = np.array(r_cov, dtype=float)
    return ukf


def _noise_sigmas(noise: bool, noise_kw: dict[str, float]) -> dict[str, float]:
    """Merge user noise keywords with the defaults; zero them all if ``noise`` is off."""
    unknown = set(noise_kw) - set(DEFAULT_NOISE)
    if unknown:
        raise TypeError(f"unknown noise keyword(s): {sorted(unknown)}")
    sig = {**DEFAULT_NOISE, **noise_kw}
    if not noise:
        sig = dict.fromkeys(sig, 0.0)
    return sig


def run_baseline(
    steps: int = 1000,
    dt: float = 0.01,
    seed: int = 0,
    use_filters: bool = True,
    kinematic: str = "bioinspired",
    noise: bool = True,
    reference: Callable[[float], Reference] = straight_line_reference,
    normals: np.ndarray | None = None,
    **noise_kw: float,
) -> dict[str, np.ndarray]:
    """Run the closed loop for one robot and return per-step arrays.

    Parameters
    ----------
    steps, dt:
        Number of applied steps and time step [s].
    seed:
        Seed of ``numpy.random.default_rng``.
    use_filters:
        If True the controller uses the KF/UKF posteriors; otherwise the true state.
    kinematic:
        ``"bioinspired"`` (shunting neuron, v_r = v_s + v_d cos e_θ) or ``"conventional"``
        (v_r = C1 e_D + v_d cos e_θ).
    noise:
        If False every σ is 0 in the simulation; the filters (if used) keep Q/R built from
        σ floored at :data:`SIGMA_FLOOR` so that they stay well-posed.
    reference:
        Callable ``t -> (x_d, y_d, θ_d, v_d, ω_d, v̇_d, ω̇_d)``; default "paper-straight".
    normals:
        Optional (steps, 7) standard normals used instead of the generator's draws, in the
        same order (τ_d, β, γ); lets a test feed both loops identical noise.
    **noise_kw:
        Overrides of :data:`DEFAULT_NOISE`.

    Returns
    -------
    dict of 1-D arrays of length ``steps + 1`` (row k at t_k): ``t, x, y, theta, v, omega,
    v_s, v_cmd, omega_cmd, vdot_cmd, omegadot_cmd, tau_R, tau_L, e_D, e_L, e_theta, x_d, y_d,
    theta_d`` and, when filtering, ``x_hat, y_hat, theta_hat, v_hat, omega_hat``. Torques are
    the commanded ones (without the disturbance).
    """
    if kinematic not in ("bioinspired", "conventional"):
        raise ValueError(f"unknown kinematic law {kinematic!r}")
    bio = kinematic == "bioinspired"
    sig = _noise_sigmas(noise, noise_kw)

    m, inertia, l, r = PARAMS["m"], PARAMS["I"], PARAMS["l"], PARAMS["r"]
    c1, c2, c3 = GAINS["C1"], GAINS["C2"], GAINS["C3"]
    n_a, n_b, n_d = GAINS["A"], GAINS["B"], GAINS["D"]
    c4, c5 = GAINS["C4"], GAINS["C5"]
    k_lin = m * r / 2.0  # τ_R + τ_L = m r a
    k_ang = inertia * r / (2.0 * l)  # τ_R − τ_L = (I r / l) b
    inv_mr = 1.0 / (m * r)
    l_ir = l / (inertia * r)

    rng = np.random.default_rng(seed)
    s_tau, s_ev, s_ew = sig["sigma_tau"], sig["sigma_enc_v"], sig["sigma_enc_omega"]
    s_p, s_pth = sig["sigma_p"], sig["sigma_p_theta"]

    # True state.
    x, y, th = 0.0, 3.0, 0.0
    v, w = 0.0, 0.0
    v_s = 0.0

    kf: KalmanFilter | None = None
    ukf: UnscentedKalmanFilter | None = None
    q_slip = np.zeros((3, 3))
    if use_filters:
        fl = {k: max(val, SIGMA_FLOOR) for k, val in sig.items()}
        minv_b = np.array([[inv_mr, inv_mr], [l_ir, -l_ir]])
        kf = KalmanFilter(dim_x=2, dim_z=2, dim_u=2)
        kf.x = np.zeros(2)
        kf.P = np.diag([1e-4, 1e-4])
        kf.F = np.eye(2)
        kf.B = dt * minv_b
        kf.H = np.eye(2)
        tau_cov = np.diag([fl["sigma_tau"] ** 2, fl["sigma_tau"] ** 2])
        kf.Q = dt**2 * minv_b @ tau_cov @ minv_b.T + KF_Q_FLOOR * np.eye(2)
        kf.R = np.diag([fl["sigma_enc_v"] ** 2, fl["sigma_enc_omega"] ** 2])
        ukf = _make_pose_ukf(
            dt,
            np.array([x, y, th]),
            np.diag([1e-4, 1e-4, 1e-4]),
            np.diag([fl["sigma_p"] ** 2, fl["sigma_p"] ** 2, fl["sigma_p_theta"] ** 2]),
        )
        q_slip = np.diag(
            [fl["sigma_slip_xy"] ** 2, fl["sigma_slip_xy"] ** 2, fl["sigma_slip_theta"] ** 2]
        )

    base_keys = [
        "t", "x", "y", "theta", "v", "omega", "v_s", "v_cmd", "omega_cmd", "vdot_cmd",
        "omegadot_cmd", "tau_R", "tau_L", "e_D", "e_L", "e_theta", "x_d", "y_d", "theta_d",
    ]  # fmt: skip
    hat_keys = ["x_hat", "y_hat", "theta_hat", "v_hat", "omega_hat"] if use_filters else []
    rec: dict[str, list[float]] = {k: [] for k in base_keys + hat_keys}

    for k in range(steps + 1):
        t = k * dt
        # 1. reference
        x_d, y_d, th_d, v_d, w_d, vdot_d, wdot_d = reference(t)
        # 2. estimates
        if ukf is not None and kf is not None:
            xh, yh, thh = float(ukf.x[0]), float(ukf.x[1]), float(ukf.x[2])
            vh, wh = float(kf.x[0]), float(kf.x[1])
        else:
            xh, yh, thh, vh, wh = x, y, th, v, w
        # 3. errors in the robot frame
        ex, ey = x_d - xh, y_d - yh
        e_th = wrap_angle(th_d - thh)
        ct, st = math.cos(thh), math.sin(thh)
        e_d = ct * ex + st * ey
        e_l = -st * ex + ct * ey
        cos_e, sin_e = math.cos(e_th), math.sin(e_th)
        # 4. kinematic law
        if bio:
            v_r = v_s + v_d * cos_e
        else:
            v_r = c1 * e_d + v_d * cos_e
        w_r = w_d + c2 * v_d * e_l + c3 * v_d * sin_e
        # 5. analytic derivatives with (v̂, ω̂)
        ed_dot = wh * e_l - vh + v_d * cos_e
        el_dot = -wh * e_d + v_d * sin_e
        eth_dot = w_d - wh
        f = e_d if e_d > 0.0 else 0.0
        g = -e_d if e_d < 0.0 else 0.0
        if bio:
            vs_dot = -n_a * v_s + (n_b - v_s) * f - (n_d + v_s) * g
            vr_dot = vs_dot + vdot_d * cos_e - v_d * sin_e * eth_dot
        else:
            vr_dot = c1 * ed_dot + vdot_d * cos_e - v_d * sin_e * eth_dot
        wr_dot = (
            wdot_d
            + c2 * (vdot_d * e_l + v_d * el_dot)
            + c3 * (vdot_d * sin_e + v_d * cos_e * eth_dot)
        )
        # 6. torque law
        a = vr_dot + c4 * (v_r - vh)
        b = wr_dot + c5 * (w_r - wh)
        tau_r = k_lin * a + k_ang * b
        tau_l = k_lin * a - k_ang * b

        row = (
            t, x, y, th, v, w, v_s, v_r, w_r, vr_dot, wr_dot, tau_r, tau_l, e_d, e_l, e_th,
            x_d, y_d, th_d,
        )  # fmt: skip
        for key, val in zip(base_keys, row, strict=True):
            rec[key].append(val)
        for key, val in zip(hat_keys, (xh, yh, thh, vh, wh), strict=False):
            rec[key].append(val)
        if k == steps:
            break

        # Random draws, fixed order: τ_d (2), β (2), γ (3).
        draw = rng.standard_normal(7) if normals is None else normals[k]
        d_r, d_l, b_v, b_w, g_x, g_y, g_th = draw

        # 7. plant: V Euler with held accelerations, pose RK4 with V linear over the step
        tr_app = tau_r + s_tau * d_r
        tl_app = tau_l + s_tau * d_l
        v_dot = (tr_app + tl_app) * inv_mr
        w_dot = l_ir * (tr_app - tl_app)
        v1, w1 = v + dt * v_dot, w + dt * w_dot
        vm, wm = 0.5 * (v + v1), 0.5 * (w + w1)
        h2 = 0.5 * dt
        k1x, k1y, k1t = v * math.cos(th), v * math.sin(th), w
        th2 = th + h2 * k1t
        k2x, k2y, k2t = vm * math.cos(th2), vm * math.sin(th2), wm
        th3 = th + h2 * k2t
        k3x, k3y, k3t = vm * math.cos(th3), vm * math.sin(th3), wm
        th4 = th + dt * k3t
        k4x, k4y, k4t = v1 * math.cos(th4), v1 * math.sin(th4), w1
        x += dt / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x)
        y += dt / 6.0 * (k1y + 2.0 * k2y + 2.0 * k3y + k4y)
        th += dt / 6.0 * (k1t + 2.0 * k2t + 2.0 * k3t + k4t)
        v, w = v1, w1

        # 8. shunting neuron, exact with e_D held
        if bio:
            a_s = n_a + f + g
            v_inf = (n_b * f - n_d * g) / a_s
            v_s = v_inf + (v_s - v_inf) * math.exp(-a_s * dt)

        # 9. filters
        if ukf is not None and kf is not None:
            kf.predict(u=np.array([tau_r, tau_l]))
            kf.update(np.array([v + s_ev * b_v, w + s_ew * b_w]))
            vh1, wh1 = float(kf.x[0]), float(kf.x[1])
            th_prior = float(ukf.x[2])
            gm = np.array([[math.cos(th_prior), 0.0], [math.sin(th_prior), 0.0], [0.0, 1.0]])
            ukf.Q = dt**2 * gm @ kf.P @ gm.T + q_slip
            ukf.predict(v=vh1, omega=wh1)
            ukf.update(np.array([x + s_p * g_x, y + s_p * g_y, th + s_pth * g_th]))

    return {key: np.asarray(vals, dtype=float) for key, vals in rec.items()}


def final_position_error(out: dict[str, np.ndarray]) -> float:
    """Distance between the true and the reference position on the last row of ``out``."""
    return math.hypot(float(out["x"][-1] - out["x_d"][-1]), float(out["y"][-1] - out["y_d"][-1]))


def time_baseline(steps: int = 1000, repeats: int = 5, seed: int = 0) -> float:
    """Median wall time of :func:`run_baseline` (filters on, default noise), µs per robot-step."""
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        run_baseline(steps=steps, seed=seed, use_filters=True, noise=True)
        samples.append((time.perf_counter() - t0) / steps * 1e6)
    return statistics.median(samples)


def ukf_alone_filterpy(steps: int = 2000, repeats: int = 5) -> float:
    """Median µs per predict+update of the 3-state pose UKF alone (FilterPy).

    The UKF is the one of :func:`run_baseline` (same sigma points, circular mean, wrapped
    residuals, default R and a fixed Q), driven by a constant V̂ = (1, 0.1) and fed
    pose measurements of the noise-free unicycle plus sensor noise generated beforehand.
    """
    dt = 0.01
    sp, spt = DEFAULT_NOISE["sigma_p"], DEFAULT_NOISE["sigma_p_theta"]
    r_cov = np.diag([sp**2, sp**2, spt**2])
    q = np.diag([1e-6, 1e-6, 1e-6])
    v_in, w_in = 1.0, 0.1
    rng = np.random.default_rng(0)
    truth = np.zeros((steps, 3))
    p = np.array([0.0, 3.0, 0.0])
    for k in range(steps):
        p = _fx_pose(p, dt, v_in, w_in)
        truth[k] = p
    zs = truth + rng.standard_normal((steps, 3)) * np.array([sp, sp, spt])

    samples = []
    for _ in range(repeats):
        ukf = _make_pose_ukf(dt, np.array([0.0, 3.0, 0.0]), np.diag([1e-4] * 3), r_cov)
        ukf.Q = q
        t0 = time.perf_counter()
        for k in range(steps):
            ukf.predict(v=v_in, omega=w_in)
            ukf.update(zs[k])
        samples.append((time.perf_counter() - t0) / steps * 1e6)
    return statistics.median(samples)


if __name__ == "__main__":  # pragma: no cover
    ref = run_baseline(use_filters=False, noise=False)
    print(f"true state, noise-free: final error {final_position_error(ref) * 1e3:.3f} mm")
    for s in range(5):
        out = run_baseline(seed=s)
        print(f"filters, seed {s}: final error {final_position_error(out) * 1e3:.2f} mm")
    print(f"baseline: {time_baseline():.1f} µs per robot-step")
    print(f"UKF alone: {ukf_alone_filterpy():.1f} µs per predict+update")
