"""The offline filter over a log: the loop's own compiled filters on the log's readings.

A log is replayed through the estimation stages of :mod:`diffdrive.sim.loop`
(:func:`diffdrive.sim.replay.replay`): the velocity KF and the pose filter the scenario names
(augmented or additive UKF, EKF), with its gates, for N members whose noise parameters differ
(the candidate settings of ``fit``, as per-member values of one plan). So ``estimate`` on a
recorded run gives the run's own estimates, and a fit scores each candidate with the filter
that would run. This module maps the noise parameters onto the scenario's keys, checks that a
log fits its model, and gathers what the smoothers need; it has no filter maths of its own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from diffdrive.estimation import (
    MerweScaledSigmaPoints,
)
from diffdrive.logs.format import VERSION, Log, LogError
from diffdrive.scenario.schema import Scenario
from diffdrive.sensors.kernels import LANDMARK_SLOTS, MIN_STD
from diffdrive.sim import loop
from diffdrive.sim.plan import Plan, make_plan
from diffdrive.sim.replay import replay

Array = NDArray[np.float64]
POSE_KINDS = ("pose", "heading", "ranges")
VEL_KINDS = ("encoders", "wheel_rates", "gyro")

#: the velocity inputs' noise parameters (scenario keys of robot.velocity_noise)
VELOCITY_NOISE = tuple(f"robot.velocity_noise.{k}" for k in (
    "sigma_v", "sigma_omega", "alpha1", "alpha2", "alpha3", "alpha4"))

#: the noise parameters `fit` can estimate, and how each is read from a scenario
NOISE_PARAMS = (
    "robot.wheel_rate_noise_std",   # motor noise σ_m [rad/s] (kinematic)
    "robot.slip_std",               # slip σ_s (kinematic)
    "robot.torque_noise_std",       # torque disturbance σ_τ [N m] (dynamic)
    "estimation.process_pose_std",  # one σ for the three pose components
    "sensors.encoders.sigma_v", "sensors.encoders.sigma_omega", "sensors.wheel_rates.sigma",
    "sensors.gyro.sigma", "sensors.pose.sigma_xy", "sensors.pose.sigma_theta",
    "sensors.heading.sigma", "sensors.ranges.sigma_abs", "sensors.ranges.sigma_rel",
    "sensors.landmarks.sigma_range", "sensors.landmarks.sigma_range_rel",
    "sensors.landmarks.sigma_bearing",
    # the initial covariance: the σ of the initial pose's x and y [m], and of its θ [rad]
    "robot.initial_pose_std.xy", "robot.initial_pose_std.theta",
    # velocity inputs (robot.inputs = "velocity"): constant σ_v [m/s], σ_ω [rad/s], and the
    # odometry motion model's α₁ … α₄ (var(v) = σ_v² + α₁v² + α₂ω², var(ω) = σ_ω² + α₃v² + α₄ω²)
    *VELOCITY_NOISE,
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
        "sensors.landmarks.sigma_range": float(sn.landmarks.sigma_range),
        "sensors.landmarks.sigma_range_rel": float(sn.landmarks.sigma_range_rel),
        "sensors.landmarks.sigma_bearing": float(sn.landmarks.sigma_bearing),
        "robot.initial_pose_std.xy": float(max(rb.initial_pose_std[0], rb.initial_pose_std[1])),
        "robot.initial_pose_std.theta": float(rb.initial_pose_std[2]),
        **{k: float(getattr(rb.velocity_noise, k.rsplit(".", 1)[1])) for k in VELOCITY_NOISE},
    }


@dataclass
class FilterRun:
    """The offline filter's output over a log of T+1 rows, for N members.

    x (N, T+1, 3), P (N, T+1, 3, 3): filtered pose; us (N, T+1, 2) the pose filter's input
    (the wheel rates, or V̂) and Qs (N, T+1, 3, 3) the additive Q of the predict that led to
    row k (row 0 unused); plan: the replay's plan; inputs (T, 2) the log's; loglik (N,) the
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
    dts: Array | None = None  #: (T,) the interval of each row's predict [s]
    V: Array | None = None  #: (N, T+1, 2) the velocity KF's posteriors (dynamic mode)
    PV: Array | None = None  #: (N, T+1, 2, 2)
    QV: Array | None = None  #: (N, 2, 2) its process noise
    BV: Array | None = None  #: (2, 2) its input matrix dt M⁻¹B̄ (V' = V + BV τ)
    plan: Plan | None = None
    inputs: Array | None = None
    #: (N,) readings offered to the filters, those the gate rejected, and landmark readings of
    #: an id not in the model's map (skipped)
    updates: NDArray[np.int64] | None = None
    rejected: NDArray[np.int64] | None = None
    unknown: NDArray[np.int64] | None = None
    recoveries: NDArray[np.int64] | None = None  #: (N,) lock-outs recovered from
    #: (N, AD_SLOTS) estimation.adaptive's learnt σ over the prior σ at the end, by
    #: loop.AD_COMPONENTS (None when it is off)
    sigma_ratio: Array | None = None


def check_compatible(log: Log, s: Scenario) -> None:
    """The log and the model agree on mode, inputs, dt (version 1) and the range finder's
    beams."""
    mode = s.robot.mode
    if log.mode != mode:
        raise LogError(f"{log.source}: header mode={log.mode}, expected the model "
                       f"{s.name}'s mode={mode}")
    if (log.inputs_kind == "velocity") != (s.robot.inputs == "velocity"):
        raise LogError(f"{log.source}: header inputs={log.inputs_kind}, expected the model "
                       f"{s.name}'s robot.inputs={s.robot.inputs} (set robot.inputs = "
                       f"\"{log.inputs_kind}\" to filter this log)")
    if log.version == VERSION and not math.isclose(log.dt, s.dt, rel_tol=1e-9):
        raise LogError(f"{log.source}: header dt={log.dt!r}, expected the model {s.name}'s "
                       f"dt={s.dt!r}")
    if "landmarks" in log.readings:
        slots = log.readings["landmarks"].shape[1] // 3
        if slots > LANDMARK_SLOTS or log.readings["landmarks"].shape[1] % 3:
            raise LogError(f"{log.source}: columns 'landmarks.*': {slots} slots, expected at "
                           f"most {LANDMARK_SLOTS} (id, range, bearing) slots a row (more "
                           "readings at one time go into further rows at that time)")
    if "ranges" in log.readings:
        B = len(s.sensors.ranges.mount_angles)
        if log.readings["ranges"].shape[1] != B:
            raise LogError(f"{log.source}: columns 'ranges.*': "
                           f"{log.readings['ranges'].shape[1]} beams, expected {B} "
                           f"(sensors.ranges.mount_angles of {s.name})")


def intervals(log: Log, dt: float) -> Array | None:
    """(T,) the interval of each row's predict, t_k+1 − t_k, or None for a version-1 log (the
    model's dt throughout). An interval that differs from the model's ``dt`` by no more than
    the rounding of the times themselves (4 ε (|t_k+1| + dt), times written as decimals of k·dt)
    is taken as ``dt``, so that the replay runs the model's own numbers on it: a version-2 log
    at one step gives the version-1 estimate bit for bit."""
    if log.version == VERSION:
        return None
    d = np.diff(log.t)
    tol = 4.0 * np.finfo(np.float64).eps * (np.abs(log.t[1:]) + dt)
    return np.where(np.abs(d - dt) <= tol, dt, d)


#: where the filter reads each noise parameter in a scenario (the estimation's own σ where the
#: robot's is the plant's)
FILTER_KEYS = {
    "robot.wheel_rate_noise_std": "estimation.wheel_rate_noise_std",
    "robot.slip_std": "estimation.slip_std",
    "robot.torque_noise_std": "estimation.torque_noise_std",
}


def noise_values(s: Scenario, noise: dict[str, Any] | None, N: int) -> dict[str, list[Any]]:
    """The per-member values of a plan that give N members the noise ``noise`` (name → scalar
    or (N,), names of NOISE_PARAMS), each σ floored at MIN_STD."""
    given: dict[str, Array] = {}
    for k, v in (noise or {}).items():
        if k not in NOISE_PARAMS:
            raise KeyError(f"noise parameter {k!r}: expected one of {', '.join(NOISE_PARAMS)}")
        given[k] = np.maximum(np.broadcast_to(np.asarray(v, dtype=np.float64), (N,)), MIN_STD)
    values: dict[str, list[Any]] = {}
    for k, v in given.items():
        if k == "estimation.process_pose_std":
            values[k] = [[float(a)] * 3 for a in v]
        elif not k.startswith("robot.initial_pose_std"):
            values[FILTER_KEYS.get(k, k)] = [float(a) for a in v]
    if any(k.startswith("robot.initial_pose_std") for k in given):
        std0 = np.tile(np.asarray(s.robot.initial_pose_std, dtype=np.float64), (N, 1))
        if "robot.initial_pose_std.xy" in given:
            std0[:, :2] = given["robot.initial_pose_std.xy"][:, None]
        if "robot.initial_pose_std.theta" in given:
            std0[:, 2] = given["robot.initial_pose_std.theta"]
        values["robot.initial_pose_std"] = std0.tolist()
    return values


def run_filter(log: Log, s: Scenario, noise: dict[str, Any] | None = None, N: int = 1,
               *, keep: bool = True) -> FilterRun:
    """The loop's filters over ``log`` with the model ``s``, for N members whose noise
    parameters ``noise`` (name → scalar or (N,)) override the scenario's. ``keep=False``
    stores nothing per step (the log-likelihood only, for ``fit``)."""
    check_compatible(log, s)
    values = noise_values(s, noise, N)
    # a fitted initial σ is not floored at initial_variance_floor (start_of)
    fitted0 = any(k.startswith("robot.initial_pose_std") for k in (noise or {}))
    plan = make_plan(s, [s.seed] * N, values, replay=True, unfloored_start=fitted0)
    dts = intervals(log, float(s.dt))
    r = replay(plan, log.inputs[:-1], log.readings, keep=keep, dt=dts)
    e = s.estimation
    kin = s.robot.mode == "kinematic"
    names = loop.member_names()
    col = {n: names.index(f"est.{n}") for n in ("qv00", "qv01", "qv11")}
    mp = np.broadcast_to(plan.MP, (N, plan.MP.shape[1]))
    QV = np.empty((N, 2, 2))
    QV[:, 0, 0], QV[:, 1, 1] = mp[:, col["qv00"]], mp[:, col["qv11"]]
    QV[:, 0, 1] = QV[:, 1, 0] = mp[:, col["qv01"]]
    est = plan.lp.est
    run = FilterRun(
        x=r.x, P=r.P, us=r.u, Qs=r.Q, loglik=r.loglik,
        points=MerweScaledSigmaPoints(3, e.alpha, e.beta, e.kappa), dt=float(s.dt),
        kinematic=kin, ekf=e.pose_filter == "ekf",
        dts=np.full(log.steps, float(s.dt)) if dts is None else dts,
        QV=QV, BV=np.array([[est.bv00, est.bv01], [est.bv10, est.bv11]]), plan=plan,
        inputs=np.ascontiguousarray(log.inputs[:-1], dtype=np.float64),
        updates=r.updates, rejected=r.rejected, unknown=r.unknown, recoveries=r.recoveries,
        sigma_ratio=r.sigma_ratio)
    if not kin and keep:
        run.V, run.PV = r.V, r.PV
    for k in r.nis:
        if kin and k in VEL_KINDS:
            continue
        run.nis[k] = r.nis[k]
        run.y[k], run.sd[k] = r.y[k], r.sd[k]
        run.dof[k] = np.isfinite(r.y[k]).sum(axis=2).astype(np.float64)
    return run
