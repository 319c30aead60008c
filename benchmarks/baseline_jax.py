"""Baseline: seed 1's closed loop in JAX (``jit``, ``vmap`` over robots, ``lax.scan`` over steps).

The loop of the ``paper-straight-ukf`` preset, written from ``docs/step.md`` and
``docs/model.md`` alone: the dynamic robot (torque noise, wheel slip, RK4 pose with V linear
over the step), bioinspired backstepping with the shunting neuron, the torque law, the KF on
V = (v, ω) from the encoders (Joseph form), and the additive UKF on the pose from the pose
sensor (Merwe points, centred means, circular mean on θ, wrapped residuals), reference a
straight line. float64 throughout (``jax_enable_x64``).

Like ``baseline_filterpy.py``, this module does **not** import ``diffdrive``: it is an
independent implementation, so that the engine can be checked against it on identical noise
(:func:`check_against_engine` is the one place that imports the engine) and timed against it
(:func:`time_jax`).

Random numbers follow docs/step.md: member i owns ``numpy.random.default_rng(seed_i)``, which
gives 8 initial normals, then one row of ``D`` normals per step k = 0 … T. The loop takes
those normals as an input array (:func:`draw_normals` draws them), so it sees exactly the
engine's noise. Only the columns the scheme uses are passed to the device (:data:`USED`).
"""

from __future__ import annotations

import math
import os
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
from jax import lax  # noqa: E402

__all__ = [
    "Config",
    "USED",
    "check_against_engine",
    "draw_normals",
    "initial_state",
    "make_chunk_runner",
    "row_dim",
    "run_jax",
    "time_jax",
]

TWO_PI = 2.0 * math.pi
MIN_STD = 1e-6  # σ floor of the filters (docs/step.md)
KF_Q_FLOOR = 1e-9
INITIAL_DIM = 8

# Columns of a step row (docs/step.md, "Row layout") that this scheme uses, in the order the
# device array holds them: τ_d (R, L), slip (L, R), encoders (v, ω), pose sensor (x, y, θ).
USED = (0, 1, 2, 3, 6, 7, 11, 12, 13)
_TQ0, _SL0, _EN0, _PS0 = 0, 2, 4, 6  # offsets into the device row


def row_dim(estimation: bool = True, beams: int = 2) -> int:
    """D of docs/step.md: 6 without estimation, 15 + K with it (K range beams).

    Every column is drawn whether or not its source is on, so K is the number of mount angles
    of the range finders (2 by default) even where they are switched off.
    """
    return 15 + beams if estimation else 6


@dataclass(frozen=True)
class Config:
    """The ``paper-straight-ukf`` preset (``xu2020`` robot), as plain numbers."""

    dt: float = 0.01
    steps: int = 1000
    # robot xu2020
    m: float = 10.0
    I: float = 0.1
    l: float = 1.0
    r: float = 1.0
    initial_pose: tuple[float, float, float] = (0.0, 3.0, 0.0)
    initial_pose_std: tuple[float, float, float] = (0.0, 0.0, 0.0)
    torque_noise_std: float = 0.2
    slip_std: float = 0.01
    # reference: line from (0, 4), heading 0, speed 1
    start: tuple[float, float] = (0.0, 4.0)
    heading: float = 0.0
    speed: float = 1.0
    # controller
    C2: float = 5.0
    C3: float = 2.0
    A: float = 5.0
    B: float = 3.0
    D: float = 3.0
    C4: float = 5.0
    C5: float = 5.0
    # sensors
    sigma_v: float = 0.02
    sigma_omega: float = 0.02
    enc_rate_hz: float | None = 100.0
    sigma_xy: float = 0.05
    sigma_theta: float = 0.02
    pose_rate_hz: float | None = 10.0
    # estimation
    alpha: float = 1e-3
    beta: float = 2.0
    kappa: float = 0.0
    process_pose_std: tuple[float, float, float] = (2e-4, 2e-4, 2e-4)
    initial_error_std: tuple[float, float, float] = (0.01, 0.01, 0.01)
    initial_variance_floor: float = 1e-4

    def period(self, rate_hz: float | None) -> int:
        return 1 if rate_hz is None else max(1, round(1.0 / (rate_hz * self.dt)))


# ----------------------------------------------------------------------------- noise


def draw_normals(seeds: Sequence[int], steps: int, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Per docs/step.md: (N, 8) initial normals and (N, steps + 1, dim) step rows."""
    e0 = np.empty((len(seeds), INITIAL_DIM))
    rows = np.empty((len(seeds), steps + 1, dim))
    for i, s in enumerate(seeds):
        g = np.random.default_rng(int(s))
        e0[i] = g.standard_normal(INITIAL_DIM)
        rows[i] = g.standard_normal((steps + 1, dim))
    return e0, rows


def device_rows(rows: np.ndarray) -> jax.Array:
    """(N, T, D) numpy rows → (T, N, len(USED)) on the device, time-major for ``lax.scan``."""
    return jnp.asarray(np.ascontiguousarray(np.transpose(rows[:, :, USED], (1, 0, 2))))


# ----------------------------------------------------------------------------- algebra


def wrap(a: jax.Array) -> jax.Array:
    """To (−π, π] as a + 2π⌊(π − a)/2π⌋ (docs/step.md)."""
    return a + TWO_PI * jnp.floor((math.pi - a) / TWO_PI)


def _chol3(P: jax.Array) -> jax.Array:
    """Lower Cholesky factor of a 3×3 SPD matrix, written out."""
    l00 = jnp.sqrt(P[0, 0])
    l10 = P[1, 0] / l00
    l20 = P[2, 0] / l00
    l11 = jnp.sqrt(P[1, 1] - l10 * l10)
    l21 = (P[2, 1] - l20 * l10) / l11
    l22 = jnp.sqrt(P[2, 2] - l20 * l20 - l21 * l21)
    z = jnp.zeros_like(l00)
    return jnp.stack([jnp.stack([l00, z, z]), jnp.stack([l10, l11, z]),
                      jnp.stack([l20, l21, l22])])


def _inv3(S: jax.Array) -> jax.Array:
    """Inverse of a 3×3 matrix by the adjugate."""
    a, b, c = S[0, 0], S[0, 1], S[0, 2]
    d, e, f = S[1, 0], S[1, 1], S[1, 2]
    g, h, i = S[2, 0], S[2, 1], S[2, 2]
    A, B, C = e * i - f * h, -(d * i - f * g), d * h - e * g
    det = a * A + b * B + c * C
    adj = jnp.stack([jnp.stack([A, -(b * i - c * h), b * f - c * e]),
                     jnp.stack([B, a * i - c * g, -(a * f - c * d)]),
                     jnp.stack([C, -(a * h - b * g), a * e - b * d])])
    return adj / det


def _inv2(S: jax.Array) -> jax.Array:
    det = S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]
    return jnp.stack([jnp.stack([S[1, 1], -S[0, 1]]), jnp.stack([-S[1, 0], S[0, 0]])]) / det


def _merwe(cfg: Config, n: int = 3) -> tuple[np.ndarray, np.ndarray, float]:
    """Merwe weights (W_m, W_c) over 2n + 1 points and the spread n + λ."""
    a = cfg.alpha
    lam = a * a * (n + cfg.kappa) - n
    c = n + lam
    wm = np.full(2 * n + 1, 1.0 / (2.0 * c))
    wc = wm.copy()
    wm[0] = lam / c
    wc[0] = lam / c + 1.0 - a * a + cfg.beta
    return wm, wc, c


def _points(x: jax.Array, P: jax.Array, c: float) -> jax.Array:
    """(7, 3): X_0 = x, X_i = x + L_i, X_{3+i} = x − L_i, L = chol((n + λ) P)."""
    Lt = _chol3(c * P).T  # row i = column i of L
    return jnp.concatenate([x[None, :], x[None, :] + Lt, x[None, :] - Lt])


def _mean(X: jax.Array, wm1: jax.Array) -> jax.Array:
    """Centred mean, circular on θ: X_0 + Σ_{s≥1} W_s (X_s − X_0)."""
    d = X[1:] - X[0]
    lin = X[0, :2] + jnp.sum(wm1[:, None] * d[:, :2], axis=0)
    th = wrap(X[0, 2] + jnp.arctan2(jnp.sum(wm1 * jnp.sin(d[:, 2])),
                                    1.0 - jnp.sum(wm1 * (1.0 - jnp.cos(d[:, 2])))))
    return jnp.concatenate([lin, th[None]])


def _res(X: jax.Array, m: jax.Array) -> jax.Array:
    d = X - m
    return d.at[..., 2].set(wrap(d[..., 2]))


def _wsum_outer(w: jax.Array, a: jax.Array, b: jax.Array) -> jax.Array:
    return jnp.sum(w[:, None, None] * a[:, :, None] * b[:, None, :], axis=0)


# ----------------------------------------------------------------------------- the loop

State = tuple[jax.Array, ...]  # pose (3), V (2), v_s (), x̂ (3), P (3, 3), V̂ (2), P_V (2, 2)


def initial_state(e0: np.ndarray, cfg: Config) -> State:
    """Initial conditions of docs/step.md for (N, 8) initial normals."""
    n = e0.shape[0]
    nominal = np.tile(np.asarray(cfg.initial_pose, float), (n, 1))
    pose = nominal + e0[:, 0:3] * np.asarray(cfg.initial_pose_std)
    xh = nominal + e0[:, 3:6] * np.asarray(cfg.initial_error_std)
    var = np.maximum(np.asarray(cfg.initial_pose_std) ** 2
                     + np.asarray(cfg.initial_error_std) ** 2, cfg.initial_variance_floor)
    P = np.broadcast_to(np.diag(var), (n, 3, 3)).copy()
    PV = np.broadcast_to(cfg.initial_variance_floor * np.eye(2), (n, 2, 2)).copy()
    z2 = np.zeros((n, 2))
    return tuple(jnp.asarray(a) for a in (pose, z2, np.zeros(n), xh, P, z2, PV))


def _member_step(cfg: Config) -> Any:
    """One closed-loop step of one member: (state, row (9,), k, pose_due) → state."""
    dt = cfg.dt
    m, inertia, l, r = cfg.m, cfg.I, cfg.l, cfg.r
    klin, krot = m * r / 2.0, inertia * r / (2.0 * l)
    mr, ir = m * r, inertia * r
    ch, sh = math.cos(cfg.heading), math.sin(cfg.heading)
    vd = math.hypot(cfg.speed * ch, cfg.speed * sh)
    mb = np.array([[1.0 / mr, 1.0 / mr], [l / ir, -l / ir]])  # M⁻¹B̄
    s_tau = max(cfg.torque_noise_std, MIN_STD)
    QV = jnp.asarray(dt * dt * mb @ np.diag([s_tau**2, s_tau**2]) @ mb.T
                     + KF_Q_FLOOR * np.eye(2))
    MB = jnp.asarray(mb)
    R_enc = jnp.asarray(np.diag([max(cfg.sigma_v, MIN_STD) ** 2,
                                 max(cfg.sigma_omega, MIN_STD) ** 2]))
    R_pose = jnp.asarray(np.diag([max(cfg.sigma_xy, MIN_STD) ** 2,
                                  max(cfg.sigma_xy, MIN_STD) ** 2,
                                  max(cfg.sigma_theta, MIN_STD) ** 2]))
    Qp = jnp.asarray(np.diag(np.maximum(np.asarray(cfg.process_pose_std), 0.0) ** 2))
    wm, wc, spread = _merwe(cfg)
    WM1, WC = jnp.asarray(wm[1:]), jnp.asarray(wc)
    I2 = jnp.eye(2)
    enc_period = cfg.period(cfg.enc_rate_hz)
    s_enc = jnp.asarray([cfg.sigma_v, cfg.sigma_omega])
    s_pose = jnp.asarray([cfg.sigma_xy, cfg.sigma_xy, cfg.sigma_theta])

    def unicycle(p: jax.Array, v: jax.Array, w: jax.Array) -> jax.Array:
        return jnp.stack([v * jnp.cos(p[2]), v * jnp.sin(p[2]), w])

    def ground(V: jax.Array, fl: jax.Array, fr: jax.Array) -> jax.Array:
        wl = (V[0] - l * V[1]) / r * fl
        wr = (V[0] + l * V[1]) / r * fr
        return jnp.stack([r * (wr + wl) / 2.0, r * (wr - wl) / (2.0 * l)])

    def step(s: State, row: jax.Array, k: jax.Array, pose_due: jax.Array) -> State:
        pose, V, vs, xh, P, Vh, PV = s
        t = k * dt
        # 1. reference (line)
        xd = cfg.start[0] + cfg.speed * t * ch
        yd = cfg.start[1] + cfg.speed * t * sh
        thd = cfg.heading
        # 2.-3. errors from the estimate
        vh, wh = Vh[0], Vh[1]
        ex, ey = xd - xh[0], yd - xh[1]
        c, sn = jnp.cos(xh[2]), jnp.sin(xh[2])
        eD = c * ex + sn * ey
        eL = -sn * ex + c * ey
        eth = wrap(thd - xh[2])
        ce, se = jnp.cos(eth), jnp.sin(eth)
        # 4. bioinspired kinematic law (ω_d = v̇_d = ω̇_d = 0 on a line)
        dL = -wh * eD + vd * se
        dth = -wh
        f = jnp.maximum(eD, 0.0)
        g = jnp.maximum(-eD, 0.0)
        lind = -cfg.A * vs + (cfg.B - vs) * f - (cfg.D + vs) * g
        vr = vs + vd * ce
        wr = cfg.C2 * vd * eL + cfg.C3 * vd * se
        vrd = lind - vd * se * dth
        wrd = cfg.C2 * (vd * dL) + cfg.C3 * (vd * ce * dth)
        # 5. torque law
        av = vrd + cfg.C4 * (vr - vh)
        aw = wrd + cfg.C5 * (wr - wh)
        tau = jnp.stack([klin * av + krot * aw, klin * av - krot * aw])
        # 7. plant: V Euler with τ + τ_d, slip, RK4 pose with V linear over the step
        tt = tau + cfg.torque_noise_std * row[_TQ0:_TQ0 + 2]
        V1 = V + dt * jnp.stack([(tt[0] + tt[1]) / mr, l * (tt[0] - tt[1]) / ir])
        fl = 1.0 + cfg.slip_std * row[_SL0]
        fr = 1.0 + cfg.slip_std * row[_SL0 + 1]
        Va, Vb = ground(V, fl, fr), ground(V1, fl, fr)
        Vm = 0.5 * (Va + Vb)
        k1 = unicycle(pose, Va[0], Va[1])
        k2 = unicycle(pose + 0.5 * dt * k1, Vm[0], Vm[1])
        k3 = unicycle(pose + 0.5 * dt * k2, Vm[0], Vm[1])
        k4 = unicycle(pose + dt * k3, Vb[0], Vb[1])
        pose1 = pose + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        # 8. shunting neuron, exact with e_D held
        a = cfg.A + f + g
        vinf = (cfg.B * f - cfg.D * g) / a
        vs1 = vinf + (vs - vinf) * jnp.exp(-a * dt)
        # 10. KF on V: predict with the commanded τ, encoder update (Joseph form)
        Vx = Vh + dt * (MB @ tau)
        PVx = PV + QV
        if enc_period == 1:
            z = V1 + s_enc * row[_EN0:_EN0 + 2]
            K = PVx @ _inv2(PVx + R_enc)
            IK = I2 - K
            Vx = Vx + K @ (z - Vx)
            PVx = IK @ PVx @ IK.T + K @ R_enc @ K.T
        # pose UKF predict, input the midpoint of V̂_k and V̂_{k+1}
        u = 0.5 * (Vh + Vx)
        G = dt * jnp.stack([jnp.stack([c, 0.0 * c]), jnp.stack([sn, 0.0 * c]),
                            jnp.stack([0.0 * c, 1.0 + 0.0 * c])])
        Q = G @ PVx @ G.T + Qp
        X = _points(xh, P, spread)
        th = X[:, 2]
        Y = X + dt * jnp.stack([u[0] * jnp.cos(th), u[0] * jnp.sin(th), u[1] + 0.0 * th],
                               axis=1)
        xp = _mean(Y, WM1)
        dY = _res(Y, xp)
        Pp = _wsum_outer(WC, dY, dY) + Q
        xp = xp.at[2].set(wrap(xp[2]))

        # pose update (h = identity) on points redrawn from the prediction
        def update(xp: jax.Array, Pp: jax.Array) -> tuple[jax.Array, jax.Array]:
            z = pose1 + s_pose * row[_PS0:_PS0 + 3]
            z = z.at[2].set(wrap(z[2]))
            Xs = _points(xp, Pp, spread)
            zh = _mean(Xs, WM1)
            dz = _res(Xs, zh)
            dx = _res(Xs, xp)
            S = _wsum_outer(WC, dz, dz) + R_pose
            Pxz = _wsum_outer(WC, dx, dz)
            K = Pxz @ _inv3(S)
            y = _res(z, zh)
            x1 = xp + K @ y
            x1 = x1.at[2].set(wrap(x1[2]))
            return x1, Pp - K @ Pxz.T

        xn, Pn = lax.cond(pose_due, update, lambda a, b: (a, b), xp, Pp)
        return (pose1, V1, vs1, xn, Pn, Vx, PVx)

    return step


def make_chunk_runner(cfg: Config) -> Any:
    """A jitted ``run(state, rows (T_c, N, 9), k0) → state`` over a chunk of steps.

    ``vmap`` over the members, ``lax.scan`` over the steps; the pose sensor is due on the
    steps where (k + 1) mod period = 0 (one flag for the whole batch, so ``lax.cond`` stays a
    branch under ``vmap``). The state is donated, so a chunk loop reuses its buffers.
    """
    if cfg.period(cfg.enc_rate_hz) != 1:
        raise ValueError("this baseline runs the encoders on every step")
    step = jax.vmap(_member_step(cfg), in_axes=(0, 0, None, None))
    period = cfg.period(cfg.pose_rate_hz)

    def body(s: State, xs: tuple[jax.Array, jax.Array]) -> tuple[State, None]:
        row, k = xs
        return step(s, row, k, (k + 1) % period == 0), None

    def run(s: State, rows: jax.Array, k0: jax.Array) -> State:
        ks = k0 + jnp.arange(rows.shape[0])
        out, _ = lax.scan(body, s, (rows, ks))
        return out

    return jax.jit(run, donate_argnums=(0,))


def run_jax(e0: np.ndarray, rows: np.ndarray, cfg: Config, chunk: int = 250) -> dict[str, Any]:
    """Run T = cfg.steps steps for (N, 8) initial normals and (N, ≥ T, D) step rows.

    Returns the final state as numpy arrays: pose (N, 3), V, v_s, x_hat (N, 3), P, V_hat, P_V.
    """
    run = make_chunk_runner(cfg)
    s = initial_state(e0, cfg)
    T = cfg.steps
    for k0 in range(0, T, chunk):
        s = run(s, device_rows(rows[:, k0:min(k0 + chunk, T)]), jnp.asarray(k0))
    names = ("pose", "V", "v_s", "x_hat", "P", "V_hat", "P_V")
    return {k: np.asarray(v) for k, v in zip(names, s, strict=True)}


# ----------------------------------------------------------------------------- check


def check_against_engine(n: int = 3, steps: int = 200, pose_rate_hz: float | None = None,
                         beams: int = 2, seed: int = 0) -> dict[str, Any]:
    """Run the engine and this loop on identical noise; the largest differences.

    Both run ``paper-straight-ukf`` for ``steps`` steps on the seeds ``derive_seeds(seed, n)``
    (``pose_rate_hz`` overrides ``sensors.pose.rate_hz``). Returns the max |difference| of
    the final x, y, θ (wrapped) and of x̂ (3) over the members, with the final values.
    """
    from diffdrive.scenario import load_scenario
    from diffdrive.sim.engine import simulate
    from diffdrive.sim.noise import derive_seeds

    cfg = Config()
    sets = [f"duration={steps * cfg.dt:g}"]
    if pose_rate_hz is not None:
        sets.append(f"sensors.pose.rate_hz={pose_rate_hz:g}")
    scen = load_scenario("paper-straight-ukf", sets)
    cfg = replace(cfg, steps=int(scen.steps), pose_rate_hz=scen.sensors.pose.rate_hz)
    seeds = derive_seeds(seed, n)
    res = simulate(scen, seeds=seeds, keep=n)
    tr = res.trajectories
    eng = np.stack([tr[c][-1] for c in ("x", "y", "theta", "x_hat", "y_hat", "theta_hat")],
                   axis=1)
    e0, rows = draw_normals(seeds, cfg.steps, row_dim(True, beams))
    out = run_jax(e0, rows, cfg)
    ours = np.concatenate([out["pose"], out["x_hat"]], axis=1)
    d = ours - eng
    d[:, [2, 5]] = (d[:, [2, 5]] + math.pi) % TWO_PI - math.pi
    return {"n": n, "steps": cfg.steps, "pose_rate_hz": cfg.pose_rate_hz,
            "max_abs_diff_pose": float(np.max(np.abs(d[:, :3]))),
            "max_abs_diff_x_hat": float(np.max(np.abs(d[:, 3:]))),
            "engine_final": eng.tolist(), "jax_final": ours.tolist(),
            "status": [str(x) for x in res.status]}


# ----------------------------------------------------------------------------- timing


def time_jax(sizes: Sequence[int] = (1, 100, 1000, 10000), steps: int = 1000,
             repeats: int = 3, pose_rate_hz: float | None = 100.0,
             chunk: int = 250) -> list[dict[str, Any]]:
    """Median µs per robot-step at each N, after a warm-up call that compiles.

    The rows of normals are drawn once per N (one chunk of ``chunk`` steps, reused for every
    chunk: values do not change the cost) and put on the device before the clock starts, so
    the time is the loop's alone, without drawing or transferring noise (the engine's time
    includes its generators). ``pose_rate_hz = 100`` updates the pose UKF every step, like
    the FilterPy loop.
    """
    cfg = replace(Config(), steps=steps, pose_rate_hz=pose_rate_hz)
    run = make_chunk_runner(cfg)
    chunk = min(chunk, steps)
    out = []
    for n in sizes:
        seeds = list(range(n))
        e0, rows = draw_normals(seeds, chunk - 1, row_dim())
        dev = jax.block_until_ready(device_rows(rows))
        t0 = time.perf_counter()
        jax.block_until_ready(run(initial_state(e0, cfg), dev, jnp.asarray(0)))
        compile_s = time.perf_counter() - t0
        samples = []
        for _ in range(repeats):
            s = jax.block_until_ready(initial_state(e0, cfg))
            c0 = time.process_time()
            t0 = time.perf_counter()
            for k0 in range(0, steps, chunk):
                s = run(s, dev, jnp.asarray(k0))
            jax.block_until_ready(s)
            samples.append(time.perf_counter() - t0)
            cpu = time.process_time() - c0
        med = statistics.median(samples)
        out.append({"n": n, "steps": (steps // chunk) * chunk, "repeats": repeats,
                    "samples_s": samples, "median_s": med, "first_call_s": compile_s,
                    "us_per_robot_step": med / (n * (steps // chunk) * chunk) * 1e6,
                    "cpu_over_wall": cpu / samples[-1] if samples[-1] > 0 else None})
    return out


def jax_info() -> dict[str, Any]:
    """Versions and the CPU-thread settings in force."""
    return {"jax": jax.__version__, "jaxlib": getattr(jax.lib, "__version__", None)
            or jax.__version__, "devices": [str(d) for d in jax.devices()],
            "XLA_FLAGS": os.environ.get("XLA_FLAGS", ""),
            "affinity": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
            else None}


if __name__ == "__main__":  # pragma: no cover
    print(check_against_engine())
    for row in time_jax((1, 100, 1000), steps=500, repeats=2):
        print(row["n"], f"{row['us_per_robot_step']:.3f} us/robot-step")
