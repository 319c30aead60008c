"""The closed-loop step of docs/step.md, for one member, in plain Python.

This is a test oracle: a second implementation of the loop, written from the specification
(docs/step.md, docs/model.md, the scenario schema) without importing any of diffdrive's
computational code or constants. It is deliberately slow and literal: scalars, ``math`` and
small numpy arrays, one member at a time.

Readings of the specification where it leaves room (each checked against the engine when it
landed, see tests/sim/test_engine_oracle.py):

- K, the number of range beams in the random row, is len(sensors.ranges.mount_angles) whether
  or not the range finders are enabled ("every column is drawn").
- process_pose_std is not floored at MIN_STD (zero process noise is the problem set's); the
  floor applies to the sensors' σ and to the explicitly floored σ_τ, σ_m, σ_s.
- A range beam is dropped when its true range ρ_b or its reading z_b (after the clip) is at
  max_range: docs/step.md names ρ_b, the schema says a beam that reports max_range is not used.
- lyapunov_max_increase is the largest V1_k − V1_{k−1} even when negative; 0 only with a single
  recorded step.
- settling_time_s is NaN when the error is above 5 cm at step T itself or the member stopped
  early; otherwise t_k of its last step k above 5 cm (0 if none).
- steps_run is the number of recorded steps (T + 1 for a full run).
- nis_mean averages the NIS of the primary sensor's applied updates (gated ones left out).
- A burst's state advances only on the sensor's due, enabled measurements.
- In kinematic mode with estimation V̂ is the body velocity of the last command after the
  wheel-rate limit (robot.initial_velocity before the first step).
- Rows after a member stopped are NaN here (docs/step.md says nothing of them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.stats import chi2, multivariate_normal

MIN_STD = 1e-6  # floor of every σ a filter assumes (docs/step.md, notation)
TWO_PI = 2.0 * math.pi
DIVERGE = 1e6  # |x|, |y|, |v|, |ω| (and |x̂|, |ŷ|) beyond this: diverged
SETTLE_M = 0.05  # settling threshold of the position error
ARENA_TOL = 1e-12  # a pose more than this outside the arena has left it
RANGE_NUDGE = 1e-9  # an outside sigma point is ranged from the boundary moved this far inward

# Robot presets, written out here on purpose (docs/presets.md), not imported.
ROBOT_PRESETS: dict[str, dict[str, float]] = {
    "xu2020": {"m": 10.0, "I": 0.1, "l": 1.0, "r": 1.0,
               "wheel_rate_max": math.inf, "tau_max": math.inf},
    "ucla-pset": {"m": 0.2, "I": 0.2 * 0.085**2 / 12.0, "l": 0.0425, "r": 0.020,
                  "wheel_rate_max": 130.0 * 2.0 * math.pi / 60.0, "tau_max": math.inf},
}

# Sensor order of the random rows and of the updates, with the fault-block dimension d.
SENSORS = ("encoders", "wheel_rates", "gyro", "pose", "heading", "ranges")

# Trajectory channels.
CHANNELS = ("t", "x", "y", "theta", "v", "omega", "x_ref", "y_ref", "theta_ref", "e_D", "e_L",
            "e_theta", "v_cmd", "omega_cmd", "v_s", "tau_R", "tau_L", "V1", "V2",
            "position_error")
EST_CHANNELS = ("x_hat", "y_hat", "theta_hat", "v_hat", "omega_hat", "P_xx", "P_yy", "P_thth",
                "P_xy", "P_xtheta", "P_ytheta", "P_vv", "P_ww", "nees")


# --------------------------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------------------------

def wrap(a: float) -> float:
    """(−π, π], as a + 2π⌊(π − a)/2π⌋ (docs/step.md)."""
    return a + TWO_PI * math.floor((math.pi - a) / TWO_PI)


def normal_cdf(x: float) -> float:
    return 0.5 * math.erfc(-x / math.sqrt(2.0))


def clip(x: float, lo: float, hi: float) -> float:
    return min(max(x, lo), hi)


@dataclass
class Robot:
    m: float
    I: float
    l: float
    r: float
    wheel_rate_max: float
    tau_max: float

    def wheels(self, v: float, w: float) -> tuple[float, float]:
        """(φ̇_L, φ̇_R) of a body velocity."""
        return (v - self.l * w) / self.r, (v + self.l * w) / self.r

    def body(self, left: float, right: float) -> tuple[float, float]:
        """(v, ω) of wheel rates."""
        return self.r * (right + left) / 2.0, self.r * (right - left) / (2.0 * self.l)

    def limit(self, v: float, w: float) -> tuple[float, float]:
        """Clip both wheel rates to ±wheel_rate_max (a no-op when infinite)."""
        if math.isinf(self.wheel_rate_max):
            return v, w
        left, right = self.wheels(v, w)
        c = self.wheel_rate_max
        return self.body(clip(left, -c, c), clip(right, -c, c))


def robot_of(s: Any) -> Robot:
    p = dict(ROBOT_PRESETS[s.robot.preset])
    for key in ("m", "I", "l", "r", "wheel_rate_max", "tau_max"):
        val = getattr(s.robot, key)
        if val is not None:
            p[key] = float(val)
    return Robot(**p)


def sinc_half(h: float) -> float:
    """sin h / h, with the series 1 − h²/6 when |2h| < 1e-4 (docs/step.md step 7)."""
    if abs(2.0 * h) < 1e-4:
        return 1.0 - h * h / 6.0
    return math.sin(h) / h


def dsinc_half(h: float) -> float:
    """d/dh (sin h / h)."""
    if abs(h) < 1e-2:
        h2 = h * h
        return h * (-1.0 / 3.0 + h2 * (1.0 / 30.0 - h2 / 840.0))
    return (h * math.cos(h) - math.sin(h)) / (h * h)


def arc(x: float, y: float, th: float, v: float, w: float, dt: float
        ) -> tuple[float, float, float]:
    """The exact arc of (v, ω) held over dt."""
    h = w * dt / 2.0
    s = sinc_half(h)
    return (x + v * dt * s * math.cos(th + h), y + v * dt * s * math.sin(th + h), th + 2.0 * h)


def arc_jac_pose(th: float, v: float, w: float, dt: float) -> np.ndarray:
    """∂arc/∂(x, y, θ)."""
    h = w * dt / 2.0
    s = sinc_half(h)
    return np.array([[1.0, 0.0, -v * dt * s * math.sin(th + h)],
                     [0.0, 1.0, v * dt * s * math.cos(th + h)],
                     [0.0, 0.0, 1.0]])


def arc_jac_vel(th: float, v: float, w: float, dt: float) -> np.ndarray:
    """∂arc/∂(v, ω)."""
    h = w * dt / 2.0
    s = sinc_half(h)
    ds = dsinc_half(h)
    c, sn = math.cos(th + h), math.sin(th + h)
    return np.array([[dt * s * c, v * dt * (ds * c - s * sn) * dt / 2.0],
                     [dt * s * sn, v * dt * (ds * sn + s * c) * dt / 2.0],
                     [0.0, dt]])


def rk4_unicycle(x: float, y: float, th: float, va: tuple[float, float],
                 vb: tuple[float, float], dt: float) -> tuple[float, float, float]:
    """Classic RK4 of ẋ = v cos θ, ẏ = v sin θ, θ̇ = ω with V linear from va to vb over dt."""
    vm = ((va[0] + vb[0]) / 2.0, (va[1] + vb[1]) / 2.0)

    def f(th_: float, vel: tuple[float, float]) -> tuple[float, float, float]:
        return vel[0] * math.cos(th_), vel[0] * math.sin(th_), vel[1]

    k1 = f(th, va)
    k2 = f(th + dt / 2.0 * k1[2], vm)
    k3 = f(th + dt / 2.0 * k2[2], vm)
    k4 = f(th + dt * k3[2], vb)
    return (x + dt / 6.0 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0]),
            y + dt / 6.0 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1]),
            th + dt / 6.0 * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2]))


# --------------------------------------------------------------------------------------------
# references
# --------------------------------------------------------------------------------------------

def reference_table(s: Any, robot: Robot) -> np.ndarray:
    """(T + 1, 7): x_d, y_d, θ_d, v_d, ω_d, v̇_d, ω̇_d at t_k = k dt."""
    T, dt = s.steps, s.dt
    ref = s.reference
    out = np.zeros((T + 1, 7))
    if ref.kind == "line":
        c, sn = math.cos(ref.heading), math.sin(ref.heading)
        for k in range(T + 1):
            t = k * dt
            out[k] = (ref.start[0] + ref.speed * t * c, ref.start[1] + ref.speed * t * sn,
                      ref.heading, ref.speed, 0.0, 0.0, 0.0)
    elif ref.kind == "circle":
        R, v = ref.radius, ref.speed
        sign = -1.0 if ref.clockwise else 1.0
        for k in range(T + 1):
            t = k * dt
            a = ref.phase + sign * v * t / R
            out[k] = (ref.center[0] + R * math.cos(a), ref.center[1] + R * math.sin(a),
                      a + sign * math.pi / 2.0, v, sign * v / R, 0.0, 0.0)
    elif ref.kind == "wheel_rates":
        times = [float(x) for x in ref.times]
        c = robot.wheel_rate_max

        def rate(tab: list[float], t: float) -> tuple[float, float]:
            """Value (clipped) and right-continuous slope of a piecewise-linear table."""
            if t <= times[0] or len(times) == 1:
                val, slope = tab[0], 0.0
                if len(times) > 1 and t == times[0]:
                    slope = (tab[1] - tab[0]) / (times[1] - times[0])
            elif t >= times[-1]:
                val, slope = tab[-1], 0.0
            else:
                i = max(j for j in range(len(times) - 1) if times[j] <= t)
                slope = (tab[i + 1] - tab[i]) / (times[i + 1] - times[i])
                val = tab[i] + slope * (t - times[i])
            return clip(val, -c, c), slope

        pose = tuple(float(x) for x in s.robot.initial_pose)
        for k in range(T + 1):
            t = k * dt
            left, sl = rate([float(x) for x in ref.left], t)
            right, sr = rate([float(x) for x in ref.right], t)
            vd, wd = robot.body(left, right)
            vdd, wdd = robot.body(sl, sr)
            out[k] = (pose[0], pose[1], pose[2], vd, wd, vdd, wdd)
            pose = arc(pose[0], pose[1], pose[2], vd, wd, dt)
    else:
        raise NotImplementedError(f"the oracle does not evaluate {ref.kind!r} references")
    return out


# --------------------------------------------------------------------------------------------
# arena (polygon walls)
# --------------------------------------------------------------------------------------------

class Arena:
    def __init__(self, cfg: Any) -> None:
        if cfg.kind == "rectangle":
            cx, cy = cfg.center
            hw, hh = cfg.width / 2.0, cfg.height / 2.0
            self.v = [(cx - hw, cy - hh), (cx + hw, cy - hh), (cx + hw, cy + hh),
                      (cx - hw, cy + hh)]
        else:
            self.v = [(float(a), float(b)) for a, b in cfg.vertices]
        self.edges = [(self.v[i], self.v[(i + 1) % len(self.v)]) for i in range(len(self.v))]
        # area centroid (shoelace)
        a2 = cx_ = cy_ = 0.0
        for (x0, y0), (x1, y1) in self.edges:
            cr = x0 * y1 - x1 * y0
            a2 += cr
            cx_ += (x0 + x1) * cr
            cy_ += (y0 + y1) * cr
        self.centroid = (cx_ / (3.0 * a2), cy_ / (3.0 * a2))

    def inside(self, x: float, y: float) -> bool:
        c = False
        for (x0, y0), (x1, y1) in self.edges:
            if (y0 > y) != (y1 > y):
                xi = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
                if x < xi:
                    c = not c
        return c

    def nearest(self, x: float, y: float) -> tuple[float, float, float]:
        """The nearest boundary point and its distance."""
        best = (math.inf, x, y)
        for (x0, y0), (x1, y1) in self.edges:
            ex, ey = x1 - x0, y1 - y0
            t = clip(((x - x0) * ex + (y - y0) * ey) / (ex * ex + ey * ey), 0.0, 1.0)
            px, py = x0 + t * ex, y0 + t * ey
            d = math.hypot(x - px, y - py)
            if d < best[0]:
                best = (d, px, py)
        return best[1], best[2], best[0]

    def outside_by(self, x: float, y: float) -> float:
        if self.inside(x, y):
            return 0.0
        return self.nearest(x, y)[2]

    def ranging_point(self, x: float, y: float) -> tuple[float, float]:
        """The point a range is measured from: itself inside, else the nudged boundary point."""
        if self.inside(x, y):
            return x, y
        px, py, _ = self.nearest(x, y)
        cx, cy = self.centroid
        d = math.hypot(cx - px, cy - py)
        return px + RANGE_NUDGE * (cx - px) / d, py + RANGE_NUDGE * (cy - py) / d

    def ray(self, x: float, y: float, phi: float) -> tuple[float, tuple[float, float]]:
        """Distance from (x, y) along angle phi to the first wall, and that wall's unit normal."""
        dx, dy = math.cos(phi), math.sin(phi)
        best, normal = math.inf, (0.0, 0.0)
        for (x0, y0), (x1, y1) in self.edges:
            ex, ey = x1 - x0, y1 - y0
            den = dx * ey - dy * ex
            if den == 0.0:
                continue
            wx, wy = x0 - x, y0 - y
            t = (wx * ey - wy * ex) / den
            u = (wx * dy - wy * dx) / den
            if t >= 0.0 and -1e-12 <= u <= 1.0 + 1e-12 and t < best:
                n = math.hypot(ex, ey)
                best, normal = t, (ey / n, -ex / n)
        return best, normal


# --------------------------------------------------------------------------------------------
# unscented transform
# --------------------------------------------------------------------------------------------

def merwe_weights(n: int, alpha: float, beta: float, kappa: float
                  ) -> tuple[float, np.ndarray, np.ndarray]:
    lam = alpha * alpha * (n + kappa) - n
    wm = np.full(2 * n + 1, 1.0 / (2.0 * (n + lam)))
    wc = wm.copy()
    wm[0] = lam / (n + lam)
    wc[0] = wm[0] + 1.0 - alpha * alpha + beta
    return lam, wm, wc


def sigma_points(x: np.ndarray, P: np.ndarray, lam: float) -> np.ndarray:
    n = len(x)
    L = np.linalg.cholesky((n + lam) * P)
    X = np.empty((2 * n + 1, n))
    X[0] = x
    for i in range(n):
        X[1 + i] = x + L[:, i]
        X[1 + n + i] = x - L[:, i]
    return X


def ut_mean(X: np.ndarray, wm: np.ndarray, angles: tuple[int, ...]) -> np.ndarray:
    """Centred mean; circular for the angle components (docs/step.md, Means)."""
    x0 = X[0]
    out = np.empty(X.shape[1])
    for j in range(X.shape[1]):
        if j in angles:
            ss = sc = 0.0
            for s in range(1, X.shape[0]):
                d = X[s, j] - x0[j]
                ss += wm[s] * math.sin(d)
                sc += wm[s] * (1.0 - math.cos(d))
            out[j] = wrap(x0[j] + math.atan2(ss, 1.0 - sc))
        else:
            acc = 0.0
            for s in range(1, X.shape[0]):
                acc += wm[s] * (X[s, j] - x0[j])
            out[j] = x0[j] + acc
    return out


def residual(a: np.ndarray, b: np.ndarray, angles: tuple[int, ...]) -> np.ndarray:
    r = a - b
    for j in angles:
        r[j] = wrap(r[j])
    return r


def ukf_predict(x: np.ndarray, P: np.ndarray, fx: Any, nw: int, Qw: np.ndarray | None,
                Qadd: np.ndarray, alpha: float, beta: float, kappa: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """Unscented predict of the pose through fx(X, w), w of length 4 (zero-padded).

    nw = 0: points of (x, P), n = 3 ("additive"); nw > 0: points of ([x; 0], blockdiag(P, Qw)),
    n = 3 + nw ("augmented"). Qadd is added to the predicted covariance either way.
    """
    n = 3 + nw
    lam, wm, wc = merwe_weights(n, alpha, beta, kappa)
    xa = np.concatenate([x, np.zeros(nw)])
    Pa = np.zeros((n, n))
    Pa[:3, :3] = P
    if nw:
        Pa[3:, 3:] = Qw
    X = sigma_points(xa, Pa, lam)
    Y = np.array([fx(X[i, :3], np.concatenate([X[i, 3:], np.zeros(4 - nw)]))
                  for i in range(len(X))])
    xm = ut_mean(Y, wm, (2,))
    Pn = np.zeros((3, 3))
    for i in range(len(Y)):
        rr = residual(Y[i], xm, (2,))
        Pn += wc[i] * np.outer(rr, rr)
    return np.array([xm[0], xm[1], wrap(xm[2])]), Pn + Qadd


def ukf_update(x: np.ndarray, P: np.ndarray, z: np.ndarray, h: Any, angles: tuple[int, ...],
               R_of: Any, alpha: float, beta: float, kappa: float,
               out: list[Any] | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """Unscented update on points redrawn from (x, P), n = 3; R_of(ẑ) gives R.

    Returns the posterior (θ wrapped) and the NIS of the innovation; appends the innovation
    and its S to ``out`` when given.
    """
    lam, wm, wc = merwe_weights(3, alpha, beta, kappa)
    X = sigma_points(x, P, lam)
    Z = np.array([h(X[i]) for i in range(len(X))])
    zm = ut_mean(Z, wm, angles)
    S = np.array(R_of(zm), float)
    Pxz = np.zeros((3, len(z)))
    for i in range(len(X)):
        rz = residual(Z[i], zm, angles)
        rx = residual(X[i], x, (2,))
        S += wc[i] * np.outer(rz, rz)
        Pxz += wc[i] * np.outer(rx, rz)
    yv = residual(np.asarray(z, float), zm, angles)
    if out is not None:
        out.append((yv, S))
    Si = np.linalg.inv(S)
    Kg = Pxz @ Si
    xn = x + Kg @ yv
    return np.array([xn[0], xn[1], wrap(xn[2])]), P - Kg @ Pxz.T, float(yv @ Si @ yv)


def ekf_update(x: np.ndarray, P: np.ndarray, z: np.ndarray, h: Any, H_of: Any,
               angles: tuple[int, ...], R_of: Any, out: list[Any] | None = None
               ) -> tuple[np.ndarray, np.ndarray, float]:
    """Extended update, Joseph form; R_of(h(x)) gives R. Appends the innovation and its S to
    ``out`` when given."""
    zh = h(x)
    H = H_of(x)
    R = R_of(zh)
    yv = residual(np.asarray(z, float), zh, angles)
    S = H @ P @ H.T + R
    if out is not None:
        out.append((yv, S))
    Si = np.linalg.inv(S)
    Kg = P @ H.T @ Si
    A = np.eye(len(x)) - Kg @ H
    xn = x + Kg @ yv
    return (np.array([xn[0], xn[1], wrap(xn[2])]), A @ P @ A.T + Kg @ R @ Kg.T,
            float(yv @ Si @ yv))


def kf_update(x: np.ndarray, P: np.ndarray, z: np.ndarray, H: np.ndarray, R: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, float]:
    """Linear update, Joseph form."""
    yv = z - H @ x
    S = H @ P @ H.T + R
    Si = np.linalg.inv(S)
    Kg = P @ H.T @ Si
    A = np.eye(len(x)) - Kg @ H
    return x + Kg @ yv, A @ P @ A.T + Kg @ R @ Kg.T, float(yv @ Si @ yv)


# --------------------------------------------------------------------------------------------
# faults
# --------------------------------------------------------------------------------------------

def faults_configured(f: Any) -> bool:
    return f.dropout_prob > 0.0 or f.burst_prob > 0.0 or f.outlier_prob > 0.0


def fault_seed(seed: int) -> int:
    state = np.random.SeedSequence([seed, 0xFA]).generate_state(1, np.uint64)
    return int(state[0]) >> 1


# --------------------------------------------------------------------------------------------
# the loop
# --------------------------------------------------------------------------------------------

def run_oracle(scenario: Any, seed: int, initial_pose: Any = None,
               nis_includes_rejected: bool = False) -> dict[str, Any]:
    """Run one member of ``scenario`` with ``seed``.

    Returns a dict: ``traj`` channel → (steps + 1,) (NaN after the member stopped),
    ``metrics`` name → float, ``status`` and ``end_step`` (the last recorded step), and
    ``innovations``: every filter update's (step, sensor, y, S), gated or not, in the order
    of the updates (a range reading's of the beams it used).
    """
    s = scenario
    rb = robot_of(s)
    m, I, l, r = rb.m, rb.I, rb.l, rb.r
    dt, T = float(s.dt), int(s.steps)
    ctrl = s.controller
    law = ctrl.kinematic
    dynamic = s.robot.mode == "dynamic"
    est = s.estimation
    est_on = bool(est.enabled)
    sen = s.sensors
    K = len(sen.ranges.mount_angles)
    D = 15 + K if est_on else 6
    integrator = s.robot.integrator
    if integrator == "auto":
        integrator = "rk4" if dynamic else "exact"
    arena = Arena(s.arena) if s.arena is not None else None
    refs = reference_table(s, rb)
    v_max = ctrl.v_max if ctrl.v_max is not None else math.inf
    w_max = ctrl.omega_max if ctrl.omega_max is not None else math.inf
    tau_max = rb.tau_max

    # ---- random numbers
    rng = np.random.default_rng(seed)
    e0 = rng.standard_normal(8)
    rows = rng.standard_normal((T + 1, D))
    dims = {"encoders": 2, "wheel_rates": 2, "gyro": 1, "pose": 3, "heading": 1, "ranges": K}
    foff: dict[str, int] = {}
    off = 0
    for name in SENSORS:
        foff[name] = off
        off += 4 + dims[name] + 3
    any_faults = any(faults_configured(getattr(sen, n).faults) for n in SENSORS)
    frows = None
    if any_faults:
        frows = np.random.default_rng(fault_seed(seed)).standard_normal((T + 1, off))

    # ---- initial conditions
    p_n = np.asarray(initial_pose if initial_pose is not None else s.robot.initial_pose, float)
    pose = p_n + e0[0:3] * np.asarray(s.robot.initial_pose_std, float)
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    v, w = (float(a) for a in s.robot.initial_velocity)
    v_s = 0.0
    if est_on:
        xh = p_n + e0[3:6] * np.asarray(est.initial_error_std, float)
        P = np.diag(np.maximum(np.asarray(s.robot.initial_pose_std, float) ** 2
                               + np.asarray(est.initial_error_std, float) ** 2,
                               est.initial_variance_floor))
        Vh = np.asarray(s.robot.initial_velocity, float).copy()
        PV = est.initial_variance_floor * np.eye(2)
        last_cmd = (float(s.robot.initial_velocity[0]), float(s.robot.initial_velocity[1]))
        pose_filter = est.pose_filter
        ukf_noise = est.ukf_noise or ("additive" if dynamic else "augmented")
        Qp = np.diag(np.asarray(est.process_pose_std, float) ** 2)
        sig_tau = max(est.torque_noise_std if est.torque_noise_std is not None
                      else s.robot.torque_noise_std, MIN_STD)
        MB = np.array([[1.0 / (m * r), 1.0 / (m * r)], [l / (I * r), -l / (I * r)]])
        QV = dt * dt * MB @ np.diag([sig_tau**2, sig_tau**2]) @ MB.T + 1e-9 * np.eye(2)
        sig_m = max(est.wheel_rate_noise_std if est.wheel_rate_noise_std is not None
                    else s.robot.wheel_rate_noise_std, MIN_STD)
        sig_sl = max(est.slip_std if est.slip_std is not None else s.robot.slip_std, MIN_STD)
        Qw = np.diag([sig_m**2, sig_m**2, sig_sl**2, sig_sl**2])
        in_burst = dict.fromkeys(SENSORS, False)
        period = {}
        for name in SENSORS:
            rate = getattr(sen, name).rate_hz
            period[name] = 1 if rate is None else int(round(1.0 / (rate * dt)))
        primary = ("pose" if sen.pose.enabled else "ranges" if sen.ranges.enabled
                   else "heading" if sen.heading.enabled else None)
        gate = None if est.gate_prob is None else est.gate_prob
        soft = est.soft_gate  # the soft gate: w from the contaminated normal's two densities
        eps, kappa = est.outlier_prob, est.outlier_scale

    # ---- recording
    traj = {c: np.full(T + 1, np.nan) for c in CHANNELS + (EST_CHANNELS if est_on else ())}
    innovations: list[Any] = []
    acc: dict[str, Any] = {"sq": 0.0, "peak": 0.0, "final": math.nan, "vcmd": 0.0, "wcmd": 0.0,
                           "tau": 0.0, "vs_min": math.inf, "vs_max": -math.inf,
                           "dV1": None, "V1_prev": None, "last_above": -1, "n": 0,
                           "est_sq": 0.0, "est_max": 0.0, "est_th_sq": 0.0, "nees": 0.0,
                           "nis": 0.0, "nis_n": 0, "dropouts": 0, "outliers": 0, "gated": 0,
                           "last_err": 0.0}
    status = "ok"
    end_step = T

    for k in range(T + 1):
        t = k * dt
        xd, yd, thd, vd, wd, vdd, wdd = (float(a) for a in refs[k])

        # 2. the controller's view
        if est_on:
            px, py, pth = float(xh[0]), float(xh[1]), float(xh[2])
            vh, wh = (float(Vh[0]), float(Vh[1])) if dynamic else last_cmd
        else:
            px, py, pth, vh, wh = x, y, th, v, w

        # 3. errors
        ex, ey = xd - px, yd - py
        eD = math.cos(pth) * ex + math.sin(pth) * ey
        eL = -math.sin(pth) * ex + math.cos(pth) * ey
        eth = wrap(thd - pth)

        # 4. kinematic law
        f_ = max(eD, 0.0)
        g_ = max(-eD, 0.0)
        if law == "feedforward":
            vr, wr, vrd, wrd = vd, wd, vdd, wdd
        else:
            deD = wh * eL - vh + vd * math.cos(eth)
            deL = -wh * eD + vd * math.sin(eth)
            deth = wd - wh
            if law == "bioinspired":
                lin = v_s
                lind = -ctrl.A * v_s + (ctrl.B - v_s) * f_ - (ctrl.D + v_s) * g_
            else:
                lin = ctrl.C1 * eD
                lind = ctrl.C1 * deD
            vr = lin + vd * math.cos(eth)
            wr = wd + ctrl.C2 * vd * eL + ctrl.C3 * vd * math.sin(eth)
            vrd = lind + vdd * math.cos(eth) - vd * math.sin(eth) * deth
            wrd = (wdd + ctrl.C2 * (vdd * eL + vd * deL)
                   + ctrl.C3 * (vdd * math.sin(eth) + vd * math.cos(eth) * deth))
        vr = clip(vr, -v_max, v_max)
        wr = clip(wr, -w_max, w_max)

        # 5. torque law
        if dynamic:
            av = vrd + ctrl.C4 * (vr - vh)
            aw = wrd + ctrl.C5 * (wr - wh)
            tR = (m * r / 2.0) * av + (I * r / (2.0 * l)) * aw
            tL = (m * r / 2.0) * av - (I * r / (2.0 * l)) * aw
            tR = clip(tR, -tau_max, tau_max)
            tL = clip(tL, -tau_max, tau_max)
        else:
            tR = tL = 0.0

        # 6. record step k from the truth
        tex, tey = xd - x, yd - y
        teD = math.cos(th) * tex + math.sin(th) * tey
        teL = -math.sin(th) * tex + math.cos(th) * tey
        teth = wrap(thd - th)
        vs_rec = v_s if law == "bioinspired" else 0.0
        V1 = (teD**2 / 2.0 + teL**2 / 2.0 + (1.0 - math.cos(teth)) / ctrl.C2
              + vs_rec**2 / (2.0 * ctrl.B))
        V2 = V1 + (vr - v) ** 2 / 2.0 + (wr - w) ** 2 / 2.0
        perr = math.hypot(tex, tey)
        row_out = {"t": t, "x": x, "y": y, "theta": th, "v": v, "omega": w, "x_ref": xd,
                   "y_ref": yd, "theta_ref": thd, "e_D": teD, "e_L": teL, "e_theta": teth,
                   "v_cmd": vr, "omega_cmd": wr, "v_s": v_s, "tau_R": tR, "tau_L": tL,
                   "V1": V1, "V2": V2, "position_error": perr}
        if est_on:
            e = np.array([xh[0] - x, xh[1] - y, wrap(xh[2] - th)])
            nees = float(e @ np.linalg.solve(P, e))
            row_out.update({"x_hat": xh[0], "y_hat": xh[1], "theta_hat": xh[2], "v_hat": vh,
                            "omega_hat": wh, "P_xx": P[0, 0], "P_yy": P[1, 1],
                            "P_thth": P[2, 2], "P_xy": P[0, 1], "P_xtheta": P[0, 2],
                            "P_ytheta": P[1, 2], "P_vv": PV[0, 0], "P_ww": PV[1, 1],
                            "nees": nees})
            acc["est_sq"] += e[0] ** 2 + e[1] ** 2
            acc["est_max"] = max(acc["est_max"], math.hypot(e[0], e[1]))
            acc["est_th_sq"] += e[2] ** 2
            acc["nees"] += nees
        for c_, val in row_out.items():
            traj[c_][k] = val
        acc["n"] += 1
        acc["sq"] += perr * perr
        acc["peak"] = max(acc["peak"], perr)
        acc["final"] = perr
        acc["vcmd"] = max(acc["vcmd"], abs(vr))
        acc["wcmd"] = max(acc["wcmd"], abs(wr))
        acc["tau"] = max(acc["tau"], abs(tR), abs(tL))
        acc["vs_min"] = min(acc["vs_min"], v_s)
        acc["vs_max"] = max(acc["vs_max"], v_s)
        if acc["V1_prev"] is not None:
            d_ = V1 - acc["V1_prev"]
            acc["dV1"] = d_ if acc["dV1"] is None else max(acc["dV1"], d_)
        acc["V1_prev"] = V1
        if perr > SETTLE_M:
            acc["last_above"] = k
        end_step = k
        if k == T:
            break

        # 7. plant over [t_k, t_k+1)
        row = rows[k]
        if dynamic:
            tRn = tR + s.robot.torque_noise_std * row[0]
            tLn = tL + s.robot.torque_noise_std * row[1]
            vdot = (tRn + tLn) / (m * r)
            wdot = l * (tRn - tLn) / (I * r)
            vn, wn = rb.limit(v + dt * vdot, w + dt * wdot)
            va, wa = v, w
            cmd_rates = (0.0, 0.0)
        else:
            uL, uR = rb.wheels(vr, wr)
            c_ = rb.wheel_rate_max
            uL, uR = clip(uL, -c_, c_), clip(uR, -c_, c_)
            cmd_rates = (uL, uR)
            phL = uL + s.robot.wheel_rate_noise_std * row[4]
            phR = uR + s.robot.wheel_rate_noise_std * row[5]
            vn, wn = rb.body(phL, phR)
            va, wa = vn, wn
        stuck = [st.wheel for st in s.robot.faults.stuck if st.t_start <= t < st.t_end]
        if stuck:
            left, right = rb.wheels(vn, wn)
            if "left" in stuck:
                left = 0.0
            if "right" in stuck:
                right = 0.0
            vn, wn = rb.body(left, right)
            if not dynamic:
                va, wa = vn, wn
        episodes = s.robot.faults.slip
        if s.robot.slip_std > 0.0 or episodes:
            eLf = eRf = 1.0
            for ep in episodes:
                if ep.t_start <= t < ep.t_end:
                    if ep.wheel in ("left", "both"):
                        eLf *= 1.0 - ep.fraction
                    if ep.wheel in ("right", "both"):
                        eRf *= 1.0 - ep.fraction
            fL = (1.0 + s.robot.slip_std * row[2]) * eLf
            fR = (1.0 + s.robot.slip_std * row[3]) * eRf
            aL, aR = rb.wheels(va, wa)
            vag = rb.body(fL * aL, fR * aR)
            nL, nR = rb.wheels(vn, wn)
            vng = rb.body(fL * nL, fR * nR)
        else:
            vag, vng = (va, wa), (vn, wn)
        if integrator == "exact":
            vm = ((vag[0] + vng[0]) / 2.0, (vag[1] + vng[1]) / 2.0)
            xn, yn, thn = arc(x, y, th, vm[0], vm[1], dt)
        else:
            xn, yn, thn = rk4_unicycle(x, y, th, vag, vng, dt)

        # 8. neuron
        v_sn = v_s
        if law == "bioinspired":
            a_ = ctrl.A + f_ + g_
            vinf = (ctrl.B * f_ - ctrl.D * g_) / a_
            v_sn = vinf + (v_s - vinf) * math.exp(-a_ * dt)

        # 9. checks
        state = (xn, yn, thn, vn, wn, v_sn)
        if (not all(math.isfinite(q) for q in state) or abs(xn) > DIVERGE or abs(yn) > DIVERGE
                or abs(vn) > DIVERGE or abs(wn) > DIVERGE):
            status = "diverged"
            break
        x, y, th, v, w, v_s = state
        if arena is not None and arena.outside_by(x, y) > ARENA_TOL:
            status = "left_arena"
            break

        # 10. sensors and filters at step k+1
        if not est_on:
            continue
        kk = k + 1
        mrow = rows[k]
        frow = frows[k] if frows is not None else None
        last_cmd = rb.limit(vr, wr)

        def due(name: str, kk: int = kk) -> bool:
            return bool(getattr(sen, name).enabled) and kk % period[name] == 0

        def apply_faults(name: str, z: np.ndarray, frow: Any = frow) -> np.ndarray | None:
            """Faults of a due measurement: None if lost, else z with any spike added."""
            cfg = getattr(sen, name).faults
            if frow is None or not faults_configured(cfg):
                return z
            d = dims[name]
            blk = frow[foff[name]:foff[name] + 4 + d + 3]
            u_drop, u_bs, u_be, u_out = (normal_cdf(float(q)) for q in blk[0:4])
            if cfg.burst_prob > 0.0:
                if in_burst[name]:
                    in_burst[name] = not (u_be < 1.0 / cfg.burst_mean_steps)
                else:
                    in_burst[name] = u_bs < cfg.burst_prob
            lost = (u_drop < cfg.dropout_prob) or in_burst[name]
            if lost:
                acc["dropouts"] += 1
                return None
            if u_out < cfg.outlier_prob:
                dvec = np.array(blk[4:4 + d], float)
                if cfg.outlier_kind == "fixed":
                    if name == "pose":
                        dvec[2] = 0.0
                    spike = cfg.outlier_size * dvec / math.sqrt(float(dvec @ dvec))
                else:
                    cden = blk[4 + d:4 + d + 3]
                    spike = cfg.outlier_size * dvec / math.sqrt(
                        max(float(cden @ cden), 1e-300) / 3.0)
                acc["outliers"] += 1
                return z + spike
            return z

        def gated(nis: float, mdim: int) -> bool:
            if gate is not None and nis > chi2.ppf(gate, mdim):
                acc["gated"] += 1
                return True
            return False

        def inlier_weight(y: np.ndarray, S: np.ndarray) -> float:
            """(1 − ε) N(y; 0, S) / ((1 − ε) N(y; 0, S) + ε N(y; 0, κ²S)), scipy's densities."""
            l_in = math.log1p(-eps) + multivariate_normal(cov=S).logpdf(y)
            l_out = math.log(eps) + multivariate_normal(cov=kappa ** 2 * S).logpdf(y)
            return float(np.exp(-np.logaddexp(0.0, l_out - l_in)))

        def mixed(x0: np.ndarray, P0: np.ndarray, xn: np.ndarray, Pn: np.ndarray, w: float,
                  angle: int | None) -> tuple[np.ndarray, np.ndarray]:
            """The moments of w N(xn, Pn) + (1 − w) N(x0, P0) (the soft gate's update)."""
            d = xn - x0
            if angle is not None:
                d[angle] = wrap(d[angle])
            return x0 + w * d, w * Pn + (1.0 - w) * P0 + w * (1.0 - w) * np.outer(d, d)

        def noise_sigma(cfg: Any, sigma: float) -> float:
            return sigma if cfg.simulate_noise else 0.0

        # velocity KF (dynamic mode)
        Vh_prev = Vh.copy()
        if dynamic:
            Vh = Vh + dt * (MB @ np.array([tR, tL]))
            PV = PV + QV

            def vel_update(z: np.ndarray, H: np.ndarray, R: np.ndarray, name: str,
                           kk: int = kk) -> None:
                nonlocal Vh, PV
                innovations.append((kk, name, z - H @ Vh, H @ PV @ H.T + R))
                xn, Pn, nis = kf_update(Vh, PV, z, H, R)
                if soft:
                    w = inlier_weight(z - H @ Vh, H @ PV @ H.T + R)
                    acc["gated"] += w < 0.5
                    Vh, PV = mixed(Vh, PV, xn, Pn, w, None)
                elif not gated(nis, len(z)):
                    Vh, PV = xn, Pn

            if due("encoders"):
                c = sen.encoders
                z = np.array([vn + noise_sigma(c, c.sigma_v) * mrow[6],
                              wn + noise_sigma(c, c.sigma_omega) * mrow[7]])
                z = apply_faults("encoders", z)
                if z is not None:
                    vel_update(z, np.eye(2), np.diag([max(c.sigma_v, MIN_STD) ** 2,
                                                     max(c.sigma_omega, MIN_STD) ** 2]),
                               "encoders")
            if due("wheel_rates"):
                c = sen.wheel_rates
                wl, wr_ = rb.wheels(vn, wn)
                z = np.array([wl + noise_sigma(c, c.sigma) * mrow[8],
                              wr_ + noise_sigma(c, c.sigma) * mrow[9]])
                z = apply_faults("wheel_rates", z)
                if z is not None:
                    H = np.array([[1.0 / r, -l / r], [1.0 / r, l / r]])
                    vel_update(z, H, max(c.sigma, MIN_STD) ** 2 * np.eye(2), "wheel_rates")
            if due("gyro"):
                c = sen.gyro
                z = np.array([vng[1] + c.bias + noise_sigma(c, c.sigma) * mrow[10]])
                z = apply_faults("gyro", z)
                if z is not None:
                    vel_update(z, np.array([[0.0, 1.0]]), np.array([[max(c.sigma, MIN_STD) ** 2]]),
                               "gyro")

        # pose filter: predict
        th0 = float(xh[2])
        if dynamic:
            u = (Vh_prev + Vh) / 2.0 if est.velocity_input == "midpoint" else Vh.copy()
            G = dt * np.array([[math.cos(th0), 0.0], [math.sin(th0), 0.0], [0.0, 1.0]])
            Qadd = G @ PV @ G.T + Qp

            def fx(X: np.ndarray, wv: np.ndarray, u: np.ndarray = u) -> np.ndarray:
                uv, uw = u[0] + wv[0], u[1] + wv[1]
                return np.array([X[0] + dt * uv * math.cos(X[2]),
                                 X[1] + dt * uv * math.sin(X[2]), X[2] + dt * uw])

            nw, Qaug = 2, PV
            F = np.array([[1.0, 0.0, -dt * u[0] * math.sin(th0)],
                          [0.0, 1.0, dt * u[0] * math.cos(th0)], [0.0, 0.0, 1.0]])
        else:
            uL, uR = cmd_rates
            ub = rb.body(uL, uR)
            Jb = np.array([[r / 2.0, r / 2.0], [-r / (2.0 * l), r / (2.0 * l)]])
            Gw = arc_jac_vel(th0, ub[0], ub[1], dt) @ Jb @ np.hstack(
                [np.eye(2), np.diag([uL, uR])])
            Qadd = Gw @ Qw @ Gw.T + Qp

            def fx(X: np.ndarray, wv: np.ndarray, uL: float = uL, uR: float = uR
                   ) -> np.ndarray:
                left = (uL + wv[0]) * (1.0 + wv[2])
                right = (uR + wv[1]) * (1.0 + wv[3])
                bv, bw = rb.body(left, right)
                return np.array(arc(X[0], X[1], X[2], bv, bw, dt))

            nw, Qaug = 4, Qw
            F = arc_jac_pose(th0, ub[0], ub[1], dt)

        if pose_filter == "ekf":
            xh = fx(xh, np.zeros(4))
            P = F @ P @ F.T + Qadd
        elif ukf_noise == "additive":
            xh, P = ukf_predict(xh, P, fx, 0, None, Qadd, est.alpha, est.beta, est.kappa)
        else:
            xh, P = ukf_predict(xh, P, fx, nw, Qaug, Qp, est.alpha, est.beta, est.kappa)
        xh = np.array([xh[0], xh[1], wrap(xh[2])])

        # pose filter: updates
        def update(z: np.ndarray, h: Any, angles: tuple[int, ...], R_of: Any,
                   H_of: Any, name: str, kk: int = kk) -> None:
            """One UKF or EKF update with measurement function h(x) and R_of(ẑ)."""
            nonlocal xh, P
            got: list[Any] = []
            if pose_filter == "ukf":
                xn, Pn, nis = ukf_update(xh, P, z, h, angles, R_of, est.alpha, est.beta,
                                         est.kappa, got)
            else:
                xn, Pn, nis = ekf_update(xh, P, z, h, H_of, angles, R_of, got)
            innovations.append((kk, name, *got[0]))
            w = inlier_weight(*got[0]) if soft else 1.0
            rejected = w < 0.5 if soft else gated(nis, len(z))
            acc["gated"] += soft and rejected
            if name == primary and (nis_includes_rejected or not rejected):
                acc["nis"] += nis
                acc["nis_n"] += 1
            if soft:
                xn, Pn = mixed(xh, P, xn, Pn, w, 2)
            elif rejected:
                return
            xh, P = xn, Pn
            xh = np.array([xh[0], xh[1], wrap(xh[2])])

        if due("pose"):
            c = sen.pose
            z = np.array([x + noise_sigma(c, c.sigma_xy) * mrow[11],
                          y + noise_sigma(c, c.sigma_xy) * mrow[12],
                          wrap(th + noise_sigma(c, c.sigma_theta) * mrow[13])])
            z = apply_faults("pose", z)
            if z is not None:
                Rp = np.diag([max(c.sigma_xy, MIN_STD) ** 2, max(c.sigma_xy, MIN_STD) ** 2,
                              max(c.sigma_theta, MIN_STD) ** 2])
                update(z, lambda X: np.array(X[:3], float), (2,), lambda zh, Rp=Rp: Rp,
                       lambda X: np.eye(3), "pose")
        if due("heading"):
            c = sen.heading
            z = np.array([wrap(th + noise_sigma(c, c.sigma) * mrow[14])])
            z = apply_faults("heading", z)
            if z is not None:
                Rh = np.array([[max(c.sigma, MIN_STD) ** 2]])
                update(z, lambda X: np.array([X[2]]), (0,), lambda zh, Rh=Rh: Rh,
                       lambda X: np.array([[0.0, 0.0, 1.0]]), "heading")
        if due("ranges"):
            c = sen.ranges
            angs = [float(a) for a in c.mount_angles]
            rho = [arena.ray(x, y, th + a)[0] for a in angs]

            def sig(q: float, c: Any = c) -> float:
                return math.hypot(c.sigma_abs, c.sigma_rel * q)

            z = np.array([clip(rho[b] + (sig(rho[b]) if c.simulate_noise else 0.0)
                               * mrow[15 + b], 0.0, c.max_range) for b in range(K)])
            keep = [b for b in range(K) if rho[b] < c.max_range and z[b] < c.max_range]
            z = apply_faults("ranges", z)
            if z is not None and keep:

                def h_r(X: np.ndarray, keep: list[int] = keep, angs: list[float] = angs
                        ) -> np.ndarray:
                    qx, qy = arena.ranging_point(X[0], X[1])
                    return np.array([arena.ray(qx, qy, X[2] + angs[b])[0] for b in keep])

                def H_r(X: np.ndarray, keep: list[int] = keep, angs: list[float] = angs
                        ) -> np.ndarray:
                    qx, qy = arena.ranging_point(X[0], X[1])
                    H = np.zeros((len(keep), 3))
                    for j, b in enumerate(keep):
                        phi = X[2] + angs[b]
                        dist, (nx, ny) = arena.ray(qx, qy, phi)
                        nd = nx * math.cos(phi) + ny * math.sin(phi)
                        ndp = -nx * math.sin(phi) + ny * math.cos(phi)
                        H[j] = (-nx / nd, -ny / nd, -dist * ndp / nd)
                    return H

                def R_r(zh: np.ndarray) -> np.ndarray:
                    return np.diag([max(sig(q), MIN_STD) ** 2 for q in zh])

                update(z[keep], h_r, (), R_r, H_r, "ranges")

        if (not np.all(np.isfinite(xh)) or abs(xh[0]) > DIVERGE or abs(xh[1]) > DIVERGE):
            status = "diverged"
            break

    # ---- metrics
    n = acc["n"]
    if status != "ok" or acc["last_above"] == T:
        # never settled: stopped early, or still above the band at step T
        settle = math.nan
    else:  # t of the last step above the band; 0 if none
        settle = max(acc["last_above"], 0) * dt
    metrics = {"rmse_position_error_m": math.sqrt(acc["sq"] / n),
               "peak_position_error_m": acc["peak"],
               "final_position_error_m": acc["final"],
               "max_abs_v_cmd": acc["vcmd"], "max_abs_omega_cmd": acc["wcmd"],
               "max_abs_torque": acc["tau"], "v_s_min": acc["vs_min"],
               "v_s_max": acc["vs_max"],
               "lyapunov_max_increase": 0.0 if acc["dV1"] is None else acc["dV1"],
               "settling_time_s": settle, "steps_run": n}
    if est_on:
        metrics.update({
            "rmse_estimation_position_m": math.sqrt(acc["est_sq"] / n),
            "max_estimation_position_error_m": acc["est_max"],
            "rmse_estimation_heading_rad": math.sqrt(acc["est_th_sq"] / n),
            "nees_mean": acc["nees"] / n,
            "nis_mean": acc["nis"] / acc["nis_n"] if acc["nis_n"] else math.nan,
            "covariance_repairs": 0, "dropouts": acc["dropouts"],
            "outliers_injected": acc["outliers"], "gate_rejections": acc["gated"]})
    return {"traj": traj, "metrics": metrics, "status": status, "end_step": end_step,
            "innovations": innovations}
