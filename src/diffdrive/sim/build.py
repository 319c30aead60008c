"""Setup of a run: the scenario turned into the loop's parameters, reference and arena.

Everything the compiled loop (:mod:`diffdrive.sim.loop`) needs is built here once, from the
scenario itself: the plant, the laws, every sensor with its noise, fault table and gate, and the
filters' Q, R and sigma-point weights.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from diffdrive.control.kernels import LAWS, USER, ControlParams
from diffdrive.estimation.loop import ARC_WHEEL_RATES, EULER_VELOCITY
from diffdrive.estimation.sigma_points import MerweScaledSigmaPoints
from diffdrive.models import RobotParams, get_preset, input_matrix
from diffdrive.models.kernels import PlantParams
from diffdrive.references import (
    Circle,
    FigureEight,
    StraightLine,
    Waypoints,
    WheelRateProgramme,
)
from diffdrive.scenario.schema import Scenario
from diffdrive.sensors.kernels import (
    HEADING,
    LANDMARK_SLOTS,
    LANDMARKS,
    MIN_STD,
    POSE,
    RANGES,
    SENSOR_KINDS,
    LandmarkParams,
    RangeParams,
    SensorParams,
)
from diffdrive.sensors.walls import WallMap
from diffdrive.sim.loop import (
    NO_PF,
    QV_FLOOR,
    SOFT_GATE,
    Constants,
    EstimationParams,
    LoopParams,
    PFParams,
    ReplayParams,
)

Array = NDArray[np.float64]
# normals per step: the plant's, then (with estimation) every sensor's
PLANT_NOISE_DIM = 6
# a reading's components (a landmark reading: range and bearing)
SENSOR_DIMS = {"encoders": 2, "wheel_rates": 2, "gyro": 1, "pose": 3, "heading": 1,
               "landmarks": 2}


def robot_params(s: Scenario) -> RobotParams:
    """The preset with the scenario's overrides applied."""
    p = get_preset(s.robot.preset)
    changes = {k: getattr(s.robot, k) for k in ("m", "I", "l", "r", "wheel_rate_max", "tau_max")
               if getattr(s.robot, k) is not None}
    return p.with_(**changes)


def robot_vector(p: RobotParams) -> np.ndarray:
    """(m, I, l, r, τ_max), what a user's torque law and components are given."""
    return np.array([p.m, p.I, p.l, p.r, p.tau_max], dtype=np.float64)


def build_reference(s: Scenario, seeds: list[int] | None = None) -> Any:
    """The reference trajectory the scenario names: t (T,) → the seven (T,) signals."""
    r = s.reference
    if r.kind == "custom":
        from diffdrive.components import Component, Context, resolve
        comp: Component = resolve(r.function, "reference")
        seeds = [s.seed] if seeds is None else seeds
        return comp.target(Context(s, len(seeds), dict(r.params),
                                   robot_vector(robot_params(s)), float(s.dt), list(seeds)))
    if r.kind == "line":
        return StraightLine(r.start, r.heading, r.speed)
    if r.kind == "circle":
        return Circle(r.center, r.radius, r.speed, r.phase, r.clockwise)
    if r.kind == "figure8":
        return FigureEight(r.center, r.a, r.b, r.period)
    if r.kind == "wheel_rates":
        p = robot_params(s)
        return WheelRateProgramme(r.times, r.left, r.right, s.robot.initial_pose, p, s.dt)
    return Waypoints(r.points, r.speed)


def build_arena(s: Scenario) -> WallMap | None:
    """The wall map, or None when the scenario has no arena."""
    if s.arena is None:
        return None
    a = s.arena
    if a.kind == "polygon":
        assert a.vertices is not None
        return WallMap.polygon(a.vertices)
    return WallMap.rectangle(a.width, a.height, a.center)


def n_beams(s: Scenario) -> int:
    return len(s.sensors.ranges.mount_angles)


def noise_widths(s: Scenario) -> list[int]:
    """Normals per step of each sensor in the random row: its dimension, the beams' count,
    and for the landmark camera (only when it is on, so that the rows of scenarios without
    it are as they were) LANDMARK_SLOTS readings' worth."""
    lm = 2 * LANDMARK_SLOTS if s.sensors.landmarks.enabled else 0
    return [lm if k == "landmarks" else (n_beams(s) if k == "ranges" else SENSOR_DIMS[k])
            for k in SENSOR_KINDS]


def noise_dim(s: Scenario) -> int:
    """Normals per member and step (docs/step.md, Random numbers): the plant's, every
    sensor's, and with velocity inputs the odometry's two, last."""
    if not s.estimation.enabled:
        return PLANT_NOISE_DIM
    return PLANT_NOISE_DIM + sum(noise_widths(s)) + (2 if s.robot.inputs == "velocity" else 0)


def fault_dim(d: int) -> int:
    """Fault normals of a sensor of d noise columns: 4 uniforms, d spike, 3 Student-t (none for
    a sensor without columns)."""
    return 4 + d + 3 if d else 0


def sensor_dims(s: Scenario) -> list[int]:
    """Each sensor's reading dimension (the gate's degrees of freedom)."""
    return [SENSOR_DIMS.get(k, 0) or n_beams(s) for k in SENSOR_KINDS]


def any_faults(s: Scenario) -> bool:
    """Some sensor's faults are switched on (the fault stream is then drawn)."""
    return s.estimation.enabled and any(
        _faulty(getattr(s.sensors, k).faults) for k in SENSOR_KINDS)


def _faulty(f: Any) -> bool:
    return bool(f.dropout_prob > 0 or f.burst_prob > 0 or f.outlier_prob > 0)


def _period(rate: float | None, dt: float) -> int:
    return 1 if rate is None else int(round(1.0 / (rate * dt)))


def _sensors(s: Scenario) -> tuple[SensorParams, SensorParams, SensorParams, SensorParams,
                                   SensorParams, SensorParams, SensorParams]:
    e = s.estimation
    sens = s.sensors
    out = []
    col = PLANT_NOISE_DIM
    fcol = 0
    for name, dim, width in zip(SENSOR_KINDS, sensor_dims(s), noise_widths(s), strict=True):
        c = getattr(sens, name)
        if name == "encoders":
            sig = [c.sigma_v, c.sigma_omega]
        elif name == "wheel_rates":
            sig = [c.sigma, c.sigma]
        elif name == "pose":
            sig = [c.sigma_xy, c.sigma_xy, c.sigma_theta]
        elif name == "ranges":
            sig = [0.0] * dim  # σ(ρ) comes from RangeParams
        elif name == "landmarks":
            sig = [c.sigma_range, c.sigma_bearing]
        else:
            sig = [c.sigma]
        sigma = np.asarray(sig + [0.0, 0.0], float)[:3]
        R_sigma = np.maximum(sigma, MIN_STD)
        if not c.simulate_noise:
            sigma = np.zeros_like(sigma)
        f = c.faults
        gate = (SOFT_GATE if e.soft_gate else math.inf if e.gate_prob is None
                else float(chi2.ppf(e.gate_prob, dim)))
        out.append(SensorParams(
            enabled=bool(e.enabled and c.enabled), period=_period(c.rate_hz, s.dt), dim=dim,
            sigma0=float(sigma[0]), sigma1=float(sigma[1]), sigma2=float(sigma[2]),
            R0=float(R_sigma[0]), R1=float(R_sigma[1]), R2=float(R_sigma[2]),
            bias=float(c.range_bias if name == "landmarks" else getattr(c, "bias", 0.0)),
            noise_col=col,
            fault_col=fcol, faults_on=_faulty(f), dropout_prob=float(f.dropout_prob),
            burst_prob=float(f.burst_prob), burst_leave=1.0 / float(f.burst_mean_steps),
            outlier_prob=float(f.outlier_prob), outlier_size=float(f.outlier_size),
            student_t=f.outlier_kind == "student_t", position_only=name == "pose", gate=gate))
        col += width
        fcol += fault_dim(width)
    return tuple(out)  # type: ignore[return-value]


def fault_row_dim(s: Scenario) -> int:
    return sum(fault_dim(d) for d in noise_widths(s))


def _weights(n: int, e: Any) -> tuple[float, np.ndarray, np.ndarray]:
    pts = MerweScaledSigmaPoints(n, e.alpha, e.beta, e.kappa)
    return float(pts.scale), np.asarray(pts.Wm, float), np.asarray(pts.Wc, float)


def loop_params(s: Scenario, p: RobotParams, envelope: bool, decimate: int,
                stream: int) -> tuple[LoopParams, Constants]:
    """The loop's constants, all from the scenario: its numbers and its arrays."""
    rb = s.robot
    # velocity inputs run the dynamic mode's pose filter (Euler unicycle on V̂ with covariance
    # P_V), V̂ and P_V the odometry's (v, ω) and their noise (loop._velocity_input): logged, or
    # in simulation the plant's (kinematic) velocity read with that noise
    velocity = rb.inputs == "velocity"
    plant_kinematic = rb.mode == "kinematic"
    kinematic = plant_kinematic and not velocity  # the pose filter moves on the wheel rates
    integrator = rb.integrator
    if integrator == "auto":
        integrator = "exact" if plant_kinematic else "rk4"
    plant = PlantParams(
        m=float(p.m), I=float(p.I), l=float(p.l), r=float(p.r),
        wheel_rate_max=float(p.wheel_rate_max), tau_max=float(p.tau_max),
        kinematic=plant_kinematic, exact=integrator == "exact",
        torque_std=float(rb.torque_noise_std), slip_std=float(rb.slip_std),
        motor_std=float(rb.wheel_rate_noise_std),
        slip_on=bool(rb.slip_std > 0.0 or rb.faults.slip))
    c = s.controller
    control = ControlParams(
        law=LAWS.get(c.kinematic, USER), C1=float(c.C1), C2=float(c.C2), C3=float(c.C3),
        A=float(c.A), B=float(c.B), D=float(c.D), C4=float(c.C4), C5=float(c.C5),
        v_max=math.inf if c.v_max is None else float(c.v_max),
        omega_max=math.inf if c.omega_max is None else float(c.omega_max),
        torque=not plant_kinematic, user_torque=False)
    e = s.estimation
    sens = _sensors(s)
    Bv, Q_V = velocity_kf(s, p)
    sm = max(rb.wheel_rate_noise_std if e.wheel_rate_noise_std is None
             else e.wheel_rate_noise_std, MIN_STD)
    ss = max(rb.slip_std if e.slip_std is None else e.slip_std, MIN_STD)
    Q_w = np.diag([sm ** 2, sm ** 2, ss ** 2, ss ** 2])
    augmented = (e.ukf_noise or ("augmented" if rb.mode == "kinematic" else "additive")
                 ) == "augmented"
    nw = (4 if kinematic else 2) if (augmented and e.pose_filter == "ukf") else 0
    c3, Wm3, Wc3 = _weights(3, e)
    cA, WmA, WcA = _weights(3 + nw, e) if nw else (c3, Wm3, Wc3)
    primary = -1
    for kind in (POSE, RANGES, LANDMARKS, HEADING):
        if sens[kind].enabled:
            primary = kind
            break
    W = np.zeros((4, 15))
    W[0, :7], W[1, :7] = Wm3, Wc3
    W[2, :WmA.size], W[3, :WcA.size] = WmA, WcA
    qp = np.asarray(e.process_pose_std, float) ** 2
    vn = rb.velocity_noise
    est = EstimationParams(
        on=bool(e.enabled), ekf=e.pose_filter == "ekf", nw=nw,
        model=ARC_WHEEL_RATES if kinematic else EULER_VELOCITY,
        midpoint=e.velocity_input == "midpoint" and not velocity, qv00=float(Q_V[0, 0]),
        qv01=float(0.5 * (Q_V[0, 1] + Q_V[1, 0])), qv11=float(Q_V[1, 1]),
        bv00=float(Bv[0, 0]), bv01=float(Bv[0, 1]), bv10=float(Bv[1, 0]),
        bv11=float(Bv[1, 1]), qp0=float(qp[0]), qp1=float(qp[1]), qp2=float(qp[2]),
        qw0=float(Q_w[0, 0]), qw1=float(Q_w[1, 1]), qw2=float(Q_w[2, 2]),
        qw3=float(Q_w[3, 3]), c3=c3, cA=cA, primary=primary, wheel_input=kinematic,
        odometry=velocity, odo_col=PLANT_NOISE_DIM + sum(noise_widths(s)),
        odo_density=vn.form == "continuous",
        sigma_v=max(float(vn.sigma_v), MIN_STD), sigma_omega=max(float(vn.sigma_omega), MIN_STD),
        a1=float(vn.alpha1), a2=float(vn.alpha2), a3=float(vn.alpha3), a4=float(vn.alpha4),
        out_logp=-math.inf if e.outlier_prob is None else math.log(e.outlier_prob),
        out_k2=float(e.outlier_scale) ** 2, rec_after=int(e.recovery_after),
        rec_inflate=float(e.recovery_inflate))
    rs = s.sensors.ranges
    arena = build_arena(s)
    if arena is None:
        starts = ends = normals = np.zeros((1, 2))
        lengths = np.ones(1)
        tol, cx, cy = 0.0, 0.0, 0.0
    else:
        starts, ends, normals = (np.ascontiguousarray(a, dtype=float)
                                 for a in (arena.starts, arena.ends, arena.normals))
        lengths = np.ascontiguousarray(np.hypot(*(arena.ends - arena.starts).T))
        tol = 1e-12 * arena.scale
        cx, cy = (float(v) for v in arena.vertices.mean(axis=0))
    rng = RangeParams(
        sigma_abs=float(rs.sigma_abs) if rs.simulate_noise else 0.0,
        sigma_rel=float(rs.sigma_rel) if rs.simulate_noise else 0.0,
        R_abs=max(float(rs.sigma_abs), MIN_STD), R_rel=float(rs.sigma_rel),
        max_range=float(rs.max_range), tol=float(tol), cx=cx, cy=cy)
    lc = s.sensors.landmarks
    lm = LandmarkParams(range_scale=float(lc.range_scale),
                        bearing_offset=float(lc.bearing_offset), mount_x=float(lc.mount[0]),
                        mount_y=float(lc.mount[1]), max_range=float(lc.max_range),
                        half_fov=0.5 * float(lc.fov),
                        sigma_rel=float(lc.sigma_range_rel) if lc.simulate_noise else 0.0,
                        R_rel=float(lc.sigma_range_rel))
    lp = LoopParams(dt=float(s.dt), steps=int(s.steps), plant=plant, control=control,
                    est=est, sensors=sens, rng=rng, lm=lm, walls=arena is not None,
                    envelope=bool(envelope), faults=any_faults(s), decimate=int(decimate),
                    stream=int(stream), replay=False)
    beams = np.asarray(rs.mount_angles, float)
    marks, mark_ids = landmark_map(s)
    cs = Constants(W=W, beams=beams, starts=starts.copy(), ends=ends.copy(), lengths=lengths,
                   normals=normals.copy(), cb=np.cos(beams), sb=np.sin(beams), marks=marks,
                   mark_ids=mark_ids)
    return lp, cs


def landmark_map(s: Scenario) -> tuple[Array, Array]:
    """The landmark map as the loop looks it up: positions by id (K, 2), NaN where the map
    has no such id (K = largest id + 1), and the ids (L,) in map order."""
    rows = s.sensors.landmarks.map
    if not rows:
        return np.full((1, 2), np.nan), np.zeros(0)
    ids = np.array([int(r[0]) for r in rows])
    marks = np.full((int(ids.max()) + 1, 2), np.nan)
    for r in rows:
        marks[int(r[0])] = r[1], r[2]
    return marks, ids.astype(np.float64)


def torque_noise(s: Scenario, p: RobotParams) -> tuple[Array, float]:
    """The velocity KF's input matrix M⁻¹B̄ (2, 2) and the torque σ it assumes: the
    estimation's own where given, else the robot's, floored at MIN_STD."""
    rb, e = s.robot, s.estimation
    tq = max(rb.torque_noise_std if e.torque_noise_std is None else e.torque_noise_std, MIN_STD)
    return input_matrix(p), float(tq)


def velocity_kf(s: Scenario, p: RobotParams | None = None) -> tuple[Array, Array]:
    """The velocity KF's model (docs/step.md, step 10): V̂ ← V̂ + Bv τ, P_V ← P_V + Q_V with
    Bv = dt M⁻¹B̄ (2, 2) on (τ_R, τ_L) and Q_V = dt² M⁻¹B̄ diag(σ_τ², σ_τ²) (M⁻¹B̄)ᵀ + 1e-9 I."""
    MB, tq = torque_noise(s, robot_params(s) if p is None else p)
    Q_V = (s.dt ** 2) * MB @ np.diag([tq ** 2, tq ** 2]) @ MB.T + QV_FLOOR * np.eye(2)
    return s.dt * MB, Q_V


def replay_params(s: Scenario) -> ReplayParams:
    """The replay's own numbers (:class:`~diffdrive.sim.loop.ReplayParams`): the dt-free
    factors of Q_V and of the KF's input matrix (as :func:`loop_params` writes them for the
    model's dt)."""
    MB, tq = torque_noise(s, robot_params(s))
    S = MB @ np.diag([tq ** 2, tq ** 2]) @ MB.T
    return ReplayParams(
        sq00=float(S[0, 0]), sq01=float(0.5 * (S[0, 1] + S[1, 0])), sq11=float(S[1, 1]),
        mb00=float(MB[0, 0]), mb01=float(MB[0, 1]), mb10=float(MB[1, 0]), mb11=float(MB[1, 1]))


# estimation.params of pose_filter = "pf" and their defaults
PF_OPTIONS: dict[str, float] = {"ess_threshold": 0.5, "regularise": 0.0, "tempering": 1.0,
                                "proposal": 1.0}


def pf_params(s: Scenario) -> PFParams:
    """The particle filter's settings (``estimation.pose_filter = "pf"``): systematic
    resampling at ESS < ``ess_threshold`` · M, the regularised jitter (``regularise`` 0/1),
    progressive correction (``tempering`` 0/1, on by default: a first reading much narrower
    than the initial spread would otherwise collapse the weights), and the heading reading's
    proposal (``proposal`` 1, the default, or 0 for the bootstrap) where it applies: kinematic
    mode, the heading sensor on, no additive pose noise; augmented MCL at the rates of
    ``[estimation.pf]`` (off when they are 0)."""
    from diffdrive.estimation.particle import regularisation_bandwidth

    e = s.estimation
    if not (e.enabled and e.pose_filter == "pf"):
        return NO_PF
    opts = {**PF_OPTIONS, **{k: float(v) for k, v in dict(e.params).items()
                             if k in PF_OPTIONS}}
    h = regularisation_bandwidth(int(e.particles), 3)
    pose_noise = bool(np.any(np.asarray(e.process_pose_std, float) > 0))
    proposal = bool(opts["proposal"]) and s.robot.mode == "kinematic" and \
        s.sensors.heading.enabled and not pose_noise
    return PFParams(on=True, proposal=proposal, tempering=bool(opts["tempering"]),
                    max_stages=16, scheme=0, pose_noise=pose_noise,
                    ess_threshold=float(opts["ess_threshold"]),
                    reg_h=h if opts["regularise"] else 0.0, stage_h=h, collapse_ess=1.5,
                    temper_below=0.05, augmented=e.pf.augmented,
                    alpha_slow=float(e.pf.alpha_slow), alpha_fast=float(e.pf.alpha_fast))


def plant_faults(s: Scenario, a: int, b: int) -> np.ndarray:
    """(b − a, 4) per step k: left / right stuck (0 or 1) and the slip episodes' left / right
    ground-speed factors at t = k dt."""
    faults = s.robot.faults
    out = np.zeros((b - a, 4))
    out[:, 2:] = 1.0
    if not faults.stuck and not faults.slip:
        return out
    t = np.arange(a, b) * s.dt
    for st in faults.stuck:
        on = (st.t_start <= t) & (t < st.t_end)
        out[on, 0 if st.wheel == "left" else 1] = 1.0
    for ep in faults.slip:
        on = (ep.t_start <= t) & (t < ep.t_end)
        if ep.wheel in ("left", "both"):
            out[on, 2] *= 1.0 - ep.fraction
        if ep.wheel in ("right", "both"):
            out[on, 3] *= 1.0 - ep.fraction
    return out


def kidnaps(s: Scenario) -> dict[int, tuple[float, float, float]]:
    """``robot.faults.kidnap`` by step: each at the first k with t_k = k dt ≥ t (the loop's own
    product), its jump (dx, dy, dθ); two on one step add up."""
    out: dict[int, tuple[float, float, float]] = {}
    for kn in s.robot.faults.kidnap:
        k = max(0, math.ceil(kn.t / s.dt))
        while k > 0 and (k - 1) * s.dt >= kn.t:
            k -= 1
        while k * s.dt < kn.t:
            k += 1
        dx, dy, dth = out.get(k, (0.0, 0.0, 0.0))
        out[k] = (dx + kn.dx, dy + kn.dy, dth + kn.dtheta)
    return out
