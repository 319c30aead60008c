"""The offline filter over a log, batched over N candidate noise settings.

Implementation choice (docs/logs.md): the general batched filters of
:mod:`diffdrive.estimation` (``ukf_predict`` / ``ukf_update``, ``kf_predict`` / ``kf_update``)
with the project's model functions (``models.arc_step``, ``models.arc_jacobians``,
``estimation.unicycle_step``) and the sensors' measurement models the loop hands a user's
estimator (``sim.plug.measurement_models``). These accept per-member (N, …) Q and R, so N
candidate noise settings of ``fit`` run as the members of one batch, and they expose each
update's innovation and S, so the log-likelihood and the NIS per sensor come from them.

The pose filter is the additive UKF of docs/step.md (kinematic: Q = G_w Q_w G_wᵀ + Q_p, G_w the
arc Jacobian times ∂(v, ω)/∂φ̇ times [I, diag(u)]; dynamic: a KF on V from the torques and the
wheel sensors, u the midpoint V̂, Q = G P_V Gᵀ + Q_p): the URTS smoother then runs on exactly
the filter's model (its per-step fx, u and Q).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from diffdrive.angles import wrap_angle
from diffdrive.estimation import (
    CovarianceError,
    MerweScaledSigmaPoints,
    angle_residual,
    circular_mean,
    ekf_predict,
    ekf_update,
    kf_update,
    ukf_predict,
    ukf_update,
    unicycle_jacobian_state,
    unicycle_step,
)
from diffdrive.logs.format import Log, LogError
from diffdrive.models.dynamics import input_matrix
from diffdrive.models.kinematics import arc_jacobians, arc_step
from diffdrive.scenario.schema import Scenario
from diffdrive.sensors.kernels import ranges as range_kernel
from diffdrive.sim.build import MIN_STD, build_arena, robot_params
from diffdrive.sim.engine import Batch
from diffdrive.sim.plug import measurement_models

Array = NDArray[np.float64]
POSE_KINDS = ("pose", "heading", "ranges")
VEL_KINDS = ("encoders", "wheel_rates", "gyro")
LOG_2PI = math.log(2.0 * math.pi)

#: the noise parameters `fit` can estimate, and how each is read from a scenario
NOISE_PARAMS = (
    "robot.wheel_rate_noise_std",   # motor noise σ_m [rad/s] (kinematic)
    "robot.slip_std",               # slip σ_s (kinematic)
    "robot.torque_noise_std",       # torque disturbance σ_τ [N m] (dynamic)
    "estimation.process_pose_std",  # one σ for the three pose components
    "sensors.encoders.sigma_v", "sensors.encoders.sigma_omega", "sensors.wheel_rates.sigma",
    "sensors.gyro.sigma", "sensors.pose.sigma_xy", "sensors.pose.sigma_theta",
    "sensors.heading.sigma", "sensors.ranges.sigma_abs", "sensors.ranges.sigma_rel",
    # the initial covariance: the σ of the initial pose's x and y [m], and of its θ [rad]
    "robot.initial_pose_std.xy", "robot.initial_pose_std.theta",
)


def scenario_noise(s: Scenario) -> dict[str, float]:
    """The filter's assumed noise of ``s`` (the estimation's σ where it overrides the robot's)."""
    e, rb, sn = s.estimation, s.robot, s.sensors
    pick = lambda a, b: float(b if a is None else a)  # noqa: E731
    return {
        "robot.wheel_rate_noise_std": pick(e.wheel_rate_noise_std, rb.wheel_rate_noise_std),
        "robot.slip_std": pick(e.slip_std, rb.slip_std),
        "robot.torque_noise_std": pick(e.torque_noise_std, rb.torque_noise_std),
        "estimation.process_pose_std": float(np.max(e.process_pose_std)),
        "sensors.encoders.sigma_v": float(sn.encoders.sigma_v),
        "sensors.encoders.sigma_omega": float(sn.encoders.sigma_omega),
        "sensors.wheel_rates.sigma": float(sn.wheel_rates.sigma),
        "sensors.gyro.sigma": float(sn.gyro.sigma),
        "sensors.pose.sigma_xy": float(sn.pose.sigma_xy),
        "sensors.pose.sigma_theta": float(sn.pose.sigma_theta),
        "sensors.heading.sigma": float(sn.heading.sigma),
        "sensors.ranges.sigma_abs": float(sn.ranges.sigma_abs),
        "sensors.ranges.sigma_rel": float(sn.ranges.sigma_rel),
        "robot.initial_pose_std.xy": float(max(rb.initial_pose_std[0], rb.initial_pose_std[1])),
        "robot.initial_pose_std.theta": float(rb.initial_pose_std[2]),
    }


@dataclass
class FilterRun:
    """The offline filter's output over a log of T+1 rows, for N members.

    x (N, T+1, 3), P (N, T+1, 3, 3): filtered pose; us (N, T+1, 2) the body velocity and
    Qs (N, T+1, 3, 3) the Q of the predict that led to row k (row 0 unused); loglik (N,) the
    innovation log-likelihood Σ −½(yᵀS⁻¹y + log det S + m log 2π) (Harvey 1989, eq. 3.4.7);
    nis[kind] (N, T+1) (NaN where not updated), dof[kind] (N, T+1) its degrees of freedom;
    y[kind] (N, T+1, m) innovations and sd[kind] (N, T+1, m) √diag S (NaN where not updated).
    """

    x: Array
    P: Array
    us: Array
    Qs: Array
    loglik: Array
    nis: dict[str, Array] = field(default_factory=dict)
    dof: dict[str, Array] = field(default_factory=dict)
    y: dict[str, Array] = field(default_factory=dict)
    sd: dict[str, Array] = field(default_factory=dict)
    points: Any = None
    dt: float = 0.0
    kinematic: bool = True
    ekf: bool = False  #: the pose filter was the EKF (smoothed by the extended RTS)
    V: Array | None = None  #: (N, T+1, 2) the velocity KF's posteriors (dynamic mode)
    PV: Array | None = None  #: (N, T+1, 2, 2)
    QV: Array | None = None  #: (N, 2, 2) its process noise
    BV: Array | None = None  #: (2, 2) its input matrix dt M⁻¹B̄ (V' = V + BV τ)


def _noise(s: Scenario, noise: dict[str, Any] | None, N: int) -> dict[str, Array]:
    base = scenario_noise(s)
    out = {k: np.full(N, v) for k, v in base.items()}
    for k, v in (noise or {}).items():
        if k not in out:
            raise KeyError(f"noise parameter {k!r}: expected one of {', '.join(NOISE_PARAMS)}")
        out[k] = np.broadcast_to(np.asarray(v, dtype=np.float64), (N,)).copy()
    return {k: np.maximum(v, MIN_STD) for k, v in out.items()}


def fx_arc(sig: Array, dt: float, u: Array) -> Array:
    """The kinematic predict: the exact arc of body velocity u (N, 2) from points (N, S, 3)."""
    N, S, _ = sig.shape
    uu = np.repeat(u, S, axis=0)
    return arc_step(sig.reshape(N * S, 3), uu[:, 0], uu[:, 1], dt).reshape(N, S, 3)


def fx_euler(sig: Array, dt: float, u: Array) -> Array:
    """The dynamic predict: Euler unicycle step of u (N, 2) from points (N, S, 3)."""
    N, S, _ = sig.shape
    return unicycle_step(sig.reshape(N * S, 3), np.repeat(u, S, axis=0), dt).reshape(N, S, 3)


def ekf_model(kin: bool, dt: float) -> tuple[Any, Any]:
    """The EKF's f(x, u) and ∂f/∂x on (N, 3) states: the arc (kinematic) or the Euler
    unicycle (dynamic), the same models as the UKF's."""
    if kin:
        def f(x: Array, u: Array) -> Array:
            return np.asarray(arc_step(x, u[:, 0], u[:, 1], dt))

        def F(x: Array, u: Array) -> Array:
            return np.asarray(arc_jacobians(x, u[:, 0], u[:, 1], dt)[0])
    else:
        def f(x: Array, u: Array) -> Array:
            return np.asarray(unicycle_step(x, u, dt))

        def F(x: Array, u: Array) -> Array:
            return np.asarray(unicycle_jacobian_state(x, u, dt))
    return f, F


def loop_ranges(b: Batch) -> Any:
    """The loop's range model on (..., 3) poses → (..., B): ``sensors.kernels.ranges`` point by
    point, which ranges a point outside the arena from the nearest wall point moved 1e-9 m
    inward (docs/step.md; ``RangeFinders.h`` returns inf there, which a sigma point far out in
    a wide prior would turn into a NaN mean), clipped to max_range like ``RangeFinders.h``."""
    cs, rp = b.cs, b.lp.rng

    def h(x: Array) -> Array:
        flat = np.ascontiguousarray(np.asarray(x, dtype=np.float64).reshape(-1, 3))
        out = np.empty((flat.shape[0], cs.beams.size))
        for i in range(flat.shape[0]):
            range_kernel(flat[i, 0], flat[i, 1], flat[i, 2], cs.beams, cs.starts, cs.ends,
                         cs.lengths, rp, out, i)
        return np.minimum(out, rp.max_range).reshape(*np.shape(x)[:-1], cs.beams.size)

    return h


def _ekf_h(kind: str, cols: NDArray[np.int64], arena: Any, mounts: Array) -> Any:
    """∂h/∂x of a pose-level sensor: identity rows (pose, heading), or the ray cast's
    Jacobian (``WallMap.ray_distance_jacobian``) of the beams ``cols``."""
    if kind in ("pose", "heading"):
        rows = np.eye(3) if kind == "pose" else np.array([[0.0, 0.0, 1.0]])
        return lambda x: np.broadcast_to(rows, (x.shape[0], *rows.shape))

    def H(x: Array) -> Array:
        m = mounts[cols]
        org = np.repeat(x[:, None, :2], m.size, axis=1)
        J = arena.ray_distance_jacobian(org, x[:, None, 2] + m[None, :])[1]  # (N, B, 3)
        return np.asarray(J)

    return H


def check_compatible(log: Log, s: Scenario) -> None:
    """The log and the model agree on mode, dt and the range finder's beams."""
    mode = s.robot.mode
    if log.mode != mode:
        raise LogError(f"{log.source}: header mode={log.mode}, expected the model "
                       f"{s.name}'s mode={mode}")
    if not math.isclose(log.dt, s.dt, rel_tol=1e-9):
        raise LogError(f"{log.source}: header dt={log.dt!r}, expected the model {s.name}'s "
                       f"dt={s.dt!r}")
    if "ranges" in log.readings:
        B = len(s.sensors.ranges.mount_angles)
        if log.readings["ranges"].shape[1] != B:
            raise LogError(f"{log.source}: columns 'ranges.*': "
                           f"{log.readings['ranges'].shape[1]} beams, expected {B} "
                           f"(sensors.ranges.mount_angles of {s.name})")


def run_filter(log: Log, s: Scenario, noise: dict[str, Any] | None = None, N: int = 1,
               *, keep: bool = True) -> FilterRun:
    """The offline filter over ``log`` with the model ``s``, for N members whose noise
    parameters ``noise`` (name → scalar or (N,)) override the scenario's. ``keep=False``
    stores nothing per step (the log-likelihood only, for ``fit``)."""
    check_compatible(log, s)
    p = robot_params(s)
    b = Batch(s, [s.seed])  # the loop's sensor parameters and measurement models
    models = {m.kind: m for m in measurement_models(s, b.lp.sensors, b.lp.rng, p)}
    h_ranges = loop_ranges(b)
    kin = s.robot.mode == "kinematic"
    e, dt, T1 = s.estimation, float(s.dt), log.t.size
    ekf = e.pose_filter == "ekf"
    f_ekf, F_ekf = ekf_model(kin, dt)
    arena = build_arena(s)
    mounts = np.asarray(s.sensors.ranges.mount_angles, dtype=np.float64)
    nz = _noise(s, noise, N)
    pts = MerweScaledSigmaPoints(3, e.alpha, e.beta, e.kappa)
    xmean, xres = circular_mean(2), angle_residual(2)
    x = np.tile(np.asarray(s.robot.initial_pose, float), (N, 1))
    # P0 = diag(robot.initial_pose_std² + initial_error_std²), floored (docs/step.md), with
    # each member's fitted initial σ's
    std0 = np.tile(np.asarray(s.robot.initial_pose_std, dtype=np.float64), (N, 1))
    given = noise or {}
    if "robot.initial_pose_std.xy" in given:
        std0[:, :2] = nz["robot.initial_pose_std.xy"][:, None]
    if "robot.initial_pose_std.theta" in given:
        std0[:, 2] = nz["robot.initial_pose_std.theta"]
    var0 = std0 ** 2 + np.asarray(e.initial_error_std) ** 2
    # a fitted initial σ is not floored (a floor would make the likelihood flat below it)
    fitted0 = any(k.startswith("robot.initial_pose_std") for k in given)
    P = np.maximum(var0, MIN_STD ** 2 if fitted0 else e.initial_variance_floor)[:, :, None] \
        * np.eye(3)
    Vh = np.tile(np.asarray(s.robot.initial_velocity, float), (N, 1))
    PV = np.tile(np.eye(2) * e.initial_variance_floor, (N, 1, 1))
    MB = input_matrix(p)
    kinds = [k for k in (VEL_KINDS if not kin else ()) + POSE_KINDS if k in log.readings]
    run = FilterRun(
        x=np.full((N, T1, 3) if keep else (N, 1, 3), np.nan),
        P=np.full((N, T1, 3, 3) if keep else (N, 1, 3, 3), np.nan),
        us=np.zeros((N, T1, 2) if keep else (N, 1, 2)),
        Qs=np.zeros((N, T1, 3, 3) if keep else (N, 1, 3, 3)), loglik=np.zeros(N),
        points=pts, dt=dt, kinematic=kin, ekf=ekf)
    if keep:
        run.x[:, 0], run.P[:, 0] = x, P
        if not kin:
            run.V, run.PV = np.full((N, T1, 2), np.nan), np.full((N, T1, 2, 2), np.nan)
            run.V[:, 0], run.PV[:, 0] = Vh, PV
        for k in kinds:
            m = log.readings[k].shape[1]
            run.nis[k] = np.full((N, T1), np.nan)
            run.dof[k] = np.zeros((N, T1))
            run.y[k] = np.full((N, T1, m), np.nan)
            run.sd[k] = np.full((N, T1, m), np.nan)
    qp = nz["estimation.process_pose_std"] ** 2
    Qp = qp[:, None, None] * np.eye(3)
    # ∂(v, ω)/∂(φ̇_L, φ̇_R) (docs/model.md §1)
    Jw = np.array([[p.r / 2, p.r / 2], [-p.r / (2 * p.l), p.r / (2 * p.l)]])
    sm2, ss2 = nz["robot.wheel_rate_noise_std"] ** 2, nz["robot.slip_std"] ** 2
    tq2 = nz["robot.torque_noise_std"] ** 2
    Q_V = (dt ** 2) * np.einsum("ij,njk,lk->nil", MB, tq2[:, None, None] * np.eye(2), MB) \
        + 1e-9 * np.eye(2)
    run.QV, run.BV = Q_V, MB * dt
    R_of = {
        "encoders": np.stack([nz["sensors.encoders.sigma_v"],
                              nz["sensors.encoders.sigma_omega"]], -1) ** 2,
        "wheel_rates": np.stack([nz["sensors.wheel_rates.sigma"]] * 2, -1) ** 2,
        "gyro": nz["sensors.gyro.sigma"][:, None] ** 2,
        "pose": np.stack([nz["sensors.pose.sigma_xy"], nz["sensors.pose.sigma_xy"],
                          nz["sensors.pose.sigma_theta"]], -1) ** 2,
        "heading": nz["sensors.heading.sigma"][:, None] ** 2,
    }
    H_of = {"encoders": np.eye(2), "gyro": np.array([[0.0, 1.0]]),
            "wheel_rates": np.array([[1 / p.r, -p.l / p.r], [1 / p.r, p.l / p.r]])}
    sa, sr = nz["sensors.ranges.sigma_abs"], nz["sensors.ranges.sigma_rel"]
    # a saturated reading sits at max_range, or just below it after a bag's float32
    max_range = min(float(s.sensors.ranges.max_range),
                    float(np.float32(s.sensors.ranges.max_range)))

    def book(kind: str, k: int, mask: NDArray[np.bool_], y: Array, S: Array, nis: Array,
             cols: NDArray[np.int64]) -> None:
        m = cols.size
        sign, logdet = np.linalg.slogdet(S)
        ll = -0.5 * (nis + logdet + m * LOG_2PI)
        run.loglik += np.where(mask & ~dead, ll, 0.0)
        if keep:
            run.nis[kind][mask, k] = nis[mask]
            run.dof[kind][mask, k] = m
            sel = np.ix_(np.flatnonzero(mask), np.array([k]), cols)  # members, row k, comps
            run.y[kind][sel] = y[mask][:, None, :]
            run.sd[kind][sel] = np.sqrt(np.diagonal(S, axis1=1, axis2=2))[mask][:, None, :]

    dead = np.zeros(N, dtype=bool)
    x0, P0 = x[0].copy(), P[0].copy()

    def kill(bad: NDArray[np.bool_]) -> None:
        """A candidate whose filter broke down (non-finite, not positive definite) scores
        −inf and carries a harmless state on, so the batch's other members go on."""
        dead[bad] = True
        run.loglik[bad] = -np.inf
        x[bad], P[bad] = x0, P0

    def guarded(f: Any) -> Any:
        if N == 1:
            return f()
        for _ in range(N):
            try:
                return f()
            except CovarianceError as exc:
                if exc.member is None:
                    raise
                kill(np.arange(N) == exc.member)
        return f()

    for step in range(T1 - 1):
        a = log.inputs[step]
        k1 = step + 1
        bad = ~(np.isfinite(x).all(axis=1) & np.isfinite(P).all(axis=(1, 2)))
        if bad.any() and N > 1:
            kill(bad)
        if kin:
            u = np.tile(Jw @ a, (N, 1))  # body velocity of the commanded wheel rates
            _, G = arc_jacobians(x, u[:, 0], u[:, 1], dt)
            Gw = G @ Jw  # ∂pose/∂φ̇; the slip s enters as u ⊙ s (docs/step.md, predict)
            Q = (np.einsum("nij,nkj->nik", Gw, Gw) * sm2[:, None, None]
                 + np.einsum("nij,nkj->nik", Gw * a, Gw * a) * ss2[:, None, None] + Qp)
            fx: Any = fx_arc
        else:
            V0 = Vh.copy()
            Vh = Vh + (MB @ a) * dt
            PV = PV + Q_V
            for kind in VEL_KINDS:
                z = log.readings.get(kind)
                if z is None or not np.isfinite(z[k1]).all():
                    continue
                mask = np.ones(N, dtype=bool)
                r = kf_update(Vh, PV, np.tile(z[k1], (N, 1)), H_of[kind],
                              R_of[kind][..., None] * np.eye(R_of[kind].shape[1]))
                Vh, PV = r.x, r.P
                book(kind, k1, mask, r.y, r.S, r.nis, np.arange(z.shape[1]))
            if keep and run.V is not None and run.PV is not None:
                run.V[:, k1], run.PV[:, k1] = Vh, PV
            u = 0.5 * (V0 + Vh)  # velocity_input = "midpoint"
            c, sn = np.cos(x[:, 2]), np.sin(x[:, 2])
            G = np.zeros((N, 3, 2))
            G[:, 0, 0], G[:, 1, 0], G[:, 2, 1] = dt * c, dt * sn, dt
            Q = np.einsum("nij,njk,nlk->nil", G, PV, G) + Qp
            fx = fx_euler
        Q = np.where(np.isfinite(Q), Q, 0.0)
        if ekf:
            pr = guarded(lambda x=x, P=P, Q=Q, u=u: ekf_predict(x, P, f_ekf, F_ekf, Q,
                                                               fx_args={"u": u}))
        else:
            pr = guarded(lambda x=x, P=P, Q=Q, u=u, fx=fx: ukf_predict(
                x, P, fx, pts, dt, Q, fx_args={"u": u}, x_mean_fn=xmean, residual_x=xres))
        pr.x[:, 2] = wrap_angle(pr.x[:, 2])
        x, P = pr.x, pr.P
        if keep:
            run.us[:, k1], run.Qs[:, k1] = u, Q
        for kind in POSE_KINDS:
            z = log.readings.get(kind)
            if z is None:
                continue
            zk = z[k1]
            mm = models[kind]
            if kind == "ranges":
                cols = np.flatnonzero(np.isfinite(zk) & (zk < max_range))
                if cols.size == 0:
                    continue
                zhat = h_ranges(x)[:, cols]
                sig = np.maximum(np.hypot(sa[:, None], sr[:, None] * zhat), MIN_STD)
                R = sig[..., None] ** 2 * np.eye(cols.size)

                def hx(sg: Array, cols: NDArray[np.int64] = cols, h: Any = h_ranges) -> Array:
                    return np.asarray(h(sg)[..., cols])

                hooks_z: dict[str, Any] = {}
            else:
                if not np.isfinite(zk).all():
                    continue
                cols = np.arange(zk.size)
                R = R_of[kind][..., None] * np.eye(zk.size)
                hx = mm.h  # type: ignore[assignment]
                ai = [int(j) for j in np.flatnonzero(mm.angular)]
                hooks_z = {"z_mean_fn": circular_mean(ai), "residual_z": angle_residual(ai)}
            R = np.where(np.isfinite(R), R, 1.0)
            if ekf:
                Hj = _ekf_h(kind, cols, arena, mounts)
                ru = guarded(lambda x=x, P=P, R=R, hx=hx, zk=zk, Hj=Hj, cols=cols,
                             hz=hooks_z: ekf_update(x, P, np.tile(zk[cols], (N, 1)), hx, Hj, R,
                                                    residual_z=hz.get("residual_z")))
            else:
                ru = guarded(lambda x=x, P=P, R=R, hx=hx, cols=cols, zk=zk, hz=hooks_z:
                             ukf_update(x, P, np.tile(zk[cols], (N, 1)), hx, pts, R,
                                        residual_x=xres, **hz))
            x, P = ru.x, ru.P
            x[:, 2] = wrap_angle(x[:, 2])
            book(kind, k1, np.ones(N, dtype=bool), ru.y, ru.S, ru.nis, cols)
        if keep:
            run.x[:, k1], run.P[:, k1] = x, P
    return run
