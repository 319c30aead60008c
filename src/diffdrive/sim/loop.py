"""The closed loop, compiled: the one implementation of a step (docs/step.md).

``run_chunk`` advances a range of members over a chunk of steps. Members are independent, so
the engine runs disjoint ranges on threads (the kernel releases the GIL); a member's arithmetic
is the same on any thread and in any batch, so results do not depend on N or on the thread
count.

Every equation is a layer's kernel: the plant (:mod:`diffdrive.models.kernels`), the laws
(:mod:`diffdrive.control.kernels`), the sensors, their faults and the ray cast
(:mod:`diffdrive.sensors.kernels`), the filters (:mod:`diffdrive.estimation.loop`). This module
only composes them and accumulates the metrics. Setup is :mod:`diffdrive.sim.build`, the Python
side :mod:`diffdrive.sim.engine`.
"""

from __future__ import annotations

import math
import typing
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from diffdrive._jit import allocating_kernel, inline_kernel, kernel, kernel_nogil, stage_kernel
from diffdrive.angles import wrap
from diffdrive.control.kernels import (
    BIOINSPIRED,
    ControlParams,
    dynamic_command,
    kinematic_command,
    lyapunov_v1,
    lyapunov_v2,
    saturate_command,
    shunting_step,
    tracking_error,
)
from diffdrive.estimation.adaptive import sage_husa_step, scale_sample
from diffdrive.estimation.detect import (
    LEFT_SLIP,
    LEFT_STUCK,
    NO_FAULT,
    RIGHT_SLIP,
    RIGHT_STUCK,
    SENSOR_BIAS,
    SLIP,
    cusum_step,
    free_wheel,
    lag_covariance,
    slip_input,
    slipping_wheel,
    stuck_shift,
    wheel_fault,
)
from diffdrive.estimation.loop import (
    cholesky,
    collapse_update,
    contaminated_loglik,
    correct_joseph,
    correct_unscented,
    ekf_predict,
    gain,
    inlier_probability,
    inverse_from_cholesky,
    keep_prior,
    linear_innovation,
    merwe_points,
    motion,
    nees,
    points_mean,
    repair,
    residuals,
    ukf_innovation,
    ukf_predict,
)
from diffdrive.estimation.particle import (
    ALL_ZERO,
    PURPOSE_INJECT,
    PURPOSE_MOTION,
    PURPOSE_POSE_NOISE,
    PURPOSE_RESAMPLE,
    USED,
    _resample_one,
    _reweight,
    heading_proposal_one,
    member_key,
    pose_motion_one,
    stream_key,
    stream_normals,
    stream_uniform,
    stream_uniforms,
    tempering_lambda,
)
from diffdrive.models.kernels import (
    PlantParams,
    arc_jacobians,
    clip,
    plant_step,
    wheels_to_body,
)
from diffdrive.sensors.kernels import (
    ARENA_ATOL,
    GYRO,
    HEADING,
    LANDMARK_SLOTS,
    LANDMARKS,
    N_SENSORS,
    POSE,
    RANGES,
    READING_WIDTH,
    WHEEL_RATES,
    LandmarkParams,
    RangeParams,
    SensorParams,
    apply_faults,
    assumed_sigma,
    contains,
    expected,
    expected_jacobian,
    is_angle,
    measure,
    reading,
    reading_sigma,
    reads_state,
    usable,
    velocity_jacobian,
)

Array = NDArray[np.float64]

# A state or estimate past these magnitudes counts as divergence.
DIVERGENCE_POSITION_M = 1e6
DIVERGENCE_VELOCITY = 1e6
# A member has settled once its position error stays below this.
SETTLING_TOLERANCE_M = 0.05
# status and stop-reason codes
OK, DIVERGED, LEFT_ARENA = 0, 1, 2
STATUSES = ("ok", "diverged", "left_arena")
REASONS = ("", "state not finite or unbounded", "robot outside the arena",
           "estimate not finite or unbounded")
# Trajectory rows: 20 base channels, then 14 of the estimators.
N_BASE, N_EST = 20, 14


class EstimationParams(NamedTuple):
    """The loop's filters: what runs, and the constants built from the scenario (scalars; the
    sigma-point weights travel as an array beside it)."""

    on: bool
    ekf: bool
    nw: int  # augmented process noise dimension (0: additive)
    model: int  # EULER_VELOCITY (dynamic) or ARC_WHEEL_RATES (kinematic)
    midpoint: bool
    qv00: float  # the velocity KF's process noise Q_V
    qv01: float
    qv11: float
    bv00: float  # dt M⁻¹B̄
    bv01: float
    bv10: float
    bv11: float
    qp0: float  # diag of the additive pose process noise Q_p
    qp1: float
    qp2: float
    qw0: float  # diag of the wheel-rate noise (m_L, m_R, s_L, s_R) (kinematic)
    qw1: float
    qw2: float
    qw3: float
    c3: float  # n + λ of the 3-state points
    cA: float  # of the augmented points
    primary: int  # the sensor whose NIS is reported (−1: none)
    wheel_input: bool  # the pose filter moves on the commanded wheel rates (kinematic mode)
    odometry: bool  # velocity inputs: the pose filter moves on the odometry's (v, ω)
    odo_col: int  # velocity inputs in simulation: the odometry's normals in the random row
    odo_density: bool  # the odometry's σ's are white-noise densities (per √s): var ∝ 1/Δt
    sigma_v: float  # velocity inputs: var(v) = σ_v² + α₁v² + α₂ω²,
    sigma_omega: float  # var(ω) = σ_ω² + α₃v² + α₄ω² (Thrun et al. 2005, §5.4)
    a1: float
    a2: float
    a3: float
    a4: float
    out_logp: float  # log ε of the likelihood's outliers (−inf: a gated reading adds nothing)
    out_k2: float  # κ²: the outliers' covariance is κ² S
    rec_after: int  # a gate lock-out: this many readings rejected in a row (0: no recovery)
    rec_inflate: float  # … multiply the pose's P by this (recover_pose)


class PFParams(NamedTuple):
    """The particle filter's settings (``estimation.pose_filter = "pf"``), shared by a batch."""

    on: bool
    proposal: bool  # the heading reading's proposal (kinematic, no additive pose noise)
    tempering: bool  # progressive correction of the readings
    max_stages: int
    scheme: int  # resampling: systematic, stratified, residual (particle.SCHEMES)
    pose_noise: bool  # process_pose_std > 0: an additive pose noise per step
    ess_threshold: float  # resample when ESS < ess_threshold · M
    reg_h: float  # the jitter after an ordinary resampling (0: none)
    stage_h: float  # the jitter after a tempering stage's resampling
    collapse_ess: float
    temper_below: float
    augmented: bool  # augmented MCL (estimation.pf): random particles when w_fast < w_slow
    alpha_slow: float  # its exponential averages' rates
    alpha_fast: float


NO_PF = PFParams(False, False, False, 1, 0, False, 0.5, 0.0, 0.0, 1.5, 0.05, False, 0.0, 0.0)


class LoopParams(NamedTuple):
    """Everything constant over a run that is a number (copied for free by the loop)."""

    dt: float
    steps: int
    plant: PlantParams
    control: ControlParams
    est: EstimationParams
    sensors: tuple[SensorParams, SensorParams, SensorParams, SensorParams, SensorParams,
                   SensorParams, SensorParams]
    rng: RangeParams
    lm: LandmarkParams
    walls: bool  # an arena: leaving it stops the member
    envelope: bool
    faults: bool  # some sensor has faults: the fault rows are real
    decimate: int
    stream: int  # the member streamed to CSV, −1 for none
    replay: bool  # the estimation stages on a log's readings: the log-likelihood is summed


class Constants(NamedTuple):
    """The arrays that are constant over a run."""

    W: Array  # (4, ≥ 15): W_m, W_c of the 3-state points, then of the augmented ones
    beams: Array  # (B,) the range finders' mount angles
    starts: Array  # (K, 2) wall segments, counter-clockwise
    ends: Array  # (K, 2)
    lengths: Array  # (K,)
    normals: Array  # (K, 2) outward unit normals
    cb: Array  # (B,) cos and sin of the beams' mount angles
    sb: Array
    marks: Array  # (K, 2) the landmarks' positions by id (NaN: no landmark of that id)
    mark_ids: Array  # (L,) the map's ids, in map order


# ---------------------------------------------------------------------------------------------
# Parameters per member. The loop's parameters are numbers (copied for free); what may differ
# between the members of one batch is every float of LoopParams but dt, in field order: the
# plant's, the laws', the filters', each sensor's, the range finders'. A batch carries them as
# rows MP (N, MEMBER_WIDTH), or one row for all; each member's LoopParams is rebuilt from its
# row once per chunk, so a member runs the same arithmetic as a batch of its own values alone.
# The integers and booleans (which stage runs, rates, dimensions) are the batch's own.

_MEMBER_PARTS = (PlantParams, ControlParams, EstimationParams, *(SensorParams,) * N_SENSORS,
                 RangeParams, LandmarkParams)


_FLOATS = {c: tuple(k for k, v in typing.get_type_hints(c).items() if v is float)
           for c in set(_MEMBER_PARTS)}


def _float_fields(cls: type) -> tuple[str, ...]:
    return _FLOATS[cls]


MEMBER_WIDTH = sum(len(_float_fields(c)) for c in _MEMBER_PARTS)
# where each part's numbers start in a member's row
_SENSOR_WIDTH = len(_float_fields(SensorParams))
_SENSORS_AT = sum(len(_float_fields(c)) for c in _MEMBER_PARTS[:3])
_RANGES_AT = _SENSORS_AT + N_SENSORS * _SENSOR_WIDTH
_LANDMARKS_AT = _RANGES_AT + len(_float_fields(RangeParams))


def _parts(lp: LoopParams) -> list[tuple]:
    return [lp.plant, lp.control, lp.est, *lp.sensors, lp.rng, lp.lm]


def member_row(lp: LoopParams) -> Array:
    """The (MEMBER_WIDTH,) numbers of ``lp`` that may differ per member, in the loop's order."""
    out = [float(getattr(part, k)) for part in _parts(lp) for k in _float_fields(type(part))]
    return np.array(out, dtype=np.float64)


def member_names() -> list[str]:
    """Names of the row's columns, ``plant.m`` … ``sensors[5].gate`` … ``lm.half_fov``."""
    heads = (["plant", "control", "est"] + [f"sensors[{j}]" for j in range(N_SENSORS)]
             + ["rng", "lm"])
    return [f"{h}.{k}" for h, c in zip(heads, _MEMBER_PARTS, strict=True)
            for k in _float_fields(c)]


def member_structure(lp: LoopParams) -> tuple:
    """``lp`` without the per-member numbers: what every member of a batch shares."""
    def blank(part: typing.Any) -> tuple:
        fl = set(_float_fields(type(part)))
        return tuple(None if k in fl else v for k, v in zip(part._fields, part, strict=True))
    return (lp.dt, lp.steps, *(blank(p) for p in _parts(lp)), lp.walls, lp.envelope,
            lp.faults, lp.decimate, lp.stream, lp.replay)


@kernel
def _plant_of(pl: PlantParams, row: Array, o: int) -> PlantParams:
    return PlantParams(row[o + 0], row[o + 1], row[o + 2], row[o + 3], row[o + 4],
                       row[o + 5], pl.kinematic, pl.exact, row[o + 6], row[o + 7], row[o + 8],
                       pl.slip_on)


@kernel
def _control_of(c: ControlParams, row: Array, o: int) -> ControlParams:
    return ControlParams(c.law, row[o + 0], row[o + 1], row[o + 2], row[o + 3], row[o + 4],
                         row[o + 5], row[o + 6], row[o + 7], row[o + 8], row[o + 9], c.torque,
                         c.user_torque)


@kernel
def _est_of(e: EstimationParams, row: Array, o: int) -> EstimationParams:
    return EstimationParams(e.on, e.ekf, e.nw, e.model, e.midpoint, row[o + 0], row[o + 1],
                            row[o + 2], row[o + 3], row[o + 4], row[o + 5], row[o + 6],
                            row[o + 7], row[o + 8], row[o + 9], row[o + 10], row[o + 11],
                            row[o + 12], row[o + 13], row[o + 14], row[o + 15], e.primary,
                            e.wheel_input, e.odometry, e.odo_col, e.odo_density, row[o + 16],
                            row[o + 17], row[o + 18], row[o + 19], row[o + 20], row[o + 21],
                            row[o + 22], row[o + 23], e.rec_after, row[o + 24])


@kernel
def _sensor_of(sp: SensorParams, row: Array, o: int) -> SensorParams:
    return SensorParams(sp.enabled, sp.period, sp.dim, row[o + 0], row[o + 1], row[o + 2],
                        row[o + 3], row[o + 4], row[o + 5], row[o + 6], sp.noise_col,
                        sp.fault_col, sp.faults_on, row[o + 7], row[o + 8], row[o + 9],
                        row[o + 10], row[o + 11], sp.student_t, sp.position_only, row[o + 12])


@kernel
def member_params(lp: LoopParams, MP: Array, i: int) -> LoopParams:
    """Member i's parameters: ``lp`` with the numbers of row i of MP (N, MEMBER_WIDTH), or of
    its only row when MP has one."""
    row = MP[i if MP.shape[0] > 1 else 0]
    ss = lp.sensors
    o = _SENSORS_AT
    w = _SENSOR_WIDTH
    sensors = (_sensor_of(ss[0], row, o), _sensor_of(ss[1], row, o + w),
               _sensor_of(ss[2], row, o + 2 * w), _sensor_of(ss[3], row, o + 3 * w),
               _sensor_of(ss[4], row, o + 4 * w), _sensor_of(ss[5], row, o + 5 * w),
               _sensor_of(ss[6], row, o + 6 * w))
    g = _RANGES_AT
    rng = RangeParams(row[g], row[g + 1], row[g + 2], row[g + 3], row[g + 4], row[g + 5],
                      row[g + 6], row[g + 7])
    g = _LANDMARKS_AT
    lm = LandmarkParams(row[g], row[g + 1], row[g + 2], row[g + 3], row[g + 4], row[g + 5],
                        row[g + 6], row[g + 7])
    return LoopParams(lp.dt, lp.steps, _plant_of(lp.plant, row, 0),
                      _control_of(lp.control, row, 9), _est_of(lp.est, row, 19), sensors, rng,
                      lm, lp.walls, lp.envelope, lp.faults, lp.decimate, lp.stream, lp.replay)


# ---------------------------------------------------------------------------------------------
# The replay's own numbers. A version-2 log gives each row its own interval Δt, so the replay
# rebuilds, per row, the numbers of LoopParams that depend on dt: the velocity KF's Q_V and input
# matrix (sim/build.py), the per-step pose noise Q_p, and lp.dt itself (the motion kernel, its
# Jacobian, the Q of _process_noise). It keeps their dt-free factors here, one row per member
# (a fit's candidates may differ in σ_τ or the robot's constants), and the velocity-input noise
# (robot.inputs = "velocity": the logged (v, ω) drive the pose filter). The simulation loop never
# sees these: run_chunk is unchanged.

#: the velocity KF's floor on Q_V, 1e-9 I (sim/build.py)
QV_FLOOR = 1e-9


class ReplayParams(NamedTuple):
    """Per member: the dt-free factors of the dt-dependent numbers (the velocity inputs'
    noise is the filter's, EstimationParams; docs/logs.md, "Velocity inputs")."""

    sq00: float  # S = M⁻¹B̄ diag(σ_τ², σ_τ²) (M⁻¹B̄)ᵀ: Q_V(Δt) = Δt² S + 1e-9 I
    sq01: float
    sq11: float
    mb00: float  # M⁻¹B̄: the KF's input matrix is Δt M⁻¹B̄
    mb01: float
    mb10: float
    mb11: float


REPLAY_WIDTH = len(_FLOATS.setdefault(ReplayParams, tuple(
    k for k, v in typing.get_type_hints(ReplayParams).items() if v is float)))


def replay_row(rp: ReplayParams) -> Array:
    """The (REPLAY_WIDTH,) numbers of ``rp`` that may differ per member."""
    return np.array([float(getattr(rp, k)) for k in _FLOATS[ReplayParams]], dtype=np.float64)


@kernel
def replay_params_of(rp: ReplayParams, RP: Array, i: int) -> ReplayParams:
    """Member i's replay numbers: row i of RP (N or 1, REPLAY_WIDTH)."""
    r = RP[i if RP.shape[0] > 1 else 0]
    return ReplayParams(r[0], r[1], r[2], r[3], r[4], r[5], r[6])


@inline_kernel
def at_dt(lp: LoopParams, rp: ReplayParams, dt: float) -> LoopParams:
    """``lp`` for an interval of ``dt`` seconds: ``lp`` itself when dt is its own (so a log of
    the model's step replays bit for bit as before); else with Q_V = dt² S + 1e-9 I, the input
    matrix dt M⁻¹B̄ (as sim/build.py writes them for the model's dt), and Q_p scaled by
    dt / lp.dt (process_pose_std is a σ per model step: a random walk's variance grows with
    the time it runs)."""
    if dt == lp.dt:
        return lp
    e = lp.est
    d2 = dt * dt
    f = dt / lp.dt
    est = EstimationParams(e.on, e.ekf, e.nw, e.model, e.midpoint, d2 * rp.sq00 + QV_FLOOR,
                           d2 * rp.sq01, d2 * rp.sq11 + QV_FLOOR, dt * rp.mb00, dt * rp.mb01,
                           dt * rp.mb10, dt * rp.mb11, e.qp0 * f, e.qp1 * f, e.qp2 * f, e.qw0,
                           e.qw1, e.qw2, e.qw3, e.c3, e.cA, e.primary, e.wheel_input,
                           e.odometry, e.odo_col, e.odo_density, e.sigma_v, e.sigma_omega, e.a1,
                           e.a2, e.a3, e.a4, e.out_logp, e.out_k2, e.rec_after, e.rec_inflate)
    return LoopParams(dt, lp.steps, lp.plant, lp.control, est, lp.sensors, lp.rng, lp.lm,
                      lp.walls, lp.envelope, lp.faults, lp.decimate, lp.stream, lp.replay)


class LoopState(NamedTuple):
    """Everything that evolves, for N members."""

    pose: Array  # (N, 3) true pose
    V: Array  # (N, 2) true velocity (the wheels' rotation)
    Vg: Array  # (N, 2) ground velocity at the end of the last step (slip included)
    v_s: Array  # (N,) shunting neuron
    xh: Array  # (N, 3) pose estimate
    P: Array  # (N, 3, 3)
    Vh: Array  # (N, 2) velocity estimate
    PV: Array  # (N, 2, 2)
    burst: NDArray[np.bool_]  # (N, N_SENSORS) in a burst of lost samples, per sensor
    alive: NDArray[np.bool_]  # (N,)
    status: NDArray[np.int64]  # (N,) OK | DIVERGED | LEFT_ARENA
    reason: NDArray[np.int64]  # (N,) index into REASONS
    end: NDArray[np.int64]  # (N,) step at which the member stopped, −1 if it did not


class Accumulators(NamedTuple):
    """Online metrics per member, O(N) memory (docs/step.md, Metrics)."""

    n_recorded: NDArray[np.int64]
    sum_sq: Array
    peak: Array
    final: Array
    max_v: Array
    max_w: Array
    max_tau: Array
    v_s_min: Array
    v_s_max: Array
    V1_prev: Array
    V1_inc: Array
    last_unsettled: NDArray[np.int64]
    e_count: NDArray[np.int64]
    e_sum_sq: Array
    e_max: Array
    e_sum_th: Array
    e_sum_nees: Array
    nees_last: Array
    nis_sum: Array
    nis_count: NDArray[np.int64]
    repairs: NDArray[np.int64]
    dropouts: NDArray[np.int64]
    outliers: NDArray[np.int64]
    rejected: NDArray[np.int64]
    updates: NDArray[np.int64]  # readings offered to a filter (used or rejected)
    loglik: Array  # Σ −½(yᵀS⁻¹y + log det S + m log 2π) of the used readings (replay only)
    # (N, N_EVENTS) by the EV_* columns: the rarer counters in one array, because numba passes
    # each array of the tuple to every stage as its own struct (two more arrays cost the
    # like-for-like loop 3–7 % per core)
    events: NDArray[np.int64]

    @property
    def unknown(self) -> NDArray[np.int64]:
        """(N,) landmark readings of an id not in the map (skipped)."""
        return self.events[:, EV_UNKNOWN]

    @property
    def recoveries(self) -> NDArray[np.int64]:
        """(N,) covariance inflations after a gate's lock-out (:func:`recover_pose`)."""
        return self.events[:, EV_RECOVERIES]


#: Accumulators.events' columns: unknown landmark readings, recoveries, then per sensor kind
#: the readings its gate rejected in a row (EV_STREAK + kind)
EV_UNKNOWN, EV_RECOVERIES, EV_STREAK = 0, 1, 2
N_EVENTS = EV_STREAK + N_SENSORS


def new_accumulators(n: int) -> Accumulators:
    """Zeroed accumulators of n members."""
    f = np.zeros
    i = np.int64
    return Accumulators(
        n_recorded=f(n, i), sum_sq=f(n), peak=f(n), final=f(n), max_v=f(n), max_w=f(n),
        max_tau=f(n), v_s_min=f(n), v_s_max=f(n), V1_prev=np.full(n, np.nan),
        V1_inc=np.full(n, -np.inf), last_unsettled=np.full(n, -1, i), e_count=f(n, i),
        e_sum_sq=f(n), e_max=f(n), e_sum_th=f(n), e_sum_nees=f(n), nees_last=f(n),
        nis_sum=f(n), nis_count=f(n, i), repairs=f(n, i), dropouts=f(n, i), outliers=f(n, i),
        rejected=f(n, i), updates=f(n, i), loglik=f(n), events=f((n, N_EVENTS), i))


class Scratch(NamedTuple):
    """One member's scratch, allocated once per chunk; the helpers take its arrays as plain
    arguments (a view created per call costs more than the arithmetic)."""

    A: Array
    B: Array
    L: Array
    T: Array
    C: Array
    K: Array
    S: Array
    SI: Array
    H: Array
    R: Array
    X: Array
    Y: Array
    D: Array
    Z: Array
    DZ: Array
    DX: Array
    F: Array
    G: Array
    Q: Array
    QW: Array
    wv: Array
    z: Array
    zhat: Array
    y: Array
    e: Array
    J: Array
    row: Array
    idx: Array
    ang3: NDArray[np.bool_]
    angm: NDArray[np.bool_]
    ids: Array  # (LANDMARK_SLOTS,) the ids of a step's simulated landmark readings


SCRATCH_DIM = 16
GATED = 3  # a helper's return code: the gate rejected the measurement
SKIPPED = 2  # nothing to use


@allocating_kernel
def _mat() -> Array:
    return np.zeros((SCRATCH_DIM, SCRATCH_DIM))


@allocating_kernel
def _scratch() -> Scratch:
    n = SCRATCH_DIM
    return Scratch(_mat(), _mat(), _mat(), _mat(), _mat(), _mat(), _mat(), _mat(), _mat(),
                   _mat(), _mat(), _mat(), _mat(), _mat(), _mat(), _mat(), _mat(), _mat(),
                   _mat(), _mat(), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n),
                   np.zeros(3), np.zeros(3), np.zeros(N_BASE + N_EST), np.zeros(n),
                   np.array([False, False, True]), np.zeros(n, dtype=np.bool_),
                   np.zeros(LANDMARK_SLOTS))


def new_scratch() -> Scratch:
    """A member's scratch for the step-by-step stages, made once per batch."""
    return _scratch()


@inline_kernel
def _velocity_innovation(kind: int, pl: PlantParams, sp: SensorParams, m: int, x: Array,
                         P: Array, z: Array, y: Array, H: Array, R: Array, S: Array, SI: Array,
                         C: Array, L: Array, T: Array) -> tuple[int, float]:
    """A wheel sensor's or the gyro's innovation y = z − H V̂, its R and S = H P Hᵀ + R
    (H of sensors.kernels.velocity_jacobian). Returns (repair code of S, NIS)."""
    velocity_jacobian(kind, pl.l, pl.r, H)
    for a in range(m):
        y[a] = z[a] - (H[a, 0] * x[0] + H[a, 1] * x[1])
        for b in range(m):
            R[a, b] = assumed_sigma(sp, a) ** 2 if a == b else 0.0
    return linear_innovation(P, 2, H, m, R, y, S, SI, C, L, T)


@kernel
def _velocity_update(kind: int, pl: PlantParams, sp: SensorParams, m: int, x: Array, P: Array,
                     z: Array, y: Array, H: Array, R: Array, S: Array, SI: Array, C: Array,
                     K: Array, L: Array, T: Array, A: Array, B: Array) -> tuple[int, float]:
    """A KF update of V̂ from a wheel sensor's z (:func:`_velocity_innovation`).
    Returns (the repair code, or GATED; NIS); the soft gate (sp.gate = SOFT_GATE) gates
    nothing here (:func:`_soft_gate`). It takes the plant's numbers, not LoopParams: a
    call passes its arguments by value, and the loop's whole parameters cost more to pass than
    this update costs to run."""
    rc, nis = _velocity_innovation(kind, pl, sp, m, x, P, z, y, H, R, S, SI, C, L, T)
    if rc < 0:
        return -1, nis
    if nis > sp.gate >= 0.0:
        return GATED, nis
    gain(C, 2, SI, m, K)
    rc2 = correct_joseph(x, P, 2, K, H, R, m, y, -1, A, B, L)
    if rc2 < 0:
        return -1, nis
    return (1 if (rc > 0 or rc2 > 0) else 0), nis


#: SensorParams.gate of the soft gate (estimation.soft_gate): below any NIS, so that the hard
#: gate's test ``nis > gate >= 0`` passes every reading
SOFT_GATE = -1.0


@kernel
def _soft_gate(rc: int, nis: float, m: int, n: int, angle_index: int, x: Array, P: Array,
               log_eps: float, k2: float, G: Array, L: Array) -> int:
    """The soft gate (estimation.soft_gate; docs/logs.md, "Outliers in a fit"): the update
    just made of the n-state (x, P), return code rc, collapsed with the prior kept in G
    (estimation.loop.keep_prior) by its reading's inlier probability w under the contaminated
    normal (log ε, κ²; m components, NIS ``nis``): estimation.loop.inlier_probability,
    collapse_update. Where the hard gate takes a reading whole or not at all, this moves
    smoothly with the NIS, and so with the σ's a fit varies. Returns the update's code: −1
    failed, SKIPPED as it was, GATED where w < ½ (counted as rejected), else 0 or 1
    (repaired)."""
    if rc < 0 or rc == SKIPPED:
        return rc
    w = inlier_probability(nis, m, log_eps, k2)
    rc3 = collapse_update(x, P, n, G, w, angle_index, L)
    if rc3 < 0:
        return -1
    if w < 0.5:
        return GATED
    return 1 if (rc == 1 or rc3 > 0) else 0


@kernel
def _pose_update(kind: int, est: EstimationParams, rp: RangeParams, lm: LandmarkParams,
                 sp: SensorParams, m: int, x: Array, P: Array, Wm: Array, Wc: Array,
                 lx: float, ly: float, beams: Array, cb: Array, sb: Array, starts: Array,
                 ends: Array, lengths: Array, normals: Array,
                 w: Scratch) -> tuple[int, float, int]:
    """An update of (x̂, P) from a pose-level sensor's z (w.z, m values; (lx, ly) the
    landmark a landmark reading names), through the sensor's measurement model
    (sensors.kernels: expected, expected_jacobian, reading_sigma, is_angle, usable).

    Unusable components (saturated beams) are dropped: the mu used components are
    w.idx[:mu]. Returns (repair code, SKIPPED or GATED; NIS; mu), with the innovation and S
    left in w.y, w.S. The soft gate gates nothing here (:func:`_soft_gate`). (The parts of
    LoopParams and Constants it uses, not the tuples: see :func:`_velocity_update`.)
    """
    z, zhat, y, idx, angm, R = w.z, w.zhat, w.y, w.idx, w.angm, w.R
    # the used components, compacted into the first mu slots of z
    mu = 0
    for a in range(m):
        if not usable(kind, rp, z[a]):
            continue
        idx[mu] = a
        z[mu] = z[a]
        mu += 1
    if mu == 0:
        return SKIPPED, math.nan, 0
    for a in range(mu):
        angm[a] = is_angle(kind, int(idx[a]))
    if est.ekf:
        H = w.H
        expected_jacobian(kind, x[0], x[1], x[2], lx, ly, sp, rp, lm, beams, starts, ends,
                          lengths, normals, w.DZ, w.T, w.J)
        for a in range(mu):
            b = int(idx[a])
            zhat[a] = w.DZ[0, b]
            for c in range(3):
                H[a, c] = w.T[b, c]
        for a in range(mu):
            d = z[a] - zhat[a]
            y[a] = wrap(d) if angm[a] else d
        _noise(kind, sp, rp, lm, mu, zhat, idx, R)
        rc, nis = linear_innovation(P, 3, H, mu, R, y, w.S, w.SI, w.C, w.L, w.T)
        if rc < 0:
            return -1, math.nan, mu
        if nis > sp.gate >= 0.0:
            return GATED, nis, mu
        gain(w.C, 3, w.SI, mu, w.K)
        rc2 = correct_joseph(x, P, 3, w.K, H, R, mu, y, 2, w.A, w.B, w.L)
    else:
        X, Y, Z = w.X, w.Y, w.Z
        rc0 = merwe_points(x, P, 3, est.c3, w.L, w.A, X)
        if rc0 < 0:
            return -1, math.nan, mu
        for s in range(7):
            expected(kind, X[s, 0], X[s, 1], X[s, 2], lx, ly, sp, rp, lm, cb, sb, starts, ends,
                     lengths, Y, s)
            for a in range(mu):
                Z[s, a] = Y[s, int(idx[a])]
        direct = reads_state(kind)
        if not direct:  # R at the predicted reading
            points_mean(Z, 7, mu, Wm, angm, zhat, False)
        _noise(kind, sp, rp, lm, mu, zhat, idx, R)
        rc, nis = ukf_innovation(x, X, 7, 3, Z, mu, z, R, Wm, Wc, w.ang3, angm, zhat, w.DX,
                                 w.DZ, y, w.S, w.SI, w.C, w.L, w.T, direct)
        if rc < 0:
            return -1, math.nan, mu
        if nis > sp.gate >= 0.0:
            return GATED, nis, mu
        gain(w.C, 3, w.SI, mu, w.K)
        rc2 = correct_unscented(x, P, 3, w.K, w.C, mu, y, 2, w.A, w.L)
        rc = max(rc, rc0)
    if rc2 < 0:
        return -1, math.nan, mu
    return (1 if (rc > 0 or rc2 > 0) else 0), nis, mu


@kernel
def _noise(kind: int, sp: SensorParams, rp: RangeParams, lm: LandmarkParams, mu: int,
           zhat: Array, idx: Array, R: Array) -> None:
    """The filter's R for the used components (sensors.kernels.reading_sigma²), diagonal."""
    for a in range(mu):
        for b in range(mu):
            R[a, b] = 0.0
        R[a, a] = reading_sigma(kind, sp, rp, lm, zhat[a], int(idx[a])) ** 2


@kernel
def _gqg(G: Array, Qin: Array, nw: int, q0: float, q1: float, q2: float, out: Array) -> None:
    """out = G Qin Gᵀ + diag(q0, q1, q2), (3, nw) · (nw, nw) · (nw, 3)."""
    for a in range(3):
        for b in range(3):
            acc = 0.0
            for p in range(nw):
                gp = 0.0
                for q in range(nw):
                    gp += Qin[p, q] * G[b, q]
                acc += G[a, p] * gp
            out[a, b] = acc
    out[0, 0] += q0
    out[1, 1] += q1
    out[2, 2] += q2


@kernel
def _diag_q(q0: float, q1: float, q2: float, out: Array) -> None:
    for a in range(3):
        for b in range(3):
            out[a, b] = 0.0
    out[0, 0], out[1, 1], out[2, 2] = q0, q1, q2


@stage_kernel
def _process_noise(est: EstimationParams, pl: PlantParams, dt: float, additive: bool,
                   th_post: float, u0: float, u1: float, PV: Array, w: Scratch) -> None:
    """The pose filter's process noise at the posterior heading θ̂ (docs/step.md step 10):
    additive, w.Q the whole of it; augmented, w.Q = Q_p and w.QW the noise the points carry
    (P_V, or the wheel-rate noise diag(q_w))."""
    Q, F, G, Qw = w.Q, w.F, w.G, w.QW
    if not est.wheel_input:
        if additive:  # Q = G P_V Gᵀ + Q_p, G = dt [[cos θ̂, 0], [sin θ̂, 0], [0, 1]]
            c = math.cos(th_post)
            s = math.sin(th_post)
            G[0, 0], G[0, 1], G[1, 0], G[1, 1], G[2, 0], G[2, 1] = dt * c, 0.0, dt * s, 0.0, \
                0.0, dt
            _gqg(G, PV, 2, est.qp0, est.qp1, est.qp2, Q)
        else:
            _diag_q(est.qp0, est.qp1, est.qp2, Q)
            for a in range(2):
                for b in range(2):
                    Qw[a, b] = PV[a, b]
    else:
        for a in range(4):
            for b in range(4):
                Qw[a, b] = 0.0
        Qw[0, 0], Qw[1, 1], Qw[2, 2], Qw[3, 3] = est.qw0, est.qw1, est.qw2, est.qw3
        if additive:  # Q = G_w Q_w G_wᵀ + Q_p, G_w = G_arc J_body [I, diag(u)]
            v, om = wheels_to_body(u0, u1, pl.l, pl.r)
            arc_jacobians(th_post, v, om, dt, F, G)
            Gw = w.B
            hr = 0.5 * pl.r
            hw = pl.r / (2.0 * pl.l)
            for a in range(3):
                gl = G[a, 0] * hr - G[a, 1] * hw  # ∂/∂φ̇_L
                gr = G[a, 0] * hr + G[a, 1] * hw  # ∂/∂φ̇_R
                Gw[a, 0], Gw[a, 1], Gw[a, 2], Gw[a, 3] = gl, gr, gl * u0, gr * u1
            _gqg(Gw, Qw, 4, est.qp0, est.qp1, est.qp2, Q)
        else:
            _diag_q(est.qp0, est.qp1, est.qp2, Q)


@stage_kernel
def _motion_jacobian(pl: PlantParams, wheel_input: bool, dt: float, x: Array, u0: float,
                     u1: float, F: Array, G: Array) -> None:
    """F = ∂f/∂x of the pose filter's motion at x: the arc's (kinematic) or the Euler
    unicycle's, F = I + dt [[0, 0, −v sin θ], [0, 0, v cos θ], [0, 0, 0]] (dynamic)."""
    if wheel_input:
        v, om = wheels_to_body(u0, u1, pl.l, pl.r)
        arc_jacobians(x[2], v, om, dt, F, G)
    else:
        for a in range(3):
            for b in range(3):
                F[a, b] = 1.0 if a == b else 0.0
        F[0, 2] = -dt * u0 * math.sin(x[2])
        F[1, 2] = dt * u0 * math.cos(x[2])


@kernel
def _pose_predict(est: EstimationParams, pl: PlantParams, dt: float, x: Array, P: Array,
                  PV: Array, th_post: float, u0: float, u1: float, Wm3: Array, Wc3: Array,
                  WmA: Array, WcA: Array, w: Scratch) -> int:
    """The pose filter's time update (docs/step.md step 10): Q, then UKF or EKF. (The parts
    of LoopParams it uses: see :func:`_velocity_update`.)"""
    Q, F, G, Qw = w.Q, w.F, w.G, w.QW
    _process_noise(est, pl, dt, est.nw == 0, th_post, u0, u1, PV, w)
    if est.ekf:
        _motion_jacobian(pl, est.wheel_input, dt, x, u0, u1, F, G)
        return ekf_predict(x, P, F, Q, est.model, u0, u1, pl.l, pl.r, dt, w.A, w.L, w.T)
    if est.nw == 0:
        return ukf_predict(x, P, Q, Qw, 0, est.model, u0, u1, pl.l, pl.r, dt, est.c3, Wm3, Wc3,
                           w.ang3, w.wv, w.L, w.A, w.X, w.Y, w.D, w.e)
    return ukf_predict(x, P, Q, Qw, est.nw, est.model, u0, u1, pl.l, pl.r, dt, est.cA, WmA,
                       WcA, w.ang3, w.wv, w.L, w.A, w.X, w.Y, w.D, w.e)


@kernel
def _stop(status: NDArray[np.int64], reason: NDArray[np.int64], end: NDArray[np.int64],
          alive: NDArray[np.bool_], i: int, code: int, why: int, step: int) -> None:
    alive[i] = False
    status[i] = code
    reason[i] = why
    end[i] = step


@stage_kernel
def _errors(i: int, kk: int, lp: LoopParams, st: LoopState,
            ref: Array) -> tuple[float, float, float, float, float]:
    """Step 3: (e_D, e_L, e_θ) of the feedback state (the estimate, or the truth), and the
    feedback velocity (v, ω)."""
    if lp.est.on:
        px, py, pth, pv, pw = st.xh[i, 0], st.xh[i, 1], st.xh[i, 2], st.Vh[i, 0], st.Vh[i, 1]
    else:
        px, py, pth, pv, pw = st.pose[i, 0], st.pose[i, 1], st.pose[i, 2], st.V[i, 0], \
            st.V[i, 1]
    _, _, eD, eL, eth = tracking_error(px, py, pth, ref[0, kk], ref[1, kk], ref[2, kk])
    return eD, eL, eth, pv, pw


@stage_kernel
def _control(i: int, k: int, kk: int, lp: LoopParams, st: LoopState, ref: Array, kin: object,
             tq: object, ks: Array, kp: Array, ts: Array, tp: Array,
             robot: Array) -> tuple[float, float, float, float, float]:
    """Steps 3–5: the errors, the kinematic level, the torque level. Returns
    (e_D, v_r, ω_r, τ_R, τ_L)."""
    c = lp.control
    t = k * lp.dt
    eD, eL, eth, pv, pw = _errors(i, kk, lp, st, ref)
    vs_u = st.v_s[i] if c.law == BIOINSPIRED else 0.0
    v_r, w_r, v_rd, w_rd = kinematic_command(c, kin, t, eD, eL, eth, vs_u, pv, pw, ref[3, kk],
                                             ref[4, kk], ref[5, kk], ref[6, kk], ks[i], kp,
                                             lp.dt)
    tau_R, tau_L = dynamic_command(c, tq, t, v_r, w_r, v_rd, w_rd, pv, pw, ts[i], tp, robot,
                                   lp.dt)
    return eD, v_r, w_r, tau_R, tau_L


@stage_kernel
def _record(i: int, k: int, kk: int, lp: LoopParams, st: LoopState, ac: Accumulators,
            ref: Array, v_r: float, w_r: float, tau_R: float, tau_L: float, traj: Array,
            slot: NDArray[np.int64], stepf: Array, stepok: NDArray[np.uint8], sbuf: Array,
            ws: Scratch) -> None:
    """Step 6: step k of the true state into the metrics, the trajectory and the stream."""
    j = slot[i]
    T = lp.steps
    dt = lp.dt
    c = lp.control
    est = lp.est
    nc = N_BASE + (N_EST if est.on else 0)
    alive = st.alive[i]
    pose, V, xh, P, Vh, PV = st.pose[i], st.V[i], st.xh[i], st.P[i], st.Vh[i], st.PV[i]
    row, e = ws.row, ws.e
    xd, yd, thd = ref[0, kk], ref[1, kk], ref[2, kk]
    vs = st.v_s[i]
    vs_u = vs if c.law == BIOINSPIRED else 0.0
    x, y, th, v, w = pose[0], pose[1], pose[2], V[0], V[1]
    ex, ey, teD, teL, teth = tracking_error(x, y, th, xd, yd, thd)
    V1 = lyapunov_v1(teD, teL, teth, vs_u, c.C2, c.B)
    V2 = lyapunov_v2(V1, v_r - v, w_r - w)
    perr = math.hypot(ex, ey)
    if alive:
        ac.sum_sq[i] += perr * perr
        ac.n_recorded[i] += 1
        ac.peak[i] = _nmax(ac.peak[i], perr)
        ac.final[i] = perr
        ac.max_v[i] = _nmax(ac.max_v[i], abs(v_r))
        ac.max_w[i] = _nmax(ac.max_w[i], abs(w_r))
        ac.max_tau[i] = _nmax(ac.max_tau[i], _nmax(abs(tau_R), abs(tau_L)))
        ac.v_s_min[i] = min(ac.v_s_min[i], vs)
        ac.v_s_max[i] = max(ac.v_s_max[i], vs)
        inc = V1 - ac.V1_prev[i]
        if math.isfinite(inc):
            ac.V1_inc[i] = max(ac.V1_inc[i], inc)
        ac.V1_prev[i] = V1
        if perr > SETTLING_TOLERANCE_M:
            ac.last_unsettled[i] = k
        if lp.envelope:
            stepf[0, kk, i] = perr
            stepok[0, kk, i] = 1
    nv = 0.0
    if est.on:
        e[0] = xh[0] - x
        e[1] = xh[1] - y
        e[2] = wrap(xh[2] - th)
        nv = nees(e, P, 3, ws.L, ws.A)
        ac.nees_last[i] = nv
        if alive:
            d2 = e[0] * e[0] + e[1] * e[1]
            ac.e_sum_sq[i] += d2
            ac.e_max[i] = _nmax(ac.e_max[i], math.sqrt(d2))
            ac.e_sum_th[i] += e[2] * e[2]
            ac.e_sum_nees[i] += nv
            ac.e_count[i] += 1
            stepf[1, kk, i] = nv
            stepok[1, kk, i] = 1
    keep_row = j >= 0 and (k % lp.decimate == 0 or k == T)
    if keep_row or lp.stream == i:
        row[0], row[1], row[2], row[3], row[4], row[5] = k * dt, x, y, th, v, w
        row[6], row[7], row[8], row[9], row[10], row[11] = xd, yd, thd, teD, teL, teth
        row[12], row[13], row[14], row[15], row[16] = v_r, w_r, vs, tau_R, tau_L
        row[17], row[18], row[19] = V1, V2, perr
        if est.on:
            row[20], row[21], row[22], row[23], row[24] = xh[0], xh[1], xh[2], Vh[0], Vh[1]
            row[25], row[26], row[27], row[28] = P[0, 0], P[1, 1], P[2, 2], P[0, 1]
            row[29], row[30], row[31], row[32], row[33] = P[0, 2], P[1, 2], PV[0, 0], \
                PV[1, 1], nv
        if keep_row:
            r = k // lp.decimate + (1 if (k == T and k % lp.decimate != 0) else 0)
            for a in range(nc):
                traj[a, r, j] = row[a]
        if lp.stream == i:
            for a in range(nc):
                sbuf[a, kk] = row[a]


@stage_kernel
def _model_plant(i: int, kk: int, lp: LoopParams, st: LoopState, eps: Array, pf: Array,
                 v_r: float, w_r: float, tau_R: float,
                 tau_L: float) -> tuple[float, float, float, float, float, float, float, float,
                                        float]:
    """Step 7: the model plant over [t_k, t_k+1), the command held."""
    return plant_step(st.pose[i, 0], st.pose[i, 1], st.pose[i, 2], st.V[i, 0], st.V[i, 1],
                      v_r, w_r, tau_R, tau_L, eps[i, kk], pf[kk, 0] != 0.0, pf[kk, 1] != 0.0,
                      pf[kk, 2], pf[kk, 3], lp.plant, lp.dt)


@stage_kernel
def _accept(i: int, step: int, lp: LoopParams, cs: Constants, st: LoopState, eD: float,
            xn: float, yn: float, thn: float, vn: float, wn: float, vgn: float,
            wgn: float) -> bool:
    """Steps 8–9: the neuron with the controller's e_D held, then the checks; the new state is
    kept if the member lives on. Returns whether it does."""
    c = lp.control
    vs = st.v_s[i]
    vsn = shunting_step(vs, eD, c.A, c.B, c.D, lp.dt) if c.law == BIOINSPIRED else vs
    finite = (math.isfinite(xn) and math.isfinite(yn) and math.isfinite(thn)
              and math.isfinite(vn) and math.isfinite(wn) and math.isfinite(vsn))
    if not finite or max(abs(xn), abs(yn)) > DIVERGENCE_POSITION_M or max(
            abs(vn), abs(wn)) > DIVERGENCE_VELOCITY:
        _stop(st.status, st.reason, st.end, st.alive, i, DIVERGED, 1, step)
        return False
    st.pose[i, 0], st.pose[i, 1], st.pose[i, 2] = xn, yn, thn
    st.V[i, 0], st.V[i, 1] = vn, wn
    st.Vg[i, 0], st.Vg[i, 1] = vgn, wgn
    st.v_s[i] = vsn
    if lp.walls and not contains(xn, yn, cs.starts, cs.ends, cs.lengths, True, ARENA_ATOL):
        _stop(st.status, st.reason, st.end, st.alive, i, LEFT_ARENA, 2, step)
        return False
    return True


# codes of a sensor's slot in a step's readings
NOT_DUE, READING, LOST = 0, 1, 2


@stage_kernel
def _measure_all(i: int, step: int, kk: int, lp: LoopParams, cs: Constants, st: LoopState,
                 ac: Accumulators, eps: Array, feps: Array, Zm: Array,
                 code: NDArray[np.int64], ws: Scratch, rho: Array, rho_given: bool) -> None:
    """Step 10's readings at step + 1 of every sensor due, faults applied, angles wrapped:
    Zm (N_SENSORS, READING_WIDTH) rows per sensor kind (the landmarks' row: their count, then
    (id, range, bearing) triples), code (N_SENSORS,) NOT_DUE | READING | LOST. With
    ``rho_given``, rho[i] (B,) are the true ranges (a user plant's own ray cast). With
    velocity inputs, the odometry's (v, ω) of the step: the plant's velocity V plus its noise
    (:func:`_velocity_input`'s variances at the true V), into V̂ and P_V."""
    pl = lp.plant
    e = lp.est
    if e.odometry:
        v, om = st.V[i, 0], st.V[i, 1]
        var_v, var_w = odometry_variances(e, v, om, lp.dt)
        _velocity_input(i, e, lp.dt, st, reading(v, math.sqrt(var_v), eps[i, kk, e.odo_col]),
                        reading(om, math.sqrt(var_w), eps[i, kk, e.odo_col + 1]))
    fk = feps[i, kk] if lp.faults else feps[0, 0]
    z = ws.z
    for kind in range(N_SENSORS):
        code[kind] = NOT_DUE
        sp = lp.sensors[kind]
        if not sp.enabled or step % sp.period != 0 or (kind <= GYRO and pl.kinematic):
            continue
        cast = True
        if kind == RANGES and rho_given:
            for b in range(cs.beams.size):
                ws.Y[0, b] = rho[i, b]
            cast = False
        m = measure(kind, sp, lp.rng, lp.lm, pl.l, pl.r, st.pose[i], st.V[i], st.Vg[i],
                    eps[i, kk], cs.cb, cs.sb, cs.starts, cs.ends, cs.lengths, cs.marks,
                    cs.mark_ids, z, ws.Y, ws.ids, cast)
        if sp.faults_on and m > 0:
            lost, out, b = apply_faults(z, m, fk, sp.fault_col, sp, st.burst[i, kind])
            st.burst[i, kind] = b
            if out:
                ac.outliers[i] += 1
            if lost:
                ac.dropouts[i] += 1
                code[kind] = LOST
                continue
        if kind == LANDMARKS:
            k = m // 2
            Zm[kind, 0] = k
            for j in range(k):
                Zm[kind, 1 + 3 * j] = ws.ids[j]
                Zm[kind, 2 + 3 * j] = z[2 * j]
                Zm[kind, 3 + 3 * j] = wrap(z[2 * j + 1])
            if k > 0:
                code[kind] = READING
            continue
        for a in range(m):
            Zm[kind, a] = wrap(z[a]) if is_angle(kind, a) else z[a]
        code[kind] = READING


@inline_kernel
def readings_of(kind: int, Zm: Array) -> int:
    """How many readings the sensor's row of Zm holds: the landmarks' count, else one."""
    return int(Zm[kind, 0]) if kind == LANDMARKS else 1


@inline_kernel
def unpack_reading(i: int, kind: int, j: int, Zm: Array, cs: Constants, dim: int, z: Array,
                   ac: Accumulators) -> tuple[bool, float, float]:
    """Reading j of the sensor's row of Zm into z (dim,), counted for member i as offered to
    the filter, or as unknown: (whether it can be used, and the position of the landmark it
    names). A landmark id outside the map, or NaN, is unknown."""
    if kind != LANDMARKS:
        for a in range(dim):
            z[a] = Zm[kind, a]
        ac.updates[i] += 1
        return True, 0.0, 0.0
    mark_id = Zm[kind, 1 + 3 * j]
    z[0], z[1] = Zm[kind, 2 + 3 * j], Zm[kind, 3 + 3 * j]
    k = int(mark_id) if (mark_id >= 0.0 and mark_id < cs.marks.shape[0]) else -1
    if k < 0 or k != mark_id or cs.marks[k, 0] != cs.marks[k, 0]:
        ac.events[i, EV_UNKNOWN] += 1
        return False, math.nan, math.nan
    ac.updates[i] += 1
    return True, cs.marks[k, 0], cs.marks[k, 1]


class Book(NamedTuple):
    """What the replay keeps of each used reading, for members 0 … R − 1 (R = 1 and nothing
    kept when ``kb`` < 0): nis (R, T+1, N_SENSORS) NaN where not updated (a row's landmark
    readings summed); y, sd (R, T+1, N_SENSORS, 16) the innovation and √diag S by component
    (landmark slot s at 2s, 2s + 1)."""

    nis: Array
    y: Array
    sd: Array


LOG_2PI = math.log(2.0 * math.pi)


@inline_kernel
def recover_pose(i: int, kind: int, est: EstimationParams, P: Array, ac: Accumulators) -> None:
    """A gate lock-out's way out (estimation.recovery_after): after ``rec_after`` readings of
    one pose-level sensor rejected in a row, P ← rec_inflate · P, counted. Per sensor (as
    robot_localization's rejection thresholds are), since a heading sensor still passing its
    gate does not bring back a position its range finders no longer accept. A filter whose
    estimate drifted past its own gate (a slip episode, a kidnapping, a misread it followed)
    otherwise rejects every later reading for good, since its S = H P Hᵀ + R only shrinks
    without them; inflating P widens S until a reading passes, and the update then pulls the
    estimate back. Repeated every ``rec_after`` rejections while they last, so the gate opens
    geometrically."""
    if est.rec_after <= 0:
        return
    ac.events[i, EV_STREAK + kind] += 1
    if ac.events[i, EV_STREAK + kind] < est.rec_after:
        return
    f = est.rec_inflate
    for a in range(3):
        for b in range(3):
            P[a, b] *= f
    ac.events[i, EV_RECOVERIES] += 1
    ac.events[i, EV_STREAK + kind] = 0


# The fault detector (estimation.detect) keeps its settings and state beside the loop's, in a
# Detector handed to the member loop only when it is on: otherwise the member loop gets None
# and numba compiles the detector away, so that the loop runs as it did without it (an array
# more in LoopState, five more numbers in EstimationParams, or its settings in LoopParams,
# each cost the like-for-like loop 4–7 % per core).


class Detector(NamedTuple):
    """The fault detector of N members: whether it runs (``on``) and switches the velocity
    filter's model on a stuck wheel (``switch``); K (N or 1, 3) each member's drift k,
    threshold h and clip c; its state G (N, DET_WIDTH) the statistics g⁺, g⁻ of
    component a of sensor kind at 2 (DET_AT[kind] + a) and the next (encoders 2, wheel rates
    2, gyro 1, pose 3, heading 1, up to SCRATCH_DIM range beams; the landmarks, several of
    them in a reading, have none), then the switch's variance q at DET_Q, the step each
    statistic was last 0 at (DET_ZERO + its column), a switch's lag not yet in the pose's P
    (DET_LAG, two columns: :func:`_detect`), each sensor's previous reading's step
    (DET_PREV + kind); ev (N, DX_WIDTH)
    by the DX_* columns: steps run, alarms, the step of the first alarm (0: none), the fault
    it was taken for (detect.FAULT_CLASSES), the sensor that raised it (kind + 1), the fault
    the velocity filter's model holds (LEFT_STUCK, RIGHT_STUCK, LEFT_SLIP, RIGHT_SLIP; 0:
    none), the model's switches so far, the step the hold began, whether the pose readings
    refuted a slip the gyro reported (its alarms are then taken for its own bias)."""

    on: bool
    switch: bool
    K: Array
    G: Array
    ev: NDArray[np.int64]


DET_AT = (0, 2, 4, 5, 8, 9, 9 + SCRATCH_DIM)
DET_SLOTS = DET_AT[LANDMARKS]
DET_Q = 2 * DET_SLOTS
DET_ZERO = DET_Q + 1  # the step each statistic was last 0 at: Page's estimate of a change's start
DET_LAG = DET_ZERO + 2 * DET_SLOTS  # a switch's pending (v, ω) shift × its lag in steps
DET_PREV = DET_LAG + 2  # per sensor kind, the step of its previous reading
DET_WIDTH = DET_PREV + N_SENSORS
(DX_STEPS, DX_ALARMS, DX_FIRST, DX_CLASS, DX_SENSOR, DX_HOLD, DX_SWITCHES, DX_HOLD_AT,
 DX_GYRO_OFF) = range(9)
DX_WIDTH = 9


def new_detector(on: bool, switch: bool, K: Array, n: int) -> Detector:
    """The detector of n members with the settings K (N or 1, 3), its state zeroed (off: a
    placeholder of one member)."""
    m = n if on else 1
    return Detector(bool(on), bool(switch), np.ascontiguousarray(K, dtype=np.float64),
                    np.zeros((m, DET_WIDTH)), np.zeros((m, DX_WIDTH), dtype=np.int64))


@kernel
def _detect_step(i: int, kf: bool, l: float, r: float, PV: Array, dx: Detector) -> None:
    """The detector's count of member i's steps (an alarm's step), and with a stuck wheel
    held in the KF on V (``kf``), that wheel's rate let free in the predict
    (detect.free_wheel, with the variance of the alarm)."""
    dx.ev[i, DX_STEPS] += 1
    hold = dx.ev[i, DX_HOLD]
    if kf and (hold == LEFT_STUCK or hold == RIGHT_STUCK):
        free_wheel(hold, dx.G[i, DET_Q], l, r, PV)


@kernel
def _detect(i: int, kind: int, m: int, y: Array, S: Array, idx: Array, compact: bool,
            z: Array, R: Array, l: float, r: float, Vh: Array, dx: Detector) -> int:
    """The fault detector on one reading (estimation.detect; docs/step.md, "Fault
    detection"): Page's CUSUM (detect.cusum_step, member i's k and c) on each of its m
    normalised innovation components y_a / √S_aa, gated or not (y, S as the update left
    them; component idx[a] of the sensor when ``compact``), into member i's statistics
    dx.G[i]. A statistic above h is an alarm: counted, the first one's step, fault and
    sensor kept. A wheel sensor's alarm is classified by detect.wheel_fault from its reading
    z, y and R; any other's is slip (the ground moves otherwise than the wheels the velocity
    filter tracks), the gyro's with the wheel that slips (detect.slipping_wheel, from y and
    V̂). After an alarm the sensor's statistics restart at 0 (Page), except with
    ``dx.switch`` on a stuck wheel: the velocity filter then holds that wheel free
    (:func:`_detect_step`) while the velocity level's statistics drain back to 0 (its
    inflated S makes every r about 0, so the hold lasts some h / k readings), one episode
    without further alarms; and on a wheel's slip: the pose filter then takes the ground's
    motion from the gyro and the other wheel (detect.slip_input, the gyro's last y kept at
    DET_Q) while the gyro's statistics, capped at h, stay above 0 (:func:`_slip_gyro`: the
    gyro then updates no V̂, so its y stays the slip's size until the slip ends, and the
    statistics drain in some h / k readings after). A switch also hands the pose filter the
    error its model made before the alarm (detect.lag_covariance): the fault's shift of V
    times its lag, the steps since the alarming statistic was last 0 (the CUSUM's estimate of
    the change's start, Basseville & Nikiforov 1993 §2.2). Returns the fault of an alarm,
    else NO_FAULT."""
    G, ev = dx.G, dx.ev
    K = dx.K[i if dx.K.shape[0] > 1 else 0]
    drift, h, clip = K[0], K[1], K[2]
    at = DET_AT[kind]
    alarm = False
    now = ev[i, DX_STEPS]
    start = now
    rmax = 0.0
    for a in range(m):
        c = 2 * (at + (int(idx[a]) if compact else a))
        up, down = cusum_step(G[i, c], G[i, c + 1], y[a], math.sqrt(S[a, a]), drift, clip)
        G[i, c], G[i, c + 1] = up, down
        if up == 0.0:
            G[i, DET_ZERO + c] = ev[i, DX_STEPS]
        if down == 0.0:
            G[i, DET_ZERO + c + 1] = ev[i, DX_STEPS]
        if up > h:
            start = min(start, int(G[i, DET_ZERO + c]))
        if down > h:
            start = min(start, int(G[i, DET_ZERO + c + 1]))
        if up > h or down > h:
            rmax = max(rmax, min(abs(y[a]) / math.sqrt(S[a, a]), clip))
        alarm = alarm or up > h or down > h
    interval = max(now - int(G[i, DET_PREV + kind]), 1)
    G[i, DET_PREV + kind] = now
    hold = ev[i, DX_HOLD]
    if kind <= GYRO and (hold == LEFT_STUCK or hold == RIGHT_STUCK):
        for c in range(2 * DET_AT[POSE]):
            if G[i, c] != 0.0:
                return NO_FAULT
        ev[i, DX_HOLD] = 0
        return NO_FAULT
    if kind == GYRO and (hold == LEFT_SLIP or hold == RIGHT_SLIP):
        return _slip_hold(i, 2 * at, h, y[0], dx)
    if alarm and kind >= POSE and (hold == LEFT_SLIP or hold == RIGHT_SLIP):
        _refute_slip(i, hold, l, dx)
    if not alarm:
        return NO_FAULT
    ev[i, DX_ALARMS] += 1
    fault, q = SLIP, 0.0
    if kind <= WHEEL_RATES:
        fault, q = wheel_fault(kind, z[0], z[1], y[0], y[1], R[0, 0], R[1, 1], l, r)
    elif kind == GYRO:
        fault = SENSOR_BIAS if ev[i, DX_GYRO_OFF] else slipping_wheel(y[0], Vh[0], Vh[1], l, r)
    if ev[i, DX_FIRST] == 0:
        ev[i, DX_FIRST] = ev[i, DX_STEPS]
        ev[i, DX_CLASS] = fault
        ev[i, DX_SENSOR] = kind + 1
    # the fault's lag: since the statistic was last 0, but no more readings than a shift of
    # the alarm's size needs to climb from 0 to h (a statistic that wandered above 0 by
    # chance before the fault would otherwise make it longer than it was)
    lag = float(min(now - start, interval * math.ceil(h / max(rmax - drift, 1e-3))))
    if dx.switch and (fault == LEFT_STUCK or fault == RIGHT_STUCK):
        ev[i, DX_HOLD] = fault
        ev[i, DX_SWITCHES] += 1
        G[i, DET_Q] = q
        G[i, DET_LAG], G[i, DET_LAG + 1] = stuck_shift(fault, q, l, r)
        G[i, DET_LAG] *= lag
        G[i, DET_LAG + 1] *= lag
        return fault
    if dx.switch and (fault == LEFT_SLIP or fault == RIGHT_SLIP):
        ev[i, DX_HOLD] = fault
        ev[i, DX_HOLD_AT] = now
        ev[i, DX_SWITCHES] += 1
        _slip_hold(i, 2 * at, h, y[0], dx)
        G[i, DET_LAG] = lag * (1.0 if fault == RIGHT_SLIP else -1.0) * l * y[0]
        G[i, DET_LAG + 1] = lag * y[0]
        return fault
    for c in range(2 * at, 2 * DET_AT[kind + 1]):
        G[i, c] = 0.0
    return fault


@kernel
def _refute_slip(i: int, hold: int, l: float, dx: Detector) -> None:
    """An alarm of the pose, heading or ranges while a slip the gyro reported holds: under
    the slip's model the pose readings should agree with the gyro's ground motion, so their
    alarm says the gyro is off, not the ground (a bias looks like a slip to the velocity
    level alone). The hold ends; the gyro's later alarms are taken for its bias, with no
    switch; a first alarm named as a slip from the gyro is renamed its bias; and the pose's
    P gets the error the held input made (the shift (s l δω, δω) over the hold's steps,
    detect.lag_covariance after the next predict)."""
    G, ev = dx.G, dx.ev
    ev[i, DX_HOLD] = 0
    ev[i, DX_GYRO_OFF] = 1
    if ev[i, DX_SENSOR] == GYRO + 1 and (ev[i, DX_CLASS] == LEFT_SLIP
                                         or ev[i, DX_CLASS] == RIGHT_SLIP):
        ev[i, DX_CLASS] = SENSOR_BIAS
    t = float(ev[i, DX_STEPS] - ev[i, DX_HOLD_AT])
    G[i, DET_LAG] = t * (1.0 if hold == RIGHT_SLIP else -1.0) * l * G[i, DET_Q]
    G[i, DET_LAG + 1] = t * G[i, DET_Q]
    for c in range(2 * DET_AT[GYRO], 2 * DET_AT[GYRO + 1]):
        G[i, c] = 0.0


@kernel
def _slip_hold(i: int, c: int, h: float, dw: float, dx: Detector) -> int:
    """A gyro reading while the velocity filter's model holds a wheel's slip: its statistics
    (at c, c + 1) capped at the threshold h, so that they drain in h / k readings once the
    slip ends, and the hold released when both are 0; dw, the gyro's y against the wheels'
    ω̂, the slip's size the pose filter's input takes (detect.slip_input). Returns NO_FAULT."""
    G = dx.G
    G[i, c] = min(G[i, c], h)
    G[i, c + 1] = min(G[i, c + 1], h)
    G[i, DET_Q] = dw
    if G[i, c] == 0.0 and G[i, c + 1] == 0.0:
        dx.ev[i, DX_HOLD] = 0
    return NO_FAULT


@kernel
def _slip_gyro(i: int, pl: PlantParams, sp: SensorParams, Vh: Array, PV: Array, z: Array,
               ws: Scratch, dx: Detector) -> int:
    """A gyro reading while a wheel's slip holds (:func:`_detect`): no update of V̂ (the gyro
    sees the ground, which the slipping wheel does not move as V̂'s wheels say), only its
    innovation against the wheels' ω̂ for the detector and the slip's size. Returns −1 if
    its S fails, else 0."""
    rc, _ = _velocity_innovation(GYRO, pl, sp, 1, Vh, PV, z, ws.y, ws.H, ws.R, ws.S, ws.SI,
                                 ws.C, ws.L, ws.T)
    if rc < 0:
        return -1
    _detect(i, GYRO, 1, ws.y, ws.S, ws.idx, False, z, ws.R, pl.l, pl.r, Vh, dx)
    return 0


# Adaptive measurement noise (estimation.adaptive) is the detector's like: its settings and
# state in an Adaptive handed to the member loop only when it is on (None otherwise: compiled
# away). Its state is the scale s of each sensor component's prior R, R = s R⁰: the member
# row's σ's stay the prior.


class Adaptive(NamedTuple):
    """The adaptive R of N members (estimation.adaptive; estimation.adaptive's module
    docstring): whether it runs (``on``); K (N or 1, 3) each member's forgetting factor b and
    the floor and ceiling factors on σ; its state s (N, AD_SLOTS) the scale of each slot's prior
    R (slot AD_AT[kind] + a for component a of sensor kind: encoders 2, wheel rates 2, gyro 1,
    pose 3, heading 1, ranges 1 (all beams share one scale: one device, one σ(ρ)), landmarks 2
    (range, bearing; every landmark's reading)), 1 at the start; w (N, AD_SLOTS) b^(k + n₀)
    after k readings of the slot (:func:`~diffdrive.estimation.adaptive.sage_husa_step`)."""

    on: bool
    K: Array
    s: Array
    w: Array


AD_AT = (0, 2, 4, 5, 8, 9, 10, 12)
AD_SLOTS = AD_AT[LANDMARKS + 1]
#: the slots' names, sensor.component (Result.extras["adaptive"]["components"])
AD_COMPONENTS = ("encoders.v", "encoders.omega", "wheel_rates.left", "wheel_rates.right",
                 "gyro", "pose.x", "pose.y", "pose.theta", "heading", "ranges",
                 "landmarks.range", "landmarks.bearing")


def new_adaptive(on: bool, settings: Array, n: int) -> Adaptive:
    """The adaptive R of n members with the settings (N or 1, 4) (b, floor, ceiling, n₀ of
    estimation.adaptive), every scale 1 and weight b^n₀ (off: a placeholder of one member)."""
    m = n if on else 1
    A = np.asarray(settings, dtype=np.float64).reshape(-1, 4)
    w = np.empty((m, AD_SLOTS))
    w[:] = (A[:, 0] ** A[:, 3]).reshape(-1, 1)[:m] if on else 1.0
    return Adaptive(bool(on), np.ascontiguousarray(A[:, :3]), np.ones((m, AD_SLOTS)), w)


@inline_kernel
def _ad_factor(s: Array, j: int, used: bool) -> float:
    """√s of slot j, the factor on the prior σ (1 for a component the sensor does not have)."""
    return math.sqrt(s[j]) if used else 1.0


@inline_kernel
def _adapted_sensor(kind: int, sp: SensorParams, s: Array) -> SensorParams:
    """``sp`` with its assumed σ's R0 … R2 times √s of their slots (the range finders' σ is
    RangeParams', :func:`_adapted_ranges`)."""
    at = AD_AT[kind]
    n = AD_AT[kind + 1] - at if kind != RANGES else 0
    return SensorParams(sp.enabled, sp.period, sp.dim, sp.sigma0, sp.sigma1, sp.sigma2,
                        sp.R0 * _ad_factor(s, at, n > 0),
                        sp.R1 * _ad_factor(s, at + 1, n > 1),
                        sp.R2 * _ad_factor(s, at + 2, n > 2), sp.bias, sp.noise_col,
                        sp.fault_col, sp.faults_on, sp.dropout_prob, sp.burst_prob,
                        sp.burst_leave, sp.outlier_prob, sp.outlier_size, sp.student_t,
                        sp.position_only, sp.gate)


@inline_kernel
def _adapted_ranges(rp: RangeParams, s: Array) -> RangeParams:
    """``rp`` with the assumed σ(ρ) = hypot(R_abs, R_rel ρ) times √s of the ranges' slot."""
    f = math.sqrt(s[AD_AT[RANGES]])
    return RangeParams(rp.sigma_abs, rp.sigma_rel, rp.R_abs * f, rp.R_rel * f, rp.max_range,
                       rp.tol, rp.cx, rp.cy)


@inline_kernel
def _adapted_landmarks(lm: LandmarkParams, s: Array) -> LandmarkParams:
    """``lm`` with the range's assumed part proportional to the range times √s of the
    landmark range's slot (its constant part is SensorParams' R0, :func:`_adapted_sensor`)."""
    return LandmarkParams(lm.range_scale, lm.bearing_offset, lm.mount_x, lm.mount_y,
                          lm.max_range, lm.half_fov, lm.sigma_rel,
                          lm.R_rel * math.sqrt(s[AD_AT[LANDMARKS]]))


@kernel
def _adapt(i: int, kind: int, m: int, y: Array, S: Array, R: Array, idx: Array,
           compact: bool, ad: Adaptive) -> None:
    """Member i's adaptive R after a used reading (not gated; estimation.adaptive): the
    Sage–Husa step (adaptive.sage_husa_step, member i's b and bounds) of each of its m
    components' slots on the sample adaptive.scale_sample from y, S and the R the update
    used (as the update left them; component idx[a] of the sensor when ``compact``). The
    range beams share one slot: its sample is the mean of the used beams'."""
    K = ad.K[i if ad.K.shape[0] > 1 else 0]
    b, lo, hi = K[0], K[1] * K[1], K[2] * K[2]
    s, w = ad.s[i], ad.w[i]
    at = AD_AT[kind]
    if kind == RANGES:
        acc = 0.0
        for a in range(m):
            acc += scale_sample(s[at], y[a], S[a, a], R[a, a])
        s[at], w[at] = sage_husa_step(s[at], w[at], b, acc / m, lo, hi)
        return
    for a in range(m):
        j = at + (int(idx[a]) if compact else a)
        s[j], w[j] = sage_husa_step(s[j], w[j], b, scale_sample(s[j], y[a], S[a, a], R[a, a]),
                                    lo, hi)


@inline_kernel
def _logdet_S(ws: Scratch, m: int) -> float:
    """log det of the reading's S (ws.S, m × m) by its Cholesky factor; NaN if not PD."""
    L = ws.L
    if not cholesky(ws.S, m, L):
        return math.nan
    logdet = 0.0
    for a in range(m):
        logdet += 2.0 * math.log(L[a, a])
    return logdet


@kernel
def _book_gated(i: int, m: int, nis: float, est: EstimationParams, ws: Scratch,
                ac: Accumulators, bk: Book | None) -> None:
    """A reading the gate rejected, in the innovation log-likelihood: as a used one
    (:func:`_book`), its density under the contaminated normal (1 − ε) N(0, S) + ε N(0, κ²S)
    (Box & Tiao 1968; docs/logs.md, "Outliers in a fit"): a fit then pays for every reading
    its σ's push past the gate, where a likelihood without it (ε = 0, out_logp −inf: the
    reading adds nothing) pays nothing and learns σ's too small. ws.S holds the reading's S
    (m × m) and ``nis`` its yᵀS⁻¹y. Replay only (``bk``)."""
    if bk is None or est.out_logp == -math.inf:
        return
    ac.loglik[i] += contaminated_loglik(nis, _logdet_S(ws, m), m, est.out_logp, est.out_k2)


@kernel
def _book(i: int, kb: int, kind: int, m: int, nis: float, idx: Array, compact: bool,
          o: int, log_eps: float, k2: float, ws: Scratch, ac: Accumulators,
          bk: Book | None) -> None:
    """A used reading's share of the innovation log-likelihood, from ws.y and ws.S:
    −½(yᵀS⁻¹y + log det S + m log 2π) (Harvey 1989, eq. 3.4.7), or with outliers (log ε =
    ``log_eps`` > −inf, κ² = ``k2``) the contaminated normal's log[(1 − ε) N(y; 0, S) +
    ε N(y; 0, κ²S)], whose value does not jump where the gate cuts (docs/logs.md, "Outliers in
    a fit"); with kb ≥ 0 its NIS, innovation and √diag S into row kb of the book. The
    simulation passes no book (None): numba then compiles this call away."""
    if bk is None:
        return
    ac.loglik[i] += contaminated_loglik(nis, _logdet_S(ws, m), m, log_eps, k2)
    if kb < 0:
        return
    # several landmark readings in one row: their NIS add up (independent readings)
    prev = bk.nis[i, kb, kind]
    bk.nis[i, kb, kind] = nis if prev != prev else prev + nis
    for a in range(m):
        b = o + (int(idx[a]) if compact else a)
        bk.y[i, kb, kind, b] = ws.y[a]
        bk.sd[i, kb, kind, b] = math.sqrt(ws.S[a, a])


@stage_kernel
def _velocity_filter(i: int, lp: LoopParams, st: LoopState, ac: Accumulators, Zm: Array,
                     code: NDArray[np.int64], uL: float, uR: float, tau_R: float,
                     tau_L: float, ws: Scratch, bk: Book | None, kb: int,
                     dx: Detector | None = None,
                     ad: Adaptive | None = None) -> tuple[int, float, float]:
    """Step 10, the velocity level: the KF on V̂ (predict from τ, update from the wheel
    sensors), or in kinematic mode V̂ from the commanded wheel rates; with ``dx`` on, the
    fault detector on its readings, with ``ad`` on, their R adapted (None: compiled away).
    Returns (−1 failed, 0, or 1 repaired; V̂ before the step)."""
    pl = lp.plant
    est = lp.est
    Vh, PV = st.Vh[i], st.PV[i]
    if dx is not None:
        if dx.on:
            _detect_step(i, not (est.odometry or est.wheel_input), pl.l, pl.r, PV, dx)
    if est.odometry:  # V̂, P_V the odometry's, set with the step's readings
        return 0, Vh[0], Vh[1]
    if est.wheel_input:
        Vh[0], Vh[1] = wheels_to_body(uL, uR, pl.l, pl.r)
        return 0, 0.0, 0.0
    # KF on V: V̂ ← V̂ + dt M⁻¹B̄ τ, P_V ← P_V + Q_V (F = I)
    v0, w0 = Vh[0], Vh[1]
    Vh[0] = v0 + (est.bv00 * tau_R + est.bv01 * tau_L)
    Vh[1] = w0 + (est.bv10 * tau_R + est.bv11 * tau_L)
    PV[0, 0] += est.qv00
    PV[0, 1] += est.qv01
    PV[1, 0] += est.qv01
    PV[1, 1] += est.qv11
    rc = repair(PV, 2, ws.L) if (math.isfinite(Vh[0]) and math.isfinite(Vh[1])) else -1
    if rc < 0:
        return -1, v0, w0
    repaired = rc > 0
    z = ws.z
    for kind in range(GYRO + 1):
        if code[kind] != READING:
            continue
        sp = lp.sensors[kind]
        for a in range(sp.dim):
            z[a] = Zm[kind, a]
        spu = sp
        if ad is not None:
            if ad.on:
                spu = _adapted_sensor(kind, sp, ad.s[i])
        if dx is not None:
            if dx.on and kind == GYRO and (dx.ev[i, DX_HOLD] == LEFT_SLIP
                                           or dx.ev[i, DX_HOLD] == RIGHT_SLIP):
                if _slip_gyro(i, pl, spu, Vh, PV, z, ws, dx) < 0:
                    return -1, v0, w0
                continue
        ac.updates[i] += 1
        soft = sp.gate < 0.0
        if soft:  # the soft gate collapses the update with the prior (_soft_gate)
            keep_prior(Vh, PV, 2, ws.G)
        rc, nis = _velocity_update(kind, lp.plant, spu, sp.dim, Vh, PV, z, ws.y, ws.H, ws.R,
                                   ws.S, ws.SI, ws.C, ws.K, ws.L, ws.T, ws.A, ws.B)
        if soft:
            rc = _soft_gate(rc, nis, sp.dim, 2, -1, Vh, PV, est.out_logp, est.out_k2, ws.G,
                            ws.L)
        if rc < 0:
            return -1, v0, w0
        if dx is not None:
            if dx.on:
                _detect(i, kind, sp.dim, ws.y, ws.S, ws.idx, False, z, ws.R, pl.l, pl.r, Vh,
                        dx)
        if rc == GATED:
            ac.rejected[i] += 1
            _book_gated(i, sp.dim, nis, lp.est, ws, ac, bk)
        else:
            if ad is not None:
                if ad.on:
                    _adapt(i, kind, sp.dim, ws.y, ws.S, ws.R, ws.idx, False, ad)
            repaired = repaired or rc == 1
            _book(i, kb, kind, sp.dim, nis, ws.idx, False, 0, est.out_logp, est.out_k2, ws, ac,
                  bk)
    return (1 if repaired else 0), v0, w0


@stage_kernel
def pose_input(lp: LoopParams, st: LoopState, i: int, uL: float, uR: float, v0: float,
               w0: float) -> tuple[float, float]:
    """The pose filter's input: the commanded wheel rates (kinematic mode), else V̂'s
    trapezoid (V̂_k + V̂_k+1)/2 or V̂_k+1 (``estimation.velocity_input``)."""
    if lp.est.wheel_input:
        return uL, uR
    if lp.est.midpoint:
        return 0.5 * (v0 + st.Vh[i, 0]), 0.5 * (w0 + st.Vh[i, 1])
    return st.Vh[i, 0], st.Vh[i, 1]


@stage_kernel
def _pose_filter(i: int, lp: LoopParams, cs: Constants, st: LoopState, ac: Accumulators,
                 Zm: Array, code: NDArray[np.int64], uL: float, uR: float, v0: float,
                 w0: float, ws: Scratch, bk: Book | None, kb: int,
                 dx: Detector | None = None,
                 ad: Adaptive | None = None) -> tuple[int, float]:
    """Step 10, the pose level: the UKF or EKF's time update, then its updates from the pose,
    heading and range sensors (and with ``dx`` and ``ad``, as :func:`_velocity_filter`, the
    fault detector on them and their R adapted). Returns (−1 failed, 0, or 1 repaired; the
    NIS of the primary sensor, NaN if none). The particle filter's is :func:`_pf_filter`."""
    est = lp.est
    xh, P = st.xh[i], st.P[i]
    W = cs.W
    u0, u1 = pose_input(lp, st, i, uL, uR, v0, w0)
    PV = st.PV[i]
    if dx is not None:
        if dx.on and (dx.ev[i, DX_HOLD] == LEFT_SLIP or dx.ev[i, DX_HOLD] == RIGHT_SLIP):
            # a wheel slips: the ground's motion from the gyro and the other wheel
            u0, u1 = slip_input(dx.ev[i, DX_HOLD], dx.G[i, DET_Q],
                                assumed_sigma(lp.sensors[GYRO], 0) ** 2, lp.plant.l, u0, u1,
                                PV, ws.SI)
            PV = ws.SI
    rc = _pose_predict(lp.est, lp.plant, lp.dt, xh, P, PV, xh[2], u0, u1, W[0], W[1],
                       W[2], W[3], ws)
    if rc < 0:
        return -1, math.nan
    if dx is not None:
        if dx.on and (dx.G[i, DET_LAG] != 0.0 or dx.G[i, DET_LAG + 1] != 0.0):
            lag_covariance(lp.dt * dx.G[i, DET_LAG], lp.dt * dx.G[i, DET_LAG + 1], xh[2], P)
            dx.G[i, DET_LAG] = 0.0
            dx.G[i, DET_LAG + 1] = 0.0
    repaired = rc > 0
    nis_out = math.nan
    z = ws.z
    for kind in range(POSE, N_SENSORS):
        if code[kind] != READING:
            continue
        sp = lp.sensors[kind]
        for j in range(readings_of(kind, Zm)):
            known, lx, ly = unpack_reading(i, kind, j, Zm, cs, sp.dim, z, ac)
            if not known:
                continue
            spu, rpu, lmu = sp, lp.rng, lp.lm
            if ad is not None:
                if ad.on:
                    spu = _adapted_sensor(kind, sp, ad.s[i])
                    rpu = _adapted_ranges(lp.rng, ad.s[i])
                    lmu = _adapted_landmarks(lp.lm, ad.s[i])
            soft = sp.gate < 0.0
            if soft:  # the soft gate collapses the update with the prior (_soft_gate)
                keep_prior(xh, P, 3, ws.G)
            rc, nis, mu = _pose_update(kind, lp.est, rpu, lmu, spu, sp.dim, xh, P, W[0],
                                       W[1], lx, ly, cs.beams, cs.cb, cs.sb, cs.starts,
                                       cs.ends, cs.lengths, cs.normals, ws)
            if soft:
                rc = _soft_gate(rc, nis, mu, 3, 2, xh, P, est.out_logp, est.out_k2, ws.G,
                                ws.L)
            if rc < 0:
                return -1, math.nan
            if dx is not None:
                if dx.on and rc != SKIPPED and kind != LANDMARKS:
                    _detect(i, kind, mu, ws.y, ws.S, ws.idx, True, z, ws.R, lp.plant.l,
                            lp.plant.r, st.Vh[i], dx)
            if rc == GATED:
                ac.rejected[i] += 1
                _book_gated(i, mu, nis, lp.est, ws, ac, bk)
                recover_pose(i, kind, est, P, ac)
            elif rc < SKIPPED:
                if est.rec_after > 0:  # no store on the hot path when recovery is off
                    ac.events[i, EV_STREAK + kind] = 0
                if ad is not None:
                    if ad.on:
                        _adapt(i, kind, mu, ws.y, ws.S, ws.R, ws.idx, True, ad)
                repaired = repaired or rc == 1
                _book(i, kb, kind, mu, nis, ws.idx, True, 2 * j, est.out_logp, est.out_k2, ws,
                      ac, bk)
                if kind == est.primary:
                    nis_out = nis
                    ac.nis_sum[i] += nis
                    ac.nis_count[i] += 1
    return (1 if repaired else 0), nis_out



# ---------------------------------------------------------------------------------------------
# The particle filter as the pose filter (estimation.pose_filter = "pf"): per member M
# particles and their log-weights beside LoopState; x̂, P their weighted moments after every
# step (docs/step.md, The particle filter). Its random numbers are counter-based
# (estimation.particle.stream_key): member i's at step k depend on (key_i, k) only.


class PFState(NamedTuple):
    """The particles of N members: X (N, M, 3), logw (N, M) normalised log-weights, key (N,)
    each member's stream key, counts (N, 4) resamplings, collapses, all-zero updates and
    augmented MCL's injected particles; mcl (N, 2) its w_slow, w_fast (0 at the start, as
    Table 8.3's static variables); pp the filter's settings (beside LoopParams, which the other
    filters' kernels take by value)."""

    X: Array
    logw: Array
    key: NDArray[np.uint64]
    counts: NDArray[np.int64]
    mcl: Array
    pp: PFParams


class PFScratch(NamedTuple):
    """One thread's scratch of the particle filter (M particles, nw input noises, B beams)."""

    ll: Array  # (M,) a reading's log-likelihoods
    lt: Array  # (M,) the same, finite, for the tempering's λ
    tmp: Array  # (M, 3)
    idx: NDArray[np.int64]  # (M,)
    cum: Array  # (M,)
    eps: Array  # (M, nw) the motion's normals
    e3: Array  # (M, 3) the pose noise's normals
    u: Array  # (M,) the resampling's uniforms
    jit: Array  # (M, 3) the jitter's normals
    Zp: Array  # (M, max(B, 3)) the particles' predicted readings
    S: Array  # (1, 7)
    out: Array  # (1, 3)
    A: Array  # (4, 4)
    L: Array  # (4, 4)
    v: Array  # (3, 4)
    Lq: Array  # (4, 4) the input noise's Cholesky factor
    qp: Array  # (3,) the additive pose noise's σ
    sx: Array  # (3,)
    sP: Array  # (3, 3)
    sL: Array  # (6, 3)
    sS: Array  # (3, 3)
    o2: Array  # (2,)
    w: Array  # (M,) the weights exp(logw)
    z: Array  # (READING_WIDTH,) the reading being used (ws.z is the predictive's scratch)
    ev: NDArray[np.int64]  # (1,) resamplings so far in the step
    ang: NDArray[np.bool_]  # (3,) which pose components are angles
    lk: Array  # (2,) augmented MCL: the step's log mean particle likelihood, its readings


@allocating_kernel
def _pf_scratch(M: int, nw: int, B: int) -> PFScratch:
    return PFScratch(np.zeros(M), np.zeros(M), np.zeros((M, 3)), np.zeros(M, dtype=np.int64),
                     np.zeros(M), np.zeros((M, nw)), np.zeros((M, 3)), np.zeros(M),
                     np.zeros((M, 3)), np.zeros((M, max(B, 3))), np.zeros((1, 7)),
                     np.zeros((1, 3)), np.zeros((4, 4)), np.zeros((4, 4)), np.zeros((3, 4)),
                     np.zeros((4, 4)), np.zeros(3), np.zeros(3), np.zeros((3, 3)),
                     np.zeros((6, 3)), np.zeros((3, 3)), np.zeros(2), np.zeros(M),
                     np.zeros(READING_WIDTH), np.zeros(1, dtype=np.int64),
                     np.array([False, False, True]), np.zeros(2))


def new_pf_scratch(lp: LoopParams, pfs: PFState, beams: Array) -> PFScratch:
    """The step-by-step stages' particle-filter scratch."""
    return _pf_scratch(pfs.X.shape[1], 4 if lp.est.wheel_input else 2, int(beams.shape[0]))


@kernel
def _pf_draw_initial(X: Array, logw: Array, key: np.uint64, x: Array, P: Array,
                     L: Array) -> bool:
    """One member's particles from N(x, P): x + L e, L the Cholesky factor of P, e the
    normals of the member's stream at step 0; equal weights."""
    M = X.shape[0]
    stream_normals(stream_key(key, 0, PURPOSE_MOTION), X)
    ok = cholesky(P, 3, L)
    lw = -math.log(M)
    for j in range(M):
        e0, e1, e2 = X[j, 0], X[j, 1], X[j, 2]
        if ok:
            X[j, 0] = x[0] + (L[0, 0] * e0 + L[0, 1] * e1 + L[0, 2] * e2)
            X[j, 1] = x[1] + (L[1, 0] * e0 + L[1, 1] * e1 + L[1, 2] * e2)
            X[j, 2] = wrap(x[2] + (L[2, 0] * e0 + L[2, 1] * e1 + L[2, 2] * e2))
        else:
            X[j, 0], X[j, 1], X[j, 2] = x[0], x[1], wrap(x[2])
        logw[j] = lw
    return ok


@kernel_nogil
def _pf_initial(pfs: PFState, xh: Array, P: Array) -> None:
    L = np.zeros((3, 3))
    for i in range(pfs.X.shape[0]):
        _pf_draw_initial(pfs.X[i], pfs.logw[i], pfs.key[i], xh[i], P[i], L)


def new_pf_state(pp: PFParams, seeds: list[int], particles: int, xh: Array,
                 P: Array) -> PFState:
    """The members' particles, drawn about (x̂, P) (N, 3), (N, 3, 3) when the particle filter
    runs (``pp.on``), else a placeholder of one particle."""
    n = len(seeds) if pp.on else 1
    M = int(particles) if pp.on else 1
    keys = np.array([member_key(s) for s in seeds] if pp.on else [0], dtype=np.uint64)
    pfs = PFState(np.zeros((n, M, 3)), np.full((n, M), -math.log(M)), keys,
                  np.zeros((n, 4), dtype=np.int64), np.zeros((n, 2)), pp)
    if pp.on:
        _pf_initial(pfs, np.ascontiguousarray(xh, dtype=np.float64),
                    np.ascontiguousarray(P, dtype=np.float64))
    return pfs


@kernel
def _pf_loglik(kind: int, lp: LoopParams, sp: SensorParams, X: Array, z: Array, lx: float,
               ly: float, cs: Constants, pw: PFScratch) -> None:
    """pw.ll (M,) ← Σ_b log N(z_b; h_b(x_j), R_b) of the particles for the sensor's reading
    z (dim,) (:func:`_reading_loglik`); pw.Zp[j, b] the predicted readings h_b(x_j)."""
    for j in range(X.shape[0]):
        pw.ll[j] = _reading_loglik(kind, lp, sp, X[j, 0], X[j, 1], X[j, 2], z, lx, ly, cs,
                                   pw.Zp, j)


@inline_kernel
def _reading_loglik(kind: int, lp: LoopParams, sp: SensorParams, x: float, y: float,
                    th: float, z: Array, lx: float, ly: float, cs: Constants, Zp: Array,
                    j: int) -> float:
    """Σ_b log N(z_b; h_b(x), R_b) of the sensor's reading z (dim,) at the pose (x, y, θ)
    (the sensor's measurement model; unusable components left out, angles wrapped, NaN as
    −inf); h(x) into Zp[j]."""
    rp = lp.rng
    expected(kind, x, y, th, lx, ly, sp, rp, lp.lm, cs.cb, cs.sb, cs.starts, cs.ends,
             cs.lengths, Zp, j)
    acc = 0.0
    for b in range(sp.dim):
        zb = z[b]
        if not usable(kind, rp, zb):
            continue
        r = zb - Zp[j, b]
        if is_angle(kind, b):
            r = wrap(r)
        sg = reading_sigma(kind, sp, rp, lp.lm, Zp[j, b], b)
        acc += -0.5 * (r / sg) ** 2 - math.log(sg) - 0.5 * LOG_2PI
    return acc if acc == acc else -math.inf


@kernel
def _pf_predictive(kind: int, lp: LoopParams, sp: SensorParams, logw: Array, z: Array,
                   pw: PFScratch, ws: Scratch) -> tuple[float, int]:
    """The reading's predictive moments from the particles (before the update): ẑ the
    weighted mean of pw.Zp (circular for angles), S = Σ w (Z − ẑ)(Z − ẑ)ᵀ + R(ẑ) into ws.S, the
    innovation y = z − ẑ into ws.y, the used components in ws.idx. Returns (NIS = yᵀS⁻¹y, mu)."""
    rp = lp.rng
    M = logw.shape[0]
    Zp, idx, zhat, y, S = pw.Zp, ws.idx, ws.zhat, ws.y, ws.S
    mu = 0
    for a in range(sp.dim):
        if not usable(kind, rp, z[a]):
            continue
        idx[mu] = a
        mu += 1
    if mu == 0:
        return math.nan, 0
    W = pw.w
    for j in range(M):
        W[j] = math.exp(logw[j])
    for c in range(mu):
        a = int(idx[c])
        angular = is_angle(kind, a)
        s0 = 0.0
        s1 = 0.0
        for j in range(M):
            w = W[j]
            if angular:
                s0 += w * math.sin(Zp[j, a])
                s1 += w * math.cos(Zp[j, a])
            else:
                s0 += w * Zp[j, a]
        zhat[c] = math.atan2(s0, s1) if angular else s0
        d = z[a] - zhat[c]
        y[c] = wrap(d) if angular else d
        ws.angm[c] = angular
        for e in range(mu):
            S[c, e] = 0.0
    for j in range(M):
        w = W[j]
        if w == 0.0:
            continue
        for c in range(mu):
            d = Zp[j, int(idx[c])] - zhat[c]
            ws.wv[c] = wrap(d) if ws.angm[c] else d
        for c in range(mu):
            for e in range(c + 1):
                S[c, e] += w * ws.wv[c] * ws.wv[e]
    for c in range(mu):
        S[c, c] += reading_sigma(kind, sp, rp, lp.lm, zhat[c], int(idx[c])) ** 2
        for e in range(c):
            S[e, c] = S[c, e]
    L = ws.L
    if not cholesky(S, mu, L):
        return math.nan, mu
    nis = 0.0
    for c in range(mu):  # |L⁻¹ y|²
        t = y[c]
        for e in range(c):
            t -= L[c, e] * ws.z[e]
        t /= L[c, c]
        ws.z[c] = t
        nis += t * t
    return nis, mu


@kernel
def _pf_stage(i: int, step: int, lp: LoopParams, ac: Accumulators, X: Array, logw: Array,
              key: np.uint64, counts: NDArray[np.int64], force: bool, pp: PFParams,
              pw: PFScratch) -> bool:
    """One reweighting by pw.ll, then the resampling when the ESS is low (jitter reg_h), or
    when ``force``d between tempering stages (jitter stage_h). Returns whether every
    likelihood was zero (weights kept)."""
    M = X.shape[0]
    if _reweight(logw, pw.ll, pw.o2) != USED:
        counts[i, 2] += 1
        return True
    if lp.replay:
        ac.loglik[i] += pw.o2[0]
    ess = pw.o2[1]
    if ess < pp.collapse_ess:
        counts[i, 1] += 1
    h = -1.0
    if force:
        h = pp.stage_h
    elif ess < pp.ess_threshold * M:
        h = pp.reg_h
    if h < 0.0:
        return False
    _pf_resample(i, step, X, logw, key, counts, h, pp, pw)
    return False


@inline_kernel
def _pf_resample(i: int, step: int, X: Array, logw: Array, key: np.uint64,
                 counts: NDArray[np.int64], h: float, pp: PFParams, pw: PFScratch) -> None:
    """The step's next resampling (its e-th: the stream's purposes PURPOSE_RESAMPLE + 2e and
    + 2e + 1), jitter bandwidth h, counted."""
    purpose = PURPOSE_RESAMPLE + 2 * pw.ev[0]
    pw.ev[0] += 1
    sk = stream_key(key, step, purpose)
    if pp.scheme == 0:
        pw.u[0] = stream_uniform(sk, 0)
    else:
        stream_uniforms(sk, pw.u)
    if h > 0.0:
        stream_normals(stream_key(key, step, purpose + 1), pw.jit)
    _resample_one(X, logw, pw.u, pp.scheme, h, pw.jit, pw.ang, pw.tmp, pw.idx, pw.cum, pw.sx,
                  pw.sP, pw.sL)
    counts[i, 0] += 1


@kernel
def _pf_correct(i: int, step: int, kind: int, stages: int, lp: LoopParams, cs: Constants,
                ac: Accumulators, X: Array, logw: Array, key: np.uint64,
                counts: NDArray[np.int64], z: Array, lx: float, ly: float, pp: PFParams,
                pw: PFScratch, ws: Scratch, bk: Book, kb: int, o: int,
                given: bool) -> tuple[int, float]:
    """A reading's update of the particles: the likelihood in up to ``stages`` tempered
    stages (progressive correction, particle.ParticleFilter.update_with), each from the
    particles as the previous stage left them; with ``given``, pw.ll already holds the one
    stage's log-likelihoods (the heading proposal's weights). Returns (USED or ALL_ZERO, the
    predictive NIS when the sensor is the primary one or the run a replay, else NaN)."""
    sp = lp.sensors[kind]
    M = X.shape[0]
    left = 1.0
    zero_any = False
    nis = math.nan
    mu = -1  # the predictive's usable components, −1 while it is not computed
    for stage in range(stages):
        if not left > 0.0:
            break
        if given:
            for j in range(M):
                if pw.ll[j] != pw.ll[j]:
                    pw.ll[j] = -math.inf
        else:
            _pf_loglik(kind, lp, sp, X, z, lx, ly, cs, pw)
            if stage == 0 and (kind == lp.est.primary or lp.replay):
                nis, mu = _pf_predictive(kind, lp, sp, logw, z, pw, ws)
                if lp.replay and kb >= 0 and mu > 0:
                    prev = bk.nis[i, kb, kind]
                    bk.nis[i, kb, kind] = nis if prev != prev else prev + nis
                    for c in range(mu):
                        b = o + int(ws.idx[c])
                        bk.y[i, kb, kind, b] = ws.y[c]
                        bk.sd[i, kb, kind, b] = math.sqrt(ws.S[c, c])
        if stage == 0 and pp.augmented:
            _pf_explained(kind, lp, sp, cs, X, logw, z, lx, ly, given, nis, mu, pw, ws)
        lam = left
        if stage < stages - 1:
            for j in range(M):
                a = pw.ll[j]
                pw.lt[j] = a if (a == a and abs(a) < math.inf) else -1e300
            lam = min(left, tempering_lambda(logw, pw.lt, pp.ess_threshold * M,
                                             pp.temper_below * M, 14))
        for j in range(M):
            pw.ll[j] = (pw.ll[j] if lam > 0.0 else 0.0) * lam
        zero = _pf_stage(i, step, lp, ac, X, logw, key, counts, lam < left, pp, pw)
        zero_any = zero_any or zero
        left = 0.0 if zero else left - lam
        if left < 1e-12:
            left = 0.0
    return (ALL_ZERO if zero_any else USED), nis


@kernel
def _pf_filter(i: int, step: int, lp: LoopParams, cs: Constants, st: LoopState,
               ac: Accumulators, pfs: PFState, pw: PFScratch, Zm: Array,
               code: NDArray[np.int64], u0: float, u1: float, ws: Scratch, bk: Book,
               kb: int) -> tuple[int, float]:
    """Step 10's pose level as a particle filter: the particles moved by the loop's process
    model with the input (u0, u1) (with the heading reading due, kinematic mode and no
    additive pose noise, drawn from the reading's proposal and weighted by it), then the
    updates from the pose, heading and range readings; x̂, P ← their weighted moments.
    Returns (−1 failed or 0; the primary sensor's NIS, NaN if none)."""
    pl = lp.plant
    est = lp.est
    pp = pfs.pp
    X, logw, key = pfs.X[i], pfs.logw[i], pfs.key[i]
    counts = pfs.counts
    dt = lp.dt
    pw.ev[0] = 0
    if pp.augmented:
        pw.lk[0], pw.lk[1] = 0.0, 0.0
    Lq = pw.Lq
    for a in range(4):
        for b in range(4):
            Lq[a, b] = 0.0
    if est.wheel_input:
        Lq[0, 0], Lq[1, 1] = math.sqrt(est.qw0), math.sqrt(est.qw1)
        Lq[2, 2], Lq[3, 3] = math.sqrt(est.qw2), math.sqrt(est.qw3)
    elif not cholesky(st.PV[i], 2, Lq):
        return -1, math.nan
    pw.qp[0], pw.qp[1], pw.qp[2] = math.sqrt(est.qp0), math.sqrt(est.qp1), math.sqrt(est.qp2)
    stream_normals(stream_key(key, step, PURPOSE_MOTION), pw.eps)
    hs = lp.sensors[HEADING]
    proposal = pp.proposal and est.wheel_input and code[HEADING] == READING
    nis_out = math.nan
    if proposal:
        heading_proposal_one(X, pw.eps, Lq, u0, u1, pl.l, pl.r, dt, Zm[HEADING, 0], hs.R0,
                             pw.S, pw.out, pw.ll, pw.A, pw.L, pw.v)
    else:
        if pp.pose_noise:
            stream_normals(stream_key(key, step, PURPOSE_POSE_NOISE), pw.e3)
        pose_motion_one(X, pw.eps, Lq, u0, u1, est.model, pl.l, pl.r, dt, pw.qp, pw.e3,
                        pp.pose_noise, pw.S, pw.out)
    z = pw.z
    for kind in range(POSE, N_SENSORS):
        if code[kind] != READING:
            continue
        sp = lp.sensors[kind]
        for j in range(readings_of(kind, Zm)):
            known, lx, ly = unpack_reading(i, kind, j, Zm, cs, sp.dim, z, ac)
            if not known:
                continue
            given = proposal and kind == HEADING
            stages = 1 if (given or not pp.tempering) else pp.max_stages
            rc, nis = _pf_correct(i, step, kind, stages, lp, cs, ac, X, logw, key, counts, z,
                                  lx, ly, pp, pw, ws, bk, kb, 2 * j, given)
            if rc == ALL_ZERO:
                ac.rejected[i] += 1
            if kind == est.primary and nis == nis:
                nis_out = nis
                ac.nis_sum[i] += nis
                ac.nis_count[i] += 1
    _pf_moments(X, logw, pw.w, st.xh[i], st.P[i])
    if pp.augmented and pw.lk[1] > 0.0:  # after the moments: x̂_k is the readings' posterior
        _pf_augment(i, step, lp, cs, X, logw, key, counts, pfs.mcl[i], Zm, code, pp, pw)
    return 0, nis_out


#: augmented MCL's gate: a reading whose predictive NIS lies within the χ²(m) quantile of
#: this probability is explained by the particles (MCL_GATE_Z = Φ⁻¹ of it)
MCL_GATE_PROB = 0.999
MCL_GATE_Z = 3.090232306167813


@inline_kernel
def chi2_quantile_wh(m: int, z: float) -> float:
    """The χ²(m) quantile at the standard normal's quantile z, by Wilson & Hilferty (1931):
    m (1 − 2/(9m) + z √(2/(9m)))³ (within 3 % of the exact one at the 0.999 point, m ≥ 1)."""
    c = 2.0 / (9.0 * m)
    return m * (1.0 - c + z * math.sqrt(c)) ** 3


@kernel
def _pf_explained(kind: int, lp: LoopParams, sp: SensorParams, cs: Constants, X: Array,
                  logw: Array, z: Array, lx: float, ly: float, given: bool, nis: float,
                  mu: int, pw: PFScratch, ws: Scratch) -> None:
    """A reading's share of augmented MCL's mean particle likelihood, into pw.lk: the
    particles' predictive likelihood of it relative to its value on the χ²(m) gate of
    MCL_GATE_PROB, capped at 1, exp(−½ max(0, NIS − g)), NIS of the predictive moments
    (:func:`_pf_predictive`: ``nis`` and ``mu`` when the stage computed them, mu < 0 when
    not; with ``given`` the particles as the heading proposal moved them). A reading without
    usable components, or whose S does not factorise, adds nothing (docs/step.md,
    "Augmented MCL")."""
    if mu < 0:
        if given:
            for j in range(X.shape[0]):
                expected(kind, X[j, 0], X[j, 1], X[j, 2], lx, ly, sp, lp.rng, lp.lm, cs.cb,
                         cs.sb, cs.starts, cs.ends, cs.lengths, pw.Zp, j)
        nis, mu = _pf_predictive(kind, lp, sp, logw, z, pw, ws)
    if mu > 0 and nis == nis:
        pw.lk[0] += -0.5 * max(0.0, nis - chi2_quantile_wh(mu, MCL_GATE_Z))
        pw.lk[1] += 1.0


#: augmented MCL's draw of a random particle: one of INJECT_CANDIDATES poses, drawn ∝ the
#: step's range and landmark readings' likelihood; a candidate inside the walls after at most
#: INJECT_TRIES uniform tries in their bounding box
INJECT_CANDIDATES = 64
INJECT_TRIES = 1000


@inline_kernel
def _stream_normal(sk: np.uint64, n: int) -> float:
    """A standard normal from numbers n, n + 1 of stream ``sk`` (Box & Muller 1958)."""
    u1 = 1.0 - stream_uniform(sk, n)  # (0, 1]
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * stream_uniform(sk, n + 1))


@kernel
def _candidate_loglik(lp: LoopParams, cs: Constants, x: float, y: float, th: float,
                      Zm: Array, code: NDArray[np.int64], pw: PFScratch) -> float:
    """The step's range and landmark readings' log-likelihood at the pose (x, y, θ)
    (:func:`_reading_loglik`; a landmark of an id outside the map left out)."""
    acc = 0.0
    if code[RANGES] == READING:
        acc += _reading_loglik(RANGES, lp, lp.sensors[RANGES], x, y, th, Zm[RANGES], 0.0, 0.0,
                               cs, pw.Zp, 0)
    if code[LANDMARKS] == READING:
        sp = lp.sensors[LANDMARKS]
        for j in range(int(Zm[LANDMARKS, 0])):
            mark_id = Zm[LANDMARKS, 1 + 3 * j]
            k = int(mark_id) if (mark_id >= 0.0 and mark_id < cs.marks.shape[0]) else -1
            if k < 0 or k != mark_id or cs.marks[k, 0] != cs.marks[k, 0]:
                continue
            pw.z[0], pw.z[1] = Zm[LANDMARKS, 2 + 3 * j], Zm[LANDMARKS, 3 + 3 * j]
            acc += _reading_loglik(LANDMARKS, lp, sp, x, y, th, pw.z, cs.marks[k, 0],
                                   cs.marks[k, 1], cs, pw.Zp, 0)
    return acc


@kernel
def _pf_augment(i: int, step: int, lp: LoopParams, cs: Constants, X: Array, logw: Array,
                key: np.uint64, counts: NDArray[np.int64], mcl: Array, Zm: Array,
                code: NDArray[np.int64], pp: PFParams, pw: PFScratch) -> None:
    """Augmented MCL (Thrun, Burgard & Fox 2005, Table 8.3) after a step with readings:
    w_slow += α_slow (w_avg − w_slow), w_fast += α_fast (w_avg − w_fast) with w_avg the
    step's mean particle likelihood (exp pw.lk[0], its readings' product); then, when
    w_fast < w_slow, the table's resampling: M draws ∝ w (the step's next resampling), each
    replaced with probability max(0, 1 − w_fast/w_slow) by a pose drawn from the step's
    readings (sensor resetting, Lenser & Veloso 2000): INJECT_CANDIDATES poses from N(z, R)
    of the pose sensor's reading, else uniform inside the walls with θ ~ N(z, σ²) of the
    heading reading (uniform without one), and of them one drawn ∝ the likelihood of the
    range and landmark readings (weighted reservoir sampling, one uniform a candidate). The
    member's stream: purpose PURPOSE_INJECT number q decides particle q, purpose
    PURPOSE_INJECT + 1 + q its candidates' numbers in turn."""
    w_avg = math.exp(min(pw.lk[0], 700.0))
    mcl[0] += pp.alpha_slow * (w_avg - mcl[0])
    mcl[1] += pp.alpha_fast * (w_avg - mcl[1])
    if not mcl[0] > 0.0:
        return
    p = 1.0 - mcl[1] / mcl[0]
    pose = code[POSE] == READING
    if not p > 0.0 or not (pose or lp.walls):
        return
    _pf_resample(i, step, X, logw, key, counts, pp.reg_h, pp, pw)
    sk = stream_key(key, step, PURPOSE_INJECT)
    sp = lp.sensors[POSE]
    hs = lp.sensors[HEADING]
    heading = code[HEADING] == READING
    weigh = code[RANGES] == READING or code[LANDMARKS] == READING
    K = INJECT_CANDIDATES if weigh else 1
    x0 = y0 = math.inf
    x1 = y1 = -math.inf
    for k in range(cs.starts.shape[0]):  # the walls' bounding box
        x0, x1 = min(x0, cs.starts[k, 0]), max(x1, cs.starts[k, 0])
        y0, y1 = min(y0, cs.starts[k, 1]), max(y1, cs.starts[k, 1])
    n = 0
    for q in range(X.shape[0]):
        if stream_uniform(sk, q) >= p:
            continue
        sq = stream_key(key, step, PURPOSE_INJECT + 1 + q)
        c = 0  # the next number of particle q's stream
        total = -math.inf  # log Σ of the candidates' likelihoods so far
        chosen = False
        for _ in range(K):
            if pose:
                px = Zm[POSE, 0] + assumed_sigma(sp, 0) * _stream_normal(sq, c)
                py = Zm[POSE, 1] + assumed_sigma(sp, 1) * _stream_normal(sq, c + 2)
                pth = wrap(Zm[POSE, 2] + assumed_sigma(sp, 2) * _stream_normal(sq, c + 4))
                c += 6
            else:
                inside = False
                px = py = 0.0
                for _t in range(INJECT_TRIES):
                    px = x0 + (x1 - x0) * stream_uniform(sq, c)
                    py = y0 + (y1 - y0) * stream_uniform(sq, c + 1)
                    c += 2
                    if contains(px, py, cs.starts, cs.ends, cs.lengths, True, ARENA_ATOL):
                        inside = True
                        break
                if not inside:
                    continue
                if heading:
                    pth = wrap(Zm[HEADING, 0] + assumed_sigma(hs, 0) * _stream_normal(sq, c))
                else:
                    pth = wrap(math.pi * (2.0 * stream_uniform(sq, c) - 1.0))
                c += 2
            ll = _candidate_loglik(lp, cs, px, py, pth, Zm, code, pw) if weigh else 0.0
            if not ll > -math.inf:
                continue
            total = ll if total == -math.inf else max(total, ll) + math.log1p(
                math.exp(-abs(total - ll)))
            u = stream_uniform(sq, c)
            c += 1
            if not chosen or math.log(u) < ll - total:  # P = its share of the total so far
                X[q, 0], X[q, 1], X[q, 2] = px, py, pth
                chosen = True
        if chosen:
            n += 1
    counts[i, 3] += n


@kernel
def _pf_moments(X: Array, logw: Array, W: Array, x: Array, P: Array) -> None:
    """:func:`~diffdrive.estimation.particle._moments` of the pose particles (θ circular),
    each weight exponentiated once (into W): the same operations in the same order."""
    M = X.shape[0]
    s0x = 0.0
    s0y = 0.0
    s0t = 0.0
    s1t = 0.0
    for j in range(M):
        w = math.exp(logw[j])
        W[j] = w
        s0x += w * X[j, 0]
        s0y += w * X[j, 1]
        s0t += w * math.sin(X[j, 2])
        s1t += w * math.cos(X[j, 2])
    x[0] = s0x
    x[1] = s0y
    x[2] = math.atan2(s0t, s1t)
    p00 = p10 = p11 = p20 = p21 = p22 = 0.0
    for j in range(M):
        w = W[j]
        if w == 0.0:
            continue
        d0 = X[j, 0] - x[0]
        d1 = X[j, 1] - x[1]
        d2 = wrap(X[j, 2] - x[2])
        w0 = w * d0
        p00 += w0 * d0
        w1 = w * d1
        p10 += w1 * d0
        p11 += w1 * d1
        w2 = w * d2
        p20 += w2 * d0
        p21 += w2 * d1
        p22 += w2 * d2
    P[0, 0], P[1, 1], P[2, 2] = p00, p11, p22
    P[1, 0] = P[0, 1] = p10
    P[2, 0] = P[0, 2] = p20
    P[2, 1] = P[1, 2] = p21


@stage_kernel
def _estimate_ok(i: int, step: int, st: LoopState, ac: Accumulators, rc: int) -> bool:
    """Step 10's end: a failed or unbounded estimate stops the member; repairs are counted.
    Returns whether the member lives on."""
    xh = st.xh[i]
    if rc >= 0 and (not (math.isfinite(xh[0]) and math.isfinite(xh[1])
                         and math.isfinite(xh[2]))
                    or max(abs(xh[0]), abs(xh[1])) > DIVERGENCE_POSITION_M):
        rc = -1
    if rc < 0:
        _stop(st.status, st.reason, st.end, st.alive, i, DIVERGED, 3, step)
        return False
    if rc > 0:
        ac.repairs[i] += 1
    return True


@stage_kernel
def _estimate_end(i: int, step: int, kk: int, st: LoopState, ac: Accumulators, rc: int,
                  nis_out: float, stepf: Array, stepok: NDArray[np.uint8]) -> None:
    """:func:`_estimate_ok`, then the primary sensor's NIS into the step's buffer."""
    if _estimate_ok(i, step, st, ac, rc) and nis_out == nis_out:
        stepf[2, kk + 1, i] = nis_out
        stepok[2, kk + 1, i] = 1


@stage_kernel
def _to_readings(i: int, k: int, kk: int, lp: LoopParams, cs: Constants, st: LoopState,
                 ac: Accumulators, ref: Array, eps: Array, feps: Array, pf: Array,
                 traj: Array, slot: NDArray[np.int64], stepf: Array,
                 stepok: NDArray[np.uint8], sbuf: Array, ws: Scratch, kin: object,
                 tq: object, ks: Array, kp: Array, ts: Array, tp: Array, robot: Array,
                 Zm: Array, code: NDArray[np.int64]) -> tuple[bool, float, float, float,
                                                              float]:
    """Step k of member i up to the filters (docs/step.md): the command, record step k, then
    plant, neuron, checks and the readings at k + 1. Returns (whether the filters run; the
    plant's wheel rates u_L, u_R; the torques τ_R, τ_L)."""
    eD, v_r, w_r, tau_R, tau_L = _control(i, k, kk, lp, st, ref, kin, tq, ks, kp, ts, tp,
                                          robot[i if robot.shape[0] > 1 else 0])
    _record(i, k, kk, lp, st, ac, ref, v_r, w_r, tau_R, tau_L, traj, slot, stepf, stepok,
            sbuf, ws)
    if k == lp.steps or not st.alive[i]:
        return False, 0.0, 0.0, 0.0, 0.0
    xn, yn, thn, vn, wn, vgn, wgn, uL, uR = _model_plant(i, kk, lp, st, eps, pf, v_r, w_r,
                                                         tau_R, tau_L)
    if not _accept(i, k + 1, lp, cs, st, eD, xn, yn, thn, vn, wn, vgn, wgn):
        return False, 0.0, 0.0, 0.0, 0.0
    if not lp.est.on:
        return False, 0.0, 0.0, 0.0, 0.0
    _measure_all(i, k + 1, kk, lp, cs, st, ac, eps, feps, Zm, code, ws, Zm, False)
    return True, uL, uR, tau_R, tau_L


@kernel
def _run_member(i: int, k0: int, k1: int, lp: LoopParams, cs: Constants, st: LoopState,
                ac: Accumulators, ref: Array, eps: Array, feps: Array, pf: Array,
                traj: Array, slot: NDArray[np.int64], stepf: Array,
                stepok: NDArray[np.uint8], sbuf: Array, ws: Scratch, kin: object, tq: object,
                ks: Array, kp: Array, ts: Array, tp: Array, robot: Array, Zm: Array,
                code: NDArray[np.int64], bk: Book | None, dx: Detector | None,
                ad: Adaptive | None) -> None:
    """Steps k0 … k1 − 1 of member i (docs/step.md): up to the readings
    (:func:`_to_readings`), then the velocity and pose filters to k + 1, with the fault
    detector ``dx`` and the adaptive R ``ad`` (None: compiled away). ``lp`` is member i's own
    (:func:`member_params`)."""
    j = slot[i]
    for k in range(k0, k1):
        kk = k - k0
        if not st.alive[i] and j < 0:
            return
        on, uL, uR, tau_R, tau_L = _to_readings(i, k, kk, lp, cs, st, ac, ref, eps, feps, pf,
                                                traj, slot, stepf, stepok, sbuf, ws, kin, tq,
                                                ks, kp, ts, tp, robot, Zm, code)
        if not on:
            continue
        rc, v0, w0 = _velocity_filter(i, lp, st, ac, Zm, code, uL, uR, tau_R, tau_L, ws, bk,
                                      -1, dx, ad)
        nis = math.nan
        if rc >= 0:
            rc2, nis = _pose_filter(i, lp, cs, st, ac, Zm, code, uL, uR, v0, w0, ws, bk, -1,
                                    dx, ad)
            rc = rc2 if rc2 < 0 else max(rc, rc2)
        _estimate_end(i, k + 1, kk, st, ac, rc, nis, stepf, stepok)


@kernel
def _run_member_pf(i: int, k0: int, k1: int, lp: LoopParams, cs: Constants, st: LoopState,
                   ac: Accumulators, ref: Array, eps: Array, feps: Array, pf: Array,
                   traj: Array, slot: NDArray[np.int64], stepf: Array,
                   stepok: NDArray[np.uint8], sbuf: Array, ws: Scratch, kin: object,
                   tq: object, ks: Array, kp: Array, ts: Array, tp: Array, robot: Array,
                   Zm: Array, code: NDArray[np.int64], bk: Book, pfs: PFState,
                   pw: PFScratch) -> None:
    """:func:`_run_member` with the particle filter as the pose level (a member loop of its
    own, so that the other filters' loop is compiled as it was)."""
    j = slot[i]
    for k in range(k0, k1):
        kk = k - k0
        if not st.alive[i] and j < 0:
            return
        on, uL, uR, tau_R, tau_L = _to_readings(i, k, kk, lp, cs, st, ac, ref, eps, feps, pf,
                                                traj, slot, stepf, stepok, sbuf, ws, kin, tq,
                                                ks, kp, ts, tp, robot, Zm, code)
        if not on:
            continue
        rc, v0, w0 = _velocity_filter(i, lp, st, ac, Zm, code, uL, uR, tau_R, tau_L, ws, bk,
                                      -1)
        nis = math.nan
        if rc >= 0:
            u0, u1 = pose_input(lp, st, i, uL, uR, v0, w0)
            rc2, nis = _pf_filter(i, k + 1, lp, cs, st, ac, pfs, pw, Zm, code, u0, u1, ws, bk,
                                  -1)
            rc = rc2 if rc2 < 0 else max(rc, rc2)
        _estimate_end(i, k + 1, kk, st, ac, rc, nis, stepf, stepok)


@kernel
def _nmax(a: float, b: float) -> float:
    """np.maximum: NaN-propagating."""
    if a != a or b != b:
        return math.nan
    return a if a >= b else b


@allocating_kernel
def _no_book() -> Book:
    return Book(np.zeros((1, 1, N_SENSORS)), np.zeros((1, 1, N_SENSORS, 1)),
                np.zeros((1, 1, N_SENSORS, 1)))


def new_book(members: int, rows: int, width: int) -> Book:
    """A replay's book of ``rows`` rows for ``members`` members (members = 0: none kept)."""
    if members == 0:
        return _no_book()
    return Book(np.full((members, rows, N_SENSORS), np.nan),
                np.full((members, rows, N_SENSORS, width), np.nan),
                np.full((members, rows, N_SENSORS, width), np.nan))


@kernel_nogil
def run_chunk(i0: int, i1: int, k0: int, k1: int, lp: LoopParams, MP: Array, cs: Constants,
              st: LoopState, ac: Accumulators, ref: Array, eps: Array, feps: Array, pf: Array,
              traj: Array, slot: NDArray[np.int64], stepf: Array, stepok: NDArray[np.uint8],
              sbuf: Array, kin: object, tq: object, ks: Array, kp: Array, ts: Array,
              tp: Array, robot: Array, pfs: PFState) -> None:
    """Steps k0 … k1 − 1 for members i0 … i1 − 1, one after the other. It releases the GIL,
    so the engine runs disjoint ranges of members on threads. MP (N or 1, MEMBER_WIDTH): the
    members' own numbers (:func:`member_params`).

    kin, tq: the user's compiled kinematic and torque laws (function pointers of
    :data:`diffdrive.components.KINEMATIC_SIGNATURE` / ``TORQUE_SIGNATURE``; placeholders
    when the built-in laws run); ks, ts: (N, S) their states; kp, tp: their parameters;
    robot: (N or 1, 5) the members' (m, I, l, r, τ_max). pfs: the particles
    (:func:`new_pf_state`). With the fault detector or the adaptive R: :func:`run_chunk_online`.
    """
    ws = _scratch()
    Zm = np.zeros((N_SENSORS, READING_WIDTH))
    code = np.zeros(N_SENSORS, dtype=np.int64)
    bk = _no_book()
    pw = _pf_scratch(pfs.X.shape[1], 4 if lp.est.wheel_input else 2, cs.beams.shape[0])
    if pfs.pp.on:
        for i in range(i0, i1):
            _run_member_pf(i, k0, k1, member_params(lp, MP, i), cs, st, ac, ref, eps, feps, pf,
                           traj, slot, stepf, stepok, sbuf, ws, kin, tq, ks, kp, ts, tp, robot,
                           Zm, code, bk, pfs, pw)
        return
    for i in range(i0, i1):  # no book, detector nor adaptive R: they compile away (see _book)
        _run_member(i, k0, k1, member_params(lp, MP, i), cs, st, ac, ref, eps, feps, pf, traj,
                    slot, stepf, stepok, sbuf, ws, kin, tq, ks, kp, ts, tp, robot, Zm, code,
                    None, None, None)


@kernel_nogil
def run_chunk_online(i0: int, i1: int, k0: int, k1: int, lp: LoopParams, MP: Array,
                     cs: Constants, st: LoopState, ac: Accumulators, ref: Array, eps: Array,
                     feps: Array, pf: Array, traj: Array, slot: NDArray[np.int64],
                     stepf: Array, stepok: NDArray[np.uint8], sbuf: Array, kin: object,
                     tq: object, ks: Array, kp: Array, ts: Array, tp: Array, robot: Array,
                     dx: Detector, ad: Adaptive) -> None:
    """:func:`run_chunk` with the online states beside the filters: the fault detector ``dx``
    (:func:`new_detector`) and the adaptive R ``ad`` (:func:`new_adaptive`), each running when
    it is on (the UKF or EKF: the schema refuses both with the particle filter). An entry of
    its own, compiled by the first run that detects or adapts, so that the loop without them
    compiles as it did."""
    ws = _scratch()
    Zm = np.zeros((N_SENSORS, READING_WIDTH))
    code = np.zeros(N_SENSORS, dtype=np.int64)
    for i in range(i0, i1):
        _run_member(i, k0, k1, member_params(lp, MP, i), cs, st, ac, ref, eps, feps, pf, traj,
                    slot, stepf, stepok, sbuf, ws, kin, tq, ks, kp, ts, tp, robot, Zm, code,
                    None, dx, ad)


class Replay(NamedTuple):
    """What the replay keeps per row of a chunk for members 0 … R − 1 (R = 1 when nothing is
    kept): x (R, C+1, 3), P (R, C+1, 3, 3) the pose posterior; V (R, C+1, 2), PV (R, C+1, 2, 2)
    the velocity KF's; u (R, C+1, 2) the pose filter's input (wheel rates, or V̂) and
    Q (R, C+1, 3, 3) the additive process noise of the predict that led to the row (what the
    smoothers need)."""

    x: Array
    P: Array
    V: Array
    PV: Array
    u: Array
    Q: Array


def new_replay(members: int, rows: int) -> Replay:
    R = max(members, 1)
    rows = rows if members else 1
    return Replay(np.full((R, rows, 3), np.nan), np.full((R, rows, 3, 3), np.nan),
                  np.full((R, rows, 2), np.nan), np.full((R, rows, 2, 2), np.nan),
                  np.zeros((R, rows, 2)), np.zeros((R, rows, 3, 3)))


@kernel
def _velocity_input(i: int, e: EstimationParams, dt: float, st: LoopState, v: float,
                    om: float) -> None:
    """Velocity inputs: V̂ = the logged (v, ω) held over the interval of ``dt`` s, P_V their
    noise (:func:`odometry_variances`). The pose filter's dynamic-mode predict then takes them:
    Euler unicycle, Q = G P_V Gᵀ + Q_p, G = ∂f/∂(v, ω) = Δt [[cos θ̂, 0], [sin θ̂, 0], [0, 1]]."""
    st.Vh[i, 0], st.Vh[i, 1] = v, om
    st.PV[i, 0, 0], st.PV[i, 1, 1] = odometry_variances(e, v, om, dt)
    st.PV[i, 0, 1] = st.PV[i, 1, 0] = 0.0


#: the shortest interval a density's variance is spread over [s] (a row 0 s after the last
#: moves nothing: G = 0 there, and var / Δt stays finite)
ODO_DT_FLOOR = 1e-6


@inline_kernel
def odometry_variances(e: EstimationParams, v: float, om: float,
                       dt: float) -> tuple[float, float]:
    """The odometry's (var(v), var(ω)) at (v, ω) held for ``dt`` s: σ_v² + α₁v² + α₂ω²,
    σ_ω² + α₃v² + α₄ω² (Thrun, Burgard & Fox 2005, §5.4, Table 5.3, with the constant σ's
    added). With ``odo_density`` these are the white-noise densities of v and ω (σ's per √s,
    α's in s) and the held value's variance is them / Δt, so that the pose's variance grows in
    proportion to the time driven, whatever the rows' spacing (continuous-time noise; the
    textbook form's G P_V Gᵀ grows with Δt², so 10 ms rows add almost none and 1 s gaps a lot)."""
    v2, w2 = v * v, om * om
    qv = e.sigma_v * e.sigma_v + e.a1 * v2 + e.a2 * w2
    qw = e.sigma_omega * e.sigma_omega + e.a3 * v2 + e.a4 * w2
    if e.odo_density:
        f = 1.0 / max(dt, ODO_DT_FLOOR)
        return qv * f, qw * f
    return qv, qw


@kernel
def _replay_member(i: int, k0: int, k1: int, lp0: LoopParams, rp: ReplayParams,
                   cs: Constants, st: LoopState, ac: Accumulators, U: Array, DT: Array,
                   Zr: Array, Cr: NDArray[np.int64], keep: bool, out: Replay, bk: Book,
                   ws: Scratch, pfs: PFState, pw: PFScratch, ad: Adaptive | None) -> None:
    """Rows k0 … k1 − 1 of a log for member i: from row k to k + 1, over the interval
    DT[k − k0] (``lp0`` rebuilt for it, :func:`at_dt`), the input U[k − k0] held (wheel rates,
    torques, or (v, ω)), then the readings Zr[k + 1 − k0] (N_SENSORS, READING_WIDTH)
    whose codes Cr[k + 1 − k0] (N_SENSORS,) are READING, through the loop's own filter stages
    (with the adaptive R ``ad``; None: compiled away)."""
    for k in range(k0, k1):
        if not st.alive[i]:
            return
        kk = k - k0
        kb = kk + 1 if keep else -1
        lp = at_dt(lp0, rp, DT[kk])
        a0, a1 = U[kk, 0], U[kk, 1]
        th = st.xh[i, 2]
        if lp.est.odometry:
            _velocity_input(i, lp.est, lp.dt, st, a0, a1)
            rc, v0, w0 = 0, a0, a1
        else:
            rc, v0, w0 = _velocity_filter(i, lp, st, ac, Zr[kk + 1], Cr[kk + 1], a0, a1, a0,
                                          a1, ws, bk, kb, None, ad)
        if rc >= 0:
            if pfs.pp.on:
                u0, u1 = pose_input(lp, st, i, a0, a1, v0, w0)
                rc2, _ = _pf_filter(i, k + 1, lp, cs, st, ac, pfs, pw, Zr[kk + 1], Cr[kk + 1],
                                    u0, u1, ws, bk, kb)
            else:
                rc2, _ = _pose_filter(i, lp, cs, st, ac, Zr[kk + 1], Cr[kk + 1], a0, a1, v0,
                                      w0, ws, bk, kb, None, ad)
            rc = rc2 if rc2 < 0 else max(rc, rc2)
        if keep:
            u0, u1 = pose_input(lp, st, i, a0, a1, v0, w0)
            _process_noise(lp.est, lp.plant, lp.dt, True, th, u0, u1, st.PV[i], ws)
            out.u[i, kb, 0], out.u[i, kb, 1] = u0, u1
            for a in range(3):
                out.x[i, kb, a] = st.xh[i, a]
                for b in range(3):
                    out.P[i, kb, a, b] = st.P[i, a, b]
                    out.Q[i, kb, a, b] = ws.Q[a, b]
            for a in range(2):
                out.V[i, kb, a] = st.Vh[i, a]
                for b in range(2):
                    out.PV[i, kb, a, b] = st.PV[i, a, b]
        _estimate_ok(i, k + 1, st, ac, rc)


@kernel_nogil
def replay_chunk(i0: int, i1: int, k0: int, k1: int, lp: LoopParams, MP: Array,
                 rp: ReplayParams, RP: Array, cs: Constants, st: LoopState, ac: Accumulators,
                 U: Array, DT: Array, Zr: Array, Cr: NDArray[np.int64], keep: bool,
                 out: Replay, bk: Book, pfs: PFState, ad: Adaptive | None) -> None:
    """The estimation stages of run_chunk over rows k0 … k1 of a log, for members i0 … i1 − 1
    with their own numbers MP and RP (candidate noise settings of a fit, or one member), row k
    to k + 1 over the interval DT[k − k0]. ``lp`` has ``replay`` set, so every used reading
    adds to ``ac.loglik``. With ``keep``, row r of the chunk goes to row r of ``out`` and
    ``bk`` (members below their first axis). ``ad``: the adaptive R, or None (off: the replay
    then compiles without it)."""
    ws = _scratch()
    pw = _pf_scratch(pfs.X.shape[1], 4 if lp.est.wheel_input else 2, cs.beams.shape[0])
    for i in range(i0, i1):
        _replay_member(i, k0, k1, member_params(lp, MP, i), replay_params_of(rp, RP, i), cs,
                       st, ac, U, DT, Zr, Cr, keep and i < out.x.shape[0], out, bk, ws, pfs,
                       pw, ad)


# ----------------------------------------------------------------------------------------------
# The stages over a batch, for the step-by-step loop that runs users' Python components
# (sim/engine.py). Each calls, per member, the same stage kernel as run_chunk.

# The stages below take the batch's one Scratch (``new_scratch()``, kept by the engine's Batch),
# which run_chunk allocates per chunk instead.

# columns of the command rows CMD (N, 6) and of the plant rows PS (N, 9)
CMD_COLUMNS = ("v_r", "omega_r", "v_r_dot", "omega_r_dot", "tau_R", "tau_L")
PS_COLUMNS = ("x", "y", "theta", "v", "omega", "v_ground", "omega_ground", "u_L", "u_R")


@kernel_nogil
def stage_errors(i0: int, i1: int, kk: int, lp0: LoopParams, MP: Array, st: LoopState, ref: Array,
                 E: Array) -> None:
    """E (N, 5): (e_D, e_L, e_θ) and the feedback (v, ω) of members i0 … i1 − 1."""
    for i in range(i0, i1):
        lp = member_params(lp0, MP, i)
        E[i, 0], E[i, 1], E[i, 2], E[i, 3], E[i, 4] = _errors(i, kk, lp, st, ref)


@kernel_nogil
def stage_command(i0: int, i1: int, k: int, kk: int, lp0: LoopParams, MP: Array, st: LoopState,
                  ref: Array, kin: object, tq: object, ks: Array, kp: Array, ts: Array,
                  tp: Array, robot: Array, E: Array, CMD: Array, given: bool,
                  torque_here: bool) -> None:
    """CMD (N, 6) = (v_r, ω_r, v̇_r, ω̇_r, τ_R, τ_L). With ``given``, CMD[:, :4] holds a
    Python law's command: it is saturated here; else the kinematic level runs here. With
    ``torque_here`` the torque level runs here (else a Python torque law follows)."""
    for i in range(i0, i1):
        lp = member_params(lp0, MP, i)
        c = lp.control
        t = k * lp.dt
        if given:
            CMD[i, 0], CMD[i, 1] = saturate_command(c, CMD[i, 0], CMD[i, 1])
        else:
            vs_u = st.v_s[i] if c.law == BIOINSPIRED else 0.0
            CMD[i, 0], CMD[i, 1], CMD[i, 2], CMD[i, 3] = kinematic_command(
                c, kin, t, E[i, 0], E[i, 1], E[i, 2], vs_u, E[i, 3], E[i, 4], ref[3, kk],
                ref[4, kk], ref[5, kk], ref[6, kk], ks[i], kp, lp.dt)
        if torque_here:
            CMD[i, 4], CMD[i, 5] = dynamic_command(c, tq, t, CMD[i, 0], CMD[i, 1], CMD[i, 2],
                                                   CMD[i, 3], E[i, 3], E[i, 4], ts[i], tp,
                                                   robot[i if robot.shape[0] > 1 else 0],
                                                   lp.dt)


@kernel_nogil
def stage_torque_limits(i0: int, i1: int, robot: Array, CMD: Array) -> None:
    """A Python torque law's CMD[:, 4:6] saturated at τ_max, as the built-in one's."""
    for i in range(i0, i1):
        tau_max = robot[i if robot.shape[0] > 1 else 0, 4]
        CMD[i, 4], CMD[i, 5] = clip(CMD[i, 4], tau_max), clip(CMD[i, 5], tau_max)


@kernel_nogil
def stage_record(i0: int, i1: int, k: int, kk: int, lp0: LoopParams, MP: Array, st: LoopState,
                 ac: Accumulators, ref: Array, CMD: Array, traj: Array,
                 slot: NDArray[np.int64], stepf: Array, stepok: NDArray[np.uint8],
                 sbuf: Array, ws: Scratch) -> None:
    for i in range(i0, i1):
        lp = member_params(lp0, MP, i)
        if st.alive[i] or slot[i] >= 0:
            _record(i, k, kk, lp, st, ac, ref, CMD[i, 0], CMD[i, 1], CMD[i, 4], CMD[i, 5],
                    traj, slot, stepf, stepok, sbuf, ws)


@kernel_nogil
def stage_model_plant(i0: int, i1: int, kk: int, lp0: LoopParams, MP: Array, st: LoopState,
                      eps: Array, pf: Array, CMD: Array, PS: Array) -> None:
    """PS (N, 9): the model plant's next state of the living members (PS_COLUMNS)."""
    for i in range(i0, i1):
        lp = member_params(lp0, MP, i)
        if st.alive[i]:
            (PS[i, 0], PS[i, 1], PS[i, 2], PS[i, 3], PS[i, 4], PS[i, 5], PS[i, 6], PS[i, 7],
             PS[i, 8]) = _model_plant(i, kk, lp, st, eps, pf, CMD[i, 0], CMD[i, 1], CMD[i, 4],
                                      CMD[i, 5])


@kernel_nogil
def stage_accept(i0: int, i1: int, step: int, lp0: LoopParams, MP: Array, cs: Constants,
                 st: LoopState, E: Array, PS: Array) -> None:
    for i in range(i0, i1):
        lp = member_params(lp0, MP, i)
        if st.alive[i]:
            _accept(i, step, lp, cs, st, E[i, 0], PS[i, 0], PS[i, 1], PS[i, 2], PS[i, 3],
                    PS[i, 4], PS[i, 5], PS[i, 6])


@kernel_nogil
def stage_measure(i0: int, i1: int, step: int, kk: int, lp0: LoopParams, MP: Array, cs: Constants,
                  st: LoopState, ac: Accumulators, eps: Array, feps: Array, Zm: Array,
                  code: NDArray[np.int64], rho: Array, rho_given: bool,
                  ws: Scratch) -> None:
    """Zm (N, 6, 16), code (N, 6): every sensor's reading at ``step`` (see _measure_all);
    rho (N, B): a user plant's true ranges when ``rho_given``."""
    for i in range(i0, i1):
        lp = member_params(lp0, MP, i)
        if st.alive[i]:
            _measure_all(i, step, kk, lp, cs, st, ac, eps, feps, Zm[i], code[i], ws, rho,
                         rho_given)
        else:
            code[i, :] = NOT_DUE


@kernel_nogil
def stage_velocity(i0: int, i1: int, lp0: LoopParams, MP: Array, st: LoopState, ac: Accumulators,
                   Zm: Array, code: NDArray[np.int64], CMD: Array, PS: Array,
                   VO: Array, ws: Scratch, bk: Book | None, dx: Detector,
                   ad: Adaptive) -> None:
    """VO (N, 3): the velocity level's code and V̂ before the step (see _velocity_filter;
    the fault detector ``dx`` and the adaptive R ``ad`` run when they are on)."""
    for i in range(i0, i1):
        lp = member_params(lp0, MP, i)
        if st.alive[i]:
            rc, VO[i, 1], VO[i, 2] = _velocity_filter(i, lp, st, ac, Zm[i], code[i], PS[i, 7],
                                                      PS[i, 8], CMD[i, 4], CMD[i, 5], ws,
                                                      bk, -1, dx, ad)
            VO[i, 0] = rc


@kernel_nogil
def stage_pose(i0: int, i1: int, step: int, lp0: LoopParams, MP: Array, cs: Constants,
               st: LoopState, ac: Accumulators, Zm: Array, code: NDArray[np.int64], PS: Array,
               VO: Array, PO: Array, ws: Scratch, bk: Book, pfs: PFState,
               pw: PFScratch, dx: Detector, ad: Adaptive) -> None:
    """PO (N, 2): the pose level's code and NIS (see _pose_filter; the fault detector ``dx``
    and the adaptive R ``ad`` run when they are on)."""
    for i in range(i0, i1):
        lp = member_params(lp0, MP, i)
        if st.alive[i] and VO[i, 0] >= 0:
            if pfs.pp.on:
                u0, u1 = pose_input(lp, st, i, PS[i, 7], PS[i, 8], VO[i, 1], VO[i, 2])
                rc, PO[i, 1] = _pf_filter(i, step, lp, cs, st, ac, pfs, pw, Zm[i], code[i], u0,
                                          u1, ws, bk, -1)
            else:
                rc, PO[i, 1] = _pose_filter(i, lp, cs, st, ac, Zm[i], code[i], PS[i, 7],
                                            PS[i, 8], VO[i, 1], VO[i, 2], ws, bk, -1, dx, ad)
            PO[i, 0] = rc


@kernel_nogil
def stage_pose_input(i0: int, i1: int, lp0: LoopParams, MP: Array, st: LoopState, PS: Array,
                     VO: Array, U: Array) -> None:
    """U (N, 2): the pose filter's input (see pose_input)."""
    for i in range(i0, i1):
        lp = member_params(lp0, MP, i)
        U[i, 0], U[i, 1] = pose_input(lp, st, i, PS[i, 7], PS[i, 8], VO[i, 1], VO[i, 2])


@kernel_nogil
def stage_end(i0: int, i1: int, step: int, kk: int, st: LoopState, ac: Accumulators,
              VO: Array, PO: Array, stepf: Array, stepok: NDArray[np.uint8]) -> None:
    for i in range(i0, i1):
        if st.alive[i]:
            rc = int(VO[i, 0])
            if rc >= 0:
                rc2 = int(PO[i, 0])
                rc = rc2 if rc2 < 0 else max(rc, rc2)
            _estimate_end(i, step, kk, st, ac, rc, PO[i, 1], stepf, stepok)


# ----------------------------------------------------------------------------------------------
# The smoothers, on what the replay stored: the pose filter's own model (its motion kernel and
# Jacobian, the additive Q of each predict) run backwards.


@kernel
def _gain_update(xk: Array, Pk: Array, m: Array, Pm: Array, C: Array, xs1: Array, Ps1: Array,
                 xs: Array, Ps: Array, w: Scratch) -> bool:
    """The RTS backward step from the predicted (m, Pm) and the cross-covariance C (3, 3):
    G = C Pm⁻¹, x_s = x_k + G (x_s,k+1 − m), P_s = P_k + G (P_s,k+1 − Pm) Gᵀ (θ residual
    wrapped). False if Pm is not positive definite."""
    if not cholesky(Pm, 3, w.L):
        return False
    inverse_from_cholesky(w.L, 3, w.SI, w.T)
    G = w.K
    for a in range(3):
        for b in range(3):
            acc = 0.0
            for c in range(3):
                acc += C[a, c] * w.SI[c, b]
            G[a, b] = acc
    d = w.e
    for a in range(3):
        d[a] = xs1[a] - m[a]
    d[2] = wrap(d[2])
    for a in range(3):
        acc = 0.0
        for c in range(3):
            acc += G[a, c] * d[c]
        xs[a] = xk[a] + acc
    xs[2] = wrap(xs[2])
    D = w.A
    for a in range(3):
        for b in range(3):
            D[a, b] = Ps1[a, b] - Pm[a, b]
    for a in range(3):
        for b in range(3):
            acc = 0.0
            for c in range(3):
                for e in range(3):
                    acc += G[a, c] * D[c, e] * G[b, e]
            Ps[a, b] = Pk[a, b] + acc
    for a in range(3):
        for b in range(a + 1, 3):
            Ps[a, b] = Ps[b, a] = 0.5 * (Ps[a, b] + Ps[b, a])
    return True


@kernel
def _smooth_step(lp: LoopParams, cs: Constants, xk: Array, Pk: Array, u0: float, u1: float,
                 Q: Array, xs1: Array, Ps1: Array, xs: Array, Ps: Array, w: Scratch) -> bool:
    """One backward step of the pose smoother: the unscented RTS smoother (Särkkä 2008, eq. 14)
    after the UKF, the extended RTS (Särkkä 2013, Alg. 9.1) after the EKF, on the predict of
    row k to k + 1 (input u, additive Q)."""
    est = lp.est
    pl = lp.plant
    m, Pm, C = w.zhat, w.B, w.C
    if est.ekf:
        _motion_jacobian(lp.plant, lp.est.wheel_input, lp.dt, xk, u0, u1, w.F, w.G)
        w.T[4, 0], w.T[4, 1], w.T[4, 2] = xk[0], xk[1], xk[2]
        motion(est.model, w.T, 4, 0, u0, u1, pl.l, pl.r, lp.dt, w.T, 0)
        m[0], m[1], m[2] = w.T[0, 0], w.T[0, 1], wrap(w.T[0, 2])
        F = w.F
        for a in range(3):
            for b in range(3):
                acc = 0.0
                for c in range(3):
                    acc += Pk[a, c] * F[b, c]
                C[a, b] = acc  # P Fᵀ
        for a in range(3):
            for b in range(3):
                acc = 0.0
                for c in range(3):
                    acc += F[a, c] * C[c, b]
                Pm[a, b] = acc + Q[a, b]
    else:
        W = cs.W
        X, Y, D, DX = w.X, w.Y, w.D, w.DX
        if merwe_points(xk, Pk, 3, est.c3, w.L, w.A, X) < 0:
            return False
        for p in range(7):
            motion(est.model, X, p, 0, u0, u1, pl.l, pl.r, lp.dt, Y, p)
        points_mean(Y, 7, 3, W[0], w.ang3, m, False)
        residuals(Y, 7, 3, m, w.ang3, D)
        residuals(X, 7, 3, xk, w.ang3, DX)
        for a in range(3):
            for b in range(3):
                acc = 0.0
                acx = 0.0
                for p in range(7):
                    acc += W[1, p] * D[p, a] * D[p, b]
                    acx += W[1, p] * DX[p, a] * D[p, b]
                Pm[a, b] = acc + Q[a, b]
                C[a, b] = acx
    return _gain_update(xk, Pk, m, Pm, C, xs1, Ps1, xs, Ps, w)


@kernel
def _smooth_velocity(V: Array, PV: Array, tau: Array, k: int, bv: Array, QV: Array,
                     Vs1: Array, PVs1: Array, Vs: Array, PVs: Array, w: Scratch) -> None:
    """The RTS step (Rauch, Tung and Striebel 1965) of the KF on V, V' = V + dt M⁻¹B̄ τ, F = I:
    P⁻ = P_V,k + Q_V, G = P_V,k (P⁻)⁻¹."""
    for a in range(2):
        for b in range(2):
            w.B[a, b] = PV[k, a, b] + QV[a, b]
    cholesky(w.B, 2, w.L)
    inverse_from_cholesky(w.L, 2, w.SI, w.T)
    for a in range(2):
        for b in range(2):
            w.K[a, b] = PV[k, a, 0] * w.SI[0, b] + PV[k, a, 1] * w.SI[1, b]
    for a in range(2):
        w.e[a] = Vs1[a] - (V[k, a] + bv[a, 0] * tau[k, 0] + bv[a, 1] * tau[k, 1])
    for a in range(2):
        Vs[a] = V[k, a] + w.K[a, 0] * w.e[0] + w.K[a, 1] * w.e[1]
        for b in range(2):
            acc = 0.0
            for c in range(2):
                for d in range(2):
                    acc += w.K[a, c] * (PVs1[c, d] - w.B[c, d]) * w.K[b, d]
            PVs[a, b] = PV[k, a, b] + acc


@allocating_kernel
def smooth_run(lp: LoopParams, rp: ReplayParams, cs: Constants, x: Array, P: Array,
               u: Array, Q: Array, V: Array, PV: Array, tau: Array, DT: Array, xs: Array,
               Ps: Array, Vs: Array, PVs: Array) -> int:
    """The smoothers over one member's replay, T + 1 rows: the pose smoother on x, P (T+1, 3[,
    3]) with the inputs u and process noise Q of each row's predict, and in dynamic mode the
    RTS of the KF on V (V, PV, the torques tau (T, 2)) into xs, Ps, Vs, PVs; row k to k + 1
    over the interval DT[k] (:func:`at_dt`). Returns the first row it could not smooth from
    (its posterior kept), or −1."""
    ws = _scratch()
    T1 = x.shape[0]
    bad = -1
    for a in range(3):
        xs[T1 - 1, a] = x[T1 - 1, a]
        for b in range(3):
            Ps[T1 - 1, a, b] = P[T1 - 1, a, b]
    for k in range(T1 - 2, -1, -1):
        ok = _smooth_step(at_dt(lp, rp, DT[k]), cs, x[k], P[k], u[k + 1, 0], u[k + 1, 1],
                          Q[k + 1], xs[k + 1], Ps[k + 1], xs[k], Ps[k], ws)
        if not ok:
            bad = k if bad < 0 else bad
            for a in range(3):
                xs[k, a] = x[k, a]
                for b in range(3):
                    Ps[k, a, b] = P[k, a, b]
    if not lp.est.wheel_input and not lp.est.odometry:
        bv = np.zeros((2, 2))
        QV = np.zeros((2, 2))
        for a in range(2):
            Vs[T1 - 1, a] = V[T1 - 1, a]
            for b in range(2):
                PVs[T1 - 1, a, b] = PV[T1 - 1, a, b]
        for k in range(T1 - 2, -1, -1):
            est = at_dt(lp, rp, DT[k]).est
            bv[0, 0], bv[0, 1], bv[1, 0], bv[1, 1] = est.bv00, est.bv01, est.bv10, est.bv11
            QV[0, 0], QV[0, 1], QV[1, 0], QV[1, 1] = est.qv00, est.qv01, est.qv01, est.qv11
            _smooth_velocity(V, PV, tau, k, bv, QV, Vs[k + 1], PVs[k + 1], Vs[k], PVs[k], ws)
    return bad
