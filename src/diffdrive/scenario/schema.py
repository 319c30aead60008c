"""The scenario schema: every key a scenario file may hold, with its type and range.

The format is documented, with a commented example, in ``docs/scenario.md``.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from diffdrive.plants import mujoco_missing
from diffdrive.plants.mjcf import options_from
from diffdrive.sensors.kernels import SENSOR_KINDS

Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
Vec2 = tuple[Finite, Finite]
Vec3 = tuple[Finite, Finite, Finite]
NonNeg3 = tuple[NonNegative, NonNegative, NonNegative]
Probability = Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)]

# Values that pass the type check but cannot run: every length, angle, speed, rate, gain and σ
# (SI units) has |value| ≤ LIMIT, a thousand times the engine's divergence bound (1e6 m,
# 1e6 m/s), so a start past that bound still runs (and diverges) while squares and products of
# them stay far from float overflow. The table is in docs/scenario.md ("Limits").
LIMIT = 1e9
Bounded = Annotated[float, Field(ge=-LIMIT, le=LIMIT, allow_inf_nan=False)]
BoundedPositive = Annotated[float, Field(gt=0.0, le=LIMIT, allow_inf_nan=False)]
BoundedNonNegative = Annotated[float, Field(ge=0.0, le=LIMIT, allow_inf_nan=False)]
Point = tuple[Bounded, Bounded]
Pose = tuple[Bounded, Bounded, Bounded]
Spread3 = tuple[BoundedNonNegative, BoundedNonNegative, BoundedNonNegative]
# mass, inertia, half-track, wheel radius: the plant divides by m r and I r
Physical = Annotated[float, Field(ge=1e-6, le=LIMIT, allow_inf_nan=False)]
# steps of a run, and of a sensor's period: whole numbers a float holds exactly
MAX_STEPS = 2**53
# a user component's parameters (diffdrive.components), by name
ComponentParams = dict[str, Bounded]


def component_name(value: str, builtins: tuple[str, ...], slot: str) -> str:
    """A built-in's name, or a user component the loop can load (``"module:attribute"`` or a
    registered entry point): resolved and dry-called here, so that a bad reference fails at
    load time with one line."""
    if value in builtins:
        return value
    from diffdrive.components import ComponentError, UntrustedCode, check_law, resolve

    try:
        comp = resolve(value, slot)
        if slot in ("kinematic", "dynamic"):
            import numpy as np

            check_law(comp, comp.parameter_vector({}, slot),
                      np.array([10.0, 1.0, 0.25, 0.05, 100.0]))
    except UntrustedCode as exc:  # says itself what to do
        raise ValueError(str(exc)) from None
    except ComponentError as exc:
        raise ValueError(f"{value!r}: {exc} (expected one of {list(builtins)}, or a component "
                         "'module:attribute')") from None
    return value


class Strict(BaseModel):
    """Base: unknown keys are errors, values are validated on assignment too."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class TimeWindow(Strict):
    """[t_start, t_end) in seconds, with t_end after t_start."""

    t_start: NonNegative
    t_end: NonNegative

    @model_validator(mode="after")
    def _ordered(self) -> TimeWindow:
        if self.t_end <= self.t_start:
            raise ValueError(f"t_end ({self.t_end}) must come after t_start ({self.t_start})")
        return self


class SlipEpisode(TimeWindow):
    """Extra slip in [t_start, t_end): the wheel's ground speed is scaled by 1 − fraction."""

    fraction: Probability
    wheel: Literal["left", "right", "both"] = "both"


class StuckWheel(TimeWindow):
    """A wheel that does not turn in [t_start, t_end): the robot pivots about it."""

    wheel: Literal["left", "right"]


class Kidnap(Strict):
    """The kidnapped robot: at the first step k with t_k ≥ t the true pose is moved by
    (dx, dy) [m] in the world frame and its heading by dtheta [rad], the filters told nothing
    (docs/step.md, step 7)."""

    t: NonNegative
    dx: Bounded
    dy: Bounded
    dtheta: Bounded = 0.0


class PlantFaults(Strict):
    slip: list[SlipEpisode] = []
    stuck: list[StuckWheel] = []
    kidnap: list[Kidnap] = []


class MujocoConfig(Strict):
    """The ``[robot.mujoco]`` table: the physics plant's settings (docs/model.md, "The MuJoCo
    plant"). A key left unset takes the robot preset's MuJoCo form (plants/mjcf.py)."""

    timestep: BoundedPositive | None = None
    body: Literal["planar", "free"] | None = None
    casters: bool | None = None
    caster_clearance: BoundedNonNegative | None = None
    wheel: Literal["sphere", "cylinder"] | None = None
    wheel_mass: BoundedPositive | None = None
    friction: tuple[BoundedNonNegative, BoundedNonNegative, BoundedNonNegative] | None = None
    solref: tuple[BoundedPositive, BoundedPositive] | None = None
    solimp: tuple[Probability, Probability, BoundedPositive, Probability,
                  BoundedPositive] | None = None
    cone: Literal["elliptic", "pyramidal"] | None = None
    impratio: BoundedPositive | None = None
    integrator: Literal["Euler", "implicit", "implicitfast", "RK4"] | None = None
    iterations: Annotated[int, Field(ge=1, le=10_000)] | None = None
    tolerance: BoundedNonNegative | None = None
    com_height: Bounded | None = None
    com_offset: Bounded | None = None
    motor: Literal["ideal", "dc"] | None = None
    stall_torque: BoundedPositive | None = None
    no_load_speed: BoundedPositive | None = None
    servo_gain: BoundedPositive | None = None
    mjcf: str | None = None
    joints: tuple[str, str] | None = None
    actuators: tuple[str, str] | None = None
    chassis_body: str | None = None
    threads: Annotated[int, Field(ge=1, le=4096)] | None = None


class VelocityNoise(Strict):
    """The noise of logged (v, ω) inputs (robot.inputs = "velocity"), held over each interval:
    constant σ_v [m/s], σ_ω [rad/s], and the velocity-proportional variances of the odometry
    motion model (Thrun, Burgard & Fox 2005, §5.4): var(v) = σ_v² + α₁v² + α₂ω²,
    var(ω) = σ_ω² + α₃v² + α₄ω² (α₁, α₄ dimensionless; α₂ [m²/rad²], α₃ [rad²/m²]).

    ``form``: "discrete" (these are the variances of each held value, whatever the interval:
    the textbook's and FilterPy users' form) or "continuous" (they are white-noise densities:
    σ_v [m/√s], σ_ω [rad/√s], the α's times 1 s; a value held for Δt has them / Δt, so the
    pose's variance grows in proportion to the time driven, docs/model.md)."""

    form: Literal["discrete", "continuous"] = "discrete"
    sigma_v: BoundedNonNegative = 0.05
    sigma_omega: BoundedNonNegative = 0.05
    alpha1: BoundedNonNegative = 0.0
    alpha2: BoundedNonNegative = 0.0
    alpha3: BoundedNonNegative = 0.0
    alpha4: BoundedNonNegative = 0.0


class RobotConfig(Strict):
    preset: Literal["xu2020", "ucla-pset", "turtlebot3-burger", "irobot-create"] = "xu2020"
    # MuJoCo's settings when plant = "mujoco"
    mujoco: MujocoConfig = MujocoConfig()
    # Overrides of the preset's parameters; None keeps the preset's value.
    m: Physical | None = None
    I: Physical | None = None
    l: Physical | None = None
    r: Physical | None = None
    wheel_rate_max: BoundedPositive | None = None
    tau_max: BoundedPositive | None = None
    initial_pose: Pose = (0.0, 0.0, 0.0)
    initial_velocity: Point = (0.0, 0.0)
    # Standard deviation of the true initial pose about initial_pose, for Monte Carlo runs.
    initial_pose_std: Spread3 = (0.0, 0.0, 0.0)
    mode: Literal["dynamic", "kinematic"] = "dynamic"
    integrator: Literal["auto", "rk4", "exact"] = "auto"
    # Disturbances: τ_d per wheel [N m] (dynamic mode), and wheel slip as a fraction of each
    # wheel's ground speed, drawn per wheel and per step.
    torque_noise_std: BoundedNonNegative = 0.0
    slip_std: BoundedNonNegative = 0.0
    # Motor noise on the wheel rates [rad/s] per wheel and step (kinematic mode): the wheels turn
    # at (u + w_m)(1 + w_s) for a command u (the problem set's process noise).
    wheel_rate_noise_std: BoundedNonNegative = 0.0
    faults: PlantFaults = PlantFaults()
    # What drives the pose: "commands" (the mode's wheel rates or torques), or "velocity": the
    # odometry's (v, ω), held over each interval, through the Euler unicycle (logs only:
    # `estimate`, `fit`; docs/logs.md, "Velocity inputs"). Needs mode = "kinematic".
    inputs: Literal["commands", "velocity"] = "commands"
    # the velocity inputs' noise: var(v) = σ_v² + α₁v² + α₂ω², var(ω) = σ_ω² + α₃v² + α₄ω²
    velocity_noise: VelocityNoise = VelocityNoise()
    # "model": the project's own plant; "mujoco": MuJoCo's physics under the same loop
    # ([robot.mujoco]); or a user's plant component (diffdrive.components)
    plant: str = "model"
    plant_params: ComponentParams = {}

    @field_validator("plant")
    @classmethod
    def _plant(cls, v: str) -> str:
        return component_name(v, ("model", "mujoco"), "plant")

    @model_validator(mode="after")
    def _physics(self) -> RobotConfig:
        if self.inputs == "velocity" and self.mode != "kinematic":
            raise ValueError(f"inputs = \"velocity\" with mode = \"{self.mode}\": the logged "
                             "(v, ω) drive the pose directly, with no torque dynamics; expected "
                             "mode = \"kinematic\"")
        if self.plant == "mujoco":
            missing = mujoco_missing()
            if missing:
                raise ValueError(missing.removeprefix("robot."))
        if self.plant == "mujoco" and self.slip_std > 0.0:
            raise ValueError(f"slip_std = {self.slip_std} has no meaning on plant = \"mujoco\": "
                             "the slip comes from friction; expected 0 (set mujoco.friction or "
                             "a slip episode)")
        return self


class LineReference(Strict):
    kind: Literal["line"] = "line"
    start: Point = (0.0, 0.0)
    heading: Bounded = 0.0
    speed: BoundedPositive = 1.0


def _finite_jerk(size: float, rate: float, keys: str) -> None:
    """A periodic reference of amplitude ``size`` [m] at angular rate ``rate`` [rad/s] has
    derivatives up to size·rate³ (its jerk, which the loop's feedforward uses): each must be a
    float, or the run would stop on an overflow."""
    try:
        jerk = size * rate ** 3
    except OverflowError:
        jerk = math.inf
    if not (math.isfinite(rate) and math.isfinite(jerk)):
        raise ValueError(f"{keys}: the reference's angular rate {rate:.3g} rad/s gives a jerk "
                         f"beyond a float's range; expected a slower or larger reference")


class CircleReference(Strict):
    kind: Literal["circle"] = "circle"
    center: Point = (0.0, 0.0)
    radius: BoundedPositive = 2.0
    speed: BoundedPositive = 1.0
    phase: Bounded = 0.0
    clockwise: bool = False

    @model_validator(mode="after")
    def _representable(self) -> CircleReference:
        _finite_jerk(self.radius, self.speed / self.radius,
                     f"reference.radius = {self.radius!r} with reference.speed = {self.speed!r}")
        return self


class Figure8Reference(Strict):
    kind: Literal["figure8"] = "figure8"
    center: Point = (0.0, 0.0)
    a: BoundedPositive = 3.0
    b: BoundedPositive = 3.0
    period: BoundedPositive = 30.0

    @model_validator(mode="after")
    def _representable(self) -> Figure8Reference:
        _finite_jerk(4.0 * max(self.a, self.b), 2.0 * math.pi / self.period,
                     f"reference.period = {self.period!r}")
        return self


class WaypointReference(Strict):
    kind: Literal["waypoints"] = "waypoints"
    points: list[Point] = Field(min_length=2)
    speed: BoundedPositive = 1.0

    @model_validator(mode="after")
    def _moving(self) -> WaypointReference:
        for a, b in zip(self.points, self.points[1:], strict=False):
            if a == b:
                raise ValueError(f"points: consecutive waypoints must differ, {list(a)} repeats")
        from diffdrive.references import Waypoints

        if Waypoints(self.points, self.speed).min_speed <= 1e-6:
            raise ValueError("points: the spline through these waypoints stops (v_d = 0), and "
                             "backstepping needs v_d > 0")
        return self


class WheelRateReference(Strict):
    """An open-loop wheel-rate programme (the problem set's spiral): rates piecewise linear in
    time through (times, left, right), held beyond the last time. The reference path is the
    noise-free motion under those rates from ``robot.initial_pose``."""

    kind: Literal["wheel_rates"] = "wheel_rates"
    times: list[NonNegative] = Field(default=[0.0, 10.0], min_length=1)
    left: list[Bounded] = Field(default=[0.0, 4.75], min_length=1)
    right: list[Bounded] = Field(default=[5.0, 5.0], min_length=1)

    @model_validator(mode="after")
    def _table(self) -> WheelRateReference:
        n = len(self.times)
        if len(self.left) != n or len(self.right) != n:
            raise ValueError(f"times, left and right must have the same length, got {n}, "
                             f"{len(self.left)} and {len(self.right)}")
        for a, b in zip(self.times, self.times[1:], strict=False):
            if b <= a:
                raise ValueError(f"times must increase, {b} follows {a}")
        return self


class CustomReference(Strict):
    """A user's reference component: ``function`` is ``"module:attribute"`` (or a registered
    name) of a factory that returns t (T,) → (x_d, y_d, θ_d, v_d, ω_d, v̇_d, ω̇_d)."""

    kind: Literal["custom"] = "custom"
    function: str
    params: ComponentParams = {}

    @field_validator("function")
    @classmethod
    def _function(cls, v: str) -> str:
        return component_name(v, (), "reference")


ReferenceConfig = Annotated[
    LineReference | CircleReference | Figure8Reference | WaypointReference
    | WheelRateReference | CustomReference,
    Field(discriminator="kind"),
]


KINEMATIC_LAWS = ("bioinspired", "backstepping", "feedforward")
DYNAMIC_LAWS = ("torque", "none")


class ControllerConfig(Strict):
    # "feedforward" is open loop: (v_r, ω_r) = (v_d, ω_d), no feedback; or a user's law
    # ("module:attribute", diffdrive.components) with its parameters in [controller.params]
    kinematic: str = "bioinspired"
    dynamic: str = "torque"
    params: ComponentParams = {}
    dynamic_params: ComponentParams = {}
    C1: Bounded = 5.0
    C2: Bounded = 5.0
    C3: Bounded = 2.0
    A: BoundedPositive = 5.0
    B: BoundedPositive = 3.0
    D: BoundedPositive = 3.0
    C4: BoundedPositive = 5.0
    C5: BoundedPositive = 5.0
    # Optional saturation of the kinematic command; None for none.
    v_max: BoundedPositive | None = None
    omega_max: BoundedPositive | None = None

    @field_validator("kinematic")
    @classmethod
    def _kinematic(cls, v: str) -> str:
        return component_name(v, KINEMATIC_LAWS, "kinematic")

    @field_validator("dynamic")
    @classmethod
    def _dynamic(cls, v: str) -> str:
        return component_name(v, DYNAMIC_LAWS, "dynamic")

    @model_validator(mode="after")
    def _law_params(self) -> ControllerConfig:
        from diffdrive.components import ComponentError, resolve

        for name, builtins, slot, params, key in (
                (self.kinematic, KINEMATIC_LAWS, "kinematic", self.params, "params"),
                (self.dynamic, DYNAMIC_LAWS, "dynamic", self.dynamic_params, "dynamic_params")):
            if name in builtins:
                continue  # theory_warnings says that the params are unused
            try:
                resolve(name, slot).parameter_vector(dict(params), key)
            except ComponentError as exc:
                raise ValueError(str(exc)) from None
        return self


Rate = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]


class SensorFaults(Strict):
    """Faults of one sensor, drawn per member and per due measurement."""

    # a due measurement is lost with this probability
    dropout_prob: Probability = 0.0
    # a burst of lost measurements starts with this probability per step, and lasts
    # burst_mean_steps on average (geometric lengths)
    burst_prob: Probability = 0.0
    burst_mean_steps: Annotated[float, Field(ge=1.0, allow_inf_nan=False)] = 10.0
    # an outlier replaces the noise with a spike of this size: "fixed" is outlier_size in a
    # random direction (position only, for the pose sensor); "student_t" is outlier_size times
    # Student-t(3) noise per component
    outlier_prob: Probability = 0.0
    outlier_size: BoundedNonNegative = 1.0
    outlier_kind: Literal["fixed", "student_t"] = "fixed"


class EncoderConfig(Strict):
    """Wheel encoders, reported as body velocity (v, ω); they feed the KF on V."""

    enabled: bool = True
    simulate_noise: bool = True
    sigma_v: BoundedNonNegative = 0.02
    sigma_omega: BoundedNonNegative = 0.02
    rate_hz: Rate | None = None  # None: every step
    faults: SensorFaults = SensorFaults()


class WheelRateConfig(Strict):
    """Wheel-rate encoders (φ̇_L, φ̇_R) [rad/s]; they feed the KF on V."""

    enabled: bool = False
    simulate_noise: bool = True
    sigma: BoundedNonNegative = 0.05
    rate_hz: Rate | None = None
    faults: SensorFaults = SensorFaults()


class GyroConfig(Strict):
    """A rate gyro on the body's ground yaw rate (slip included); it feeds the KF on V.
    ``bias`` is a constant offset of the reading that the filter does not know."""

    enabled: bool = False
    simulate_noise: bool = True
    sigma: BoundedNonNegative = 0.01
    bias: Bounded = 0.0
    rate_hz: Rate | None = None
    faults: SensorFaults = SensorFaults()


class PoseSensorConfig(Strict):
    """A GPS-like pose sensor (x, y, θ)."""

    enabled: bool = True
    simulate_noise: bool = True
    sigma_xy: BoundedNonNegative = 0.05
    sigma_theta: BoundedNonNegative = 0.02
    rate_hz: Rate | None = None
    faults: SensorFaults = SensorFaults()


class HeadingSensorConfig(Strict):
    """An IMU absolute bearing; σ = 0.1° by default (the problem set's IMU)."""

    enabled: bool = False
    simulate_noise: bool = True
    sigma: BoundedNonNegative = math.radians(0.1)
    rate_hz: Rate | None = None
    faults: SensorFaults = SensorFaults()


class RangeFinderConfig(Strict):
    """Laser range finders at the robot's centre on the arena's walls; σ(ρ) = hypot(sigma_abs,
    sigma_rel ρ). Beams at or beyond max_range report max_range and are not used."""

    enabled: bool = False
    simulate_noise: bool = True
    mount_angles: list[Bounded] = Field(default=[0.0, -math.pi / 2], min_length=1, max_length=8)
    sigma_abs: BoundedNonNegative = 0.001
    sigma_rel: BoundedNonNegative = 0.03
    max_range: Annotated[float, Field(gt=0.0)] = math.inf
    rate_hz: Rate | None = None
    faults: SensorFaults = SensorFaults()


# the largest landmark id a map may use (the loop looks landmarks up by id)
MAX_LANDMARK_ID = 1_000_000


class LandmarkSensorConfig(Strict):
    """A camera reading range and bearing to landmarks known by id (UTIAS MRCLAM's robots):
    z = (range_scale ρ + range_bias, β + bearing_offset), (ρ, β) from the camera at ``mount``
    (x, y) [m] in the robot's frame, σ's hypot(sigma_range, sigma_range_rel ρ) [m] and
    sigma_bearing [rad]. It sees the
    landmarks within max_range and a field of view ``fov`` (full angle) [rad], at most
    LANDMARK_SLOTS per step in simulation. The map: ``map`` = [[id, x, y], ...] inline (ids
    whole numbers ≥ 0), or ``map_file``, a CSV (id, x, y[, σ]) beside the scenario file; a
    reading of an id not in the map is skipped and counted."""

    enabled: bool = False
    simulate_noise: bool = True
    sigma_range: BoundedNonNegative = 0.15
    sigma_bearing: BoundedNonNegative = 0.05
    # σ_r(ρ) = hypot(sigma_range, sigma_range_rel ρ): the range's error grows with the range
    sigma_range_rel: BoundedNonNegative = 0.0
    range_bias: Bounded = 0.0
    range_scale: Annotated[float, Field(gt=0.0, le=1e3)] = 1.0
    bearing_offset: Bounded = 0.0
    mount: Point = (0.0, 0.0)
    max_range: Annotated[float, Field(gt=0.0)] = math.inf
    fov: Annotated[float, Field(gt=0.0, le=2.0 * math.pi)] = 2.0 * math.pi
    map: list[Annotated[list[Bounded], Field(min_length=3, max_length=4)]] = []
    map_file: str | None = None  # inlined into ``map`` by the loader
    rate_hz: Rate | None = None
    faults: SensorFaults = SensorFaults()

    @model_validator(mode="after")
    def _map(self) -> LandmarkSensorConfig:
        seen: set[int] = set()
        for k, row in enumerate(self.map):
            i = row[0]
            if i != int(i) or not 0 <= i <= MAX_LANDMARK_ID:
                raise ValueError(f"map[{k}]: id {i:g} must be a whole number in "
                                 f"[0, {MAX_LANDMARK_ID}]")
            if int(i) in seen:
                raise ValueError(f"map[{k}]: id {int(i)} appears twice")
            seen.add(int(i))
        if self.enabled and not self.map:
            raise ValueError("map is empty: expected [[id, x, y], ...] or map_file")
        return self


# the order in which sensors are measured, updated and laid out in the random rows


class SensorsConfig(Strict):
    encoders: EncoderConfig = EncoderConfig()
    wheel_rates: WheelRateConfig = WheelRateConfig()
    gyro: GyroConfig = GyroConfig()
    pose: PoseSensorConfig = PoseSensorConfig()
    heading: HeadingSensorConfig = HeadingSensorConfig()
    ranges: RangeFinderConfig = RangeFinderConfig()
    landmarks: LandmarkSensorConfig = LandmarkSensorConfig()

    @model_validator(mode="after")
    def _keys_of_a_sensor_left_off(self) -> SensorsConfig:
        # A sensor that is off by default ignores its keys: setting them without saying
        # `enabled` is almost always a forgotten `enabled = true`, which would pass silently.
        for name in SENSOR_KINDS:
            sub = getattr(self, name)
            given = sorted(sub.model_fields_set - {"enabled"})
            if not sub.enabled and "enabled" not in sub.model_fields_set and given:
                value = getattr(sub, given[0])
                shown = " = {…}" if isinstance(value, BaseModel) else f" = {value!r}"
                raise ValueError(
                    f"sensors.{name}.{given[0]}{shown} is set for a sensor that is off by "
                    f"default, so it would be ignored: expected sensors.{name}.enabled = true "
                    "(or = false to keep it off)")
        return self


class PFConfig(Strict):
    """[estimation.pf]: augmented MCL for pose_filter = "pf" (Thrun, Burgard & Fox 2005,
    Table 8.3): w_slow, w_fast are exponential averages, at rates alpha_slow ≪ alpha_fast, of
    the particles' mean likelihood of each step's readings, and after a step with
    w_fast < w_slow each particle is replaced with probability 1 − w_fast/w_slow by one drawn
    from the readings (docs/step.md, "Augmented MCL"). Both 0 (the default): off."""

    alpha_slow: Annotated[float, Field(ge=0.0, lt=1.0)] = 0.0
    alpha_fast: Annotated[float, Field(ge=0.0, lt=1.0)] = 0.0

    @model_validator(mode="after")
    def _rates(self) -> PFConfig:
        a_s, a_f = self.alpha_slow, self.alpha_fast
        if (a_s == 0.0) != (a_f == 0.0) or a_s >= a_f > 0.0:
            raise ValueError(f"alpha_slow = {a_s!r}, alpha_fast = {a_f!r}: expected "
                             "0 < alpha_slow < alpha_fast < 1 (augmented MCL on), or both 0 "
                             "(off)")
        return self

    @property
    def augmented(self) -> bool:
        return self.alpha_fast > 0.0


class DetectConfig(Strict):
    """[estimation.detect]: fault detection on the built-in filters' innovations, Page's (1954)
    two-sided CUSUM on each normalised component (docs/step.md, "Fault detection")."""

    enabled: bool = False
    # k: the drift subtracted per reading, half the shift [σ] the test is tuned for
    drift: Annotated[float, Field(ge=0.0, le=1e3, allow_inf_nan=False)] = 0.5
    # h: an alarm when a statistic exceeds it (20 with k = 0.5: ARL₀ ≈ 3e9 readings)
    threshold: Annotated[float, Field(gt=0.0, le=1e6, allow_inf_nan=False)] = 20.0
    # c: the normalised innovation is clipped to ±c, so that one outlier adds at most c − k
    clip: Annotated[float, Field(gt=0.0)] = 5.0
    # on a stuck wheel, the velocity filter lets that wheel's rate free until the CUSUM drains
    switch: bool = False

    @model_validator(mode="after")
    def _grows(self) -> DetectConfig:
        given = sorted(self.model_fields_set - {"enabled"})
        if not self.enabled and "enabled" not in self.model_fields_set and given:
            raise ValueError(f"detect.{given[0]} = {getattr(self, given[0])!r} is set but the "
                             "detector is off by default, so it would be ignored: expected "
                             "detect.enabled = true (or = false to keep it off)")
        if self.clip <= self.drift:
            raise ValueError(f"detect.clip = {self.clip:g} is not above detect.drift = "
                             f"{self.drift:g}: no reading would add to the statistics; "
                             "expected clip > drift")
        return self


class AdaptiveConfig(Strict):
    """[estimation.adaptive]: the built-in filters' measurement noise R learnt from their own
    innovations while they run, per sensor component: Sage & Husa's (1969) estimator with a
    forgetting factor (diffdrive.estimation.adaptive; docs/model.md, "Adaptive measurement
    noise"). The sensors' σ's are its prior, R = s R⁰ with s learnt."""

    enabled: bool = False
    # b: the fading memory's factor, a memory of about 1/(1 − b) readings of a sensor
    forgetting: Annotated[float, Field(gt=0.0, lt=1.0)] = 0.99
    # n₀: the prior σ's weight, as this many readings before the first (0: Sage & Husa's d_k)
    prior_readings: Annotated[float, Field(ge=0.0, le=1e6, allow_inf_nan=False)] = 10.0
    # the learnt σ stays within [floor, ceiling] × the prior σ
    floor: Annotated[float, Field(gt=0.0, le=1.0)] = 0.1
    ceiling: Annotated[float, Field(ge=1.0, le=1e3)] = 10.0

    @model_validator(mode="after")
    def _grows(self) -> AdaptiveConfig:
        given = sorted(self.model_fields_set - {"enabled"})
        if not self.enabled and "enabled" not in self.model_fields_set and given:
            raise ValueError(f"adaptive.{given[0]} = {getattr(self, given[0])!r} is set but "
                             "the adaptive noise is off by default, so it would be ignored: "
                             "expected adaptive.enabled = true (or = false to keep it off)")
        return self


class EstimationConfig(Strict):
    """Seed 1's scheme: a KF on V from τ and the encoders, a UKF (or EKF) on P from V̂."""

    enabled: bool = False
    # or "pf", the particle filter (a compiled stage of the loop, docs/step.md; its options in
    # params: ess_threshold, regularise, tempering, proposal), or a user's pose estimator
    # ("module:attribute", diffdrive.components)
    pose_filter: str = "ukf"
    # particles per member of pose_filter = "pf"
    particles: Annotated[int, Field(ge=1, le=1_000_000)] = 2000
    # pose_filter = "pf": augmented MCL's rates (off by default; ignored by the other filters,
    # as particles is, so that one scenario compares them)
    pf: PFConfig = PFConfig()
    # the KF on V, or a user's velocity estimator
    velocity_filter: str = "kf"
    # the user estimators' parameters
    params: ComponentParams = {}
    # Merwe scaled sigma points (the problem set's α = 1e-3, β = 2, κ = 0)
    # α in [1e-4, 1e3], β ≤ 1e3 and κ > −3: the weights stay finite (n + κ > 0 for n ≥ 3)
    alpha: Annotated[float, Field(ge=1e-4, le=1e3, allow_inf_nan=False)] = 1e-3
    beta: Annotated[float, Field(ge=0.0, le=1e3, allow_inf_nan=False)] = 2.0
    kappa: Annotated[float, Field(gt=-3.0, le=1e3, allow_inf_nan=False)] = 0.0
    # Spread of the initial estimate's error about the nominal initial pose; P0 holds it plus
    # robot.initial_pose_std², floored at initial_variance_floor.
    initial_error_std: Spread3 = (0.0, 0.0, 0.0)
    initial_variance_floor: BoundedPositive = 1e-4
    # The UKF's process noise besides V̂'s own uncertainty: slip and model error, per step.
    process_pose_std: Spread3 = (1e-3, 1e-3, 1e-3)
    # V̂ fed to the pose filter: the step's trapezoid (V̂_k + V̂_{k+1})/2, or V̂_{k+1} alone.
    velocity_input: Literal["midpoint", "posterior"] = "midpoint"
    # NIS gate: a measurement whose NIS exceeds the χ²(dof) quantile of this probability is
    # rejected (and counted); None turns gating off.
    gate_prob: Annotated[float, Field(gt=0.5, lt=1.0)] | None = None
    # What a gated reading adds to a log's innovation likelihood (fit): the outlier share
    # log ε N(y; 0, κ² S) of the contaminated normal (1 − ε) N(0, S) + ε N(0, κ² S), with
    # ε = outlier_prob and κ = outlier_scale; None: nothing (docs/logs.md, "Outliers in a fit").
    outlier_prob: Annotated[float, Field(gt=0.0, lt=0.5)] | None = None
    outlier_scale: Annotated[float, Field(gt=1.0, le=1e3)] = 10.0
    # The soft gate: every update of the KF on V and of the UKF/EKF weighted by its reading's
    # posterior inlier probability under that contaminated normal, in place of gate_prob's
    # all-or-nothing cut (a reading counts as rejected where the probability is below 1/2).
    # Needs outlier_prob; docs/logs.md, "Outliers in a fit".
    soft_gate: bool = False
    # A gate lock-out's way out: after this many pose-level readings rejected in a row, the
    # pose filter's P is multiplied by recovery_inflate (again after each further run of as
    # many), so that a reading passes and pulls the estimate back; counted as `recoveries`.
    # 0: off. Needs gate_prob or soft_gate.
    recovery_after: Annotated[int, Field(ge=0, le=10**9)] = 0
    recovery_inflate: Annotated[float, Field(gt=1.0, le=1e6)] = 4.0
    # The KF's assumed τ_d per wheel [N m]; None: the robot's true torque_noise_std.
    torque_noise_std: BoundedNonNegative | None = None
    # Kinematic mode: the pose filter's assumed motor noise and slip; None: the robot's.
    wheel_rate_noise_std: BoundedNonNegative | None = None
    slip_std: BoundedNonNegative | None = None
    # How the UKF takes the process noise: "additive" (Q added to the predicted covariance),
    # "augmented" (sigma points over [P; w], Wan & van der Merwe 2000); None: additive in
    # dynamic mode, augmented in kinematic mode.
    ukf_noise: Literal["additive", "augmented"] | None = None
    # fault detection on the innovations (docs/step.md, "Fault detection")
    detect: DetectConfig = DetectConfig()
    # the measurement noise learnt from the innovations (docs/model.md, "Adaptive measurement
    # noise")
    adaptive: AdaptiveConfig = AdaptiveConfig()

    @field_validator("pose_filter")
    @classmethod
    def _pose_filter(cls, v: str) -> str:
        return component_name(v, ("ukf", "ekf", "pf"), "pose_estimator")

    @field_validator("velocity_filter")
    @classmethod
    def _velocity_filter(cls, v: str) -> str:
        return component_name(v, ("kf",), "velocity_estimator")

    @model_validator(mode="after")
    def _runnable(self) -> EstimationConfig:
        if self.pose_filter == "pf" and self.particles < 2:
            raise ValueError(f"particles = {self.particles}: expected at least 2 for "
                             "pose_filter = \"pf\" (one particle has no spread: its covariance "
                             "is 0 and the NEES undefined)")
        if self.detect.enabled and self.velocity_filter != "kf":
            raise ValueError(f"detect.enabled = true with velocity_filter = "
                             f"{self.velocity_filter!r}: expected the built-in \"kf\" (the "
                             "detector reads the built-in filters' innovations)")
        if self.detect.enabled and self.pose_filter == "pf":
            raise ValueError("detect.enabled = true with pose_filter = \"pf\": expected the "
                             "ukf or the ekf (the detector reads their innovations)")
        if self.detect.enabled and not self.enabled:
            raise ValueError("detect.enabled = true with estimation.enabled = false: expected "
                             "estimation.enabled = true (the detector reads the filters' "
                             "innovations)")
        if self.adaptive.enabled and not self.enabled:
            raise ValueError("adaptive.enabled = true with estimation.enabled = false: "
                             "expected estimation.enabled = true (the adaptive noise is the "
                             "filters')")
        if self.adaptive.enabled and self.velocity_filter != "kf":
            raise ValueError(f"adaptive.enabled = true with velocity_filter = "
                             f"{self.velocity_filter!r}: expected the built-in \"kf\" (the "
                             "noise is learnt from the built-in filters' innovations)")
        if self.adaptive.enabled and self.pose_filter == "pf":
            raise ValueError("adaptive.enabled = true with pose_filter = \"pf\": expected the "
                             "ukf or the ekf (the noise is learnt from their innovations)")
        if self.soft_gate and self.outlier_prob is None:
            raise ValueError("soft_gate = true without outlier_prob: expected an outlier_prob "
                             "as well (the soft gate weights a reading by its inlier "
                             "probability under the outliers' share)")
        if self.soft_gate and self.gate_prob is not None:
            raise ValueError(f"soft_gate = true with gate_prob = {self.gate_prob!r}: expected "
                             "gate_prob unset (the soft gate weights every reading in place "
                             "of the hard gate's cut)")
        if self.recovery_after > 0 and self.gate_prob is None and not self.soft_gate:
            raise ValueError(f"recovery_after = {self.recovery_after}: expected a gate_prob "
                             "or soft_gate = true as well (it recovers from the gate's "
                             "lock-out)")
        return self


class ArenaConfig(Strict):
    """Walls. A run whose robot leaves them ends with status "left_arena"."""

    kind: Literal["rectangle", "polygon"] = "rectangle"
    width: BoundedPositive = 0.5
    height: BoundedPositive = 0.75
    center: Point = (0.0, 0.0)
    vertices: list[Point] | None = None

    @model_validator(mode="after")
    def _polygon_needs_vertices(self) -> ArenaConfig:
        if self.kind == "polygon" and (self.vertices is None or len(self.vertices) < 3):
            raise ValueError("a polygon arena needs at least three vertices")
        if self.kind == "rectangle" and self.vertices is not None:
            shown = repr([list(v) for v in self.vertices])
            shown = shown if len(shown) <= 40 else shown[:37] + "..."
            raise ValueError(f'arena.vertices = {shown} is for kind = "polygon": expected a '
                             'rectangle arena\'s width, height and center, or kind = "polygon"')
        return self

    def describe(self) -> str:
        """The walls in words, for messages."""
        if self.kind == "polygon":
            return f"the polygon {[list(v) for v in self.vertices or []]}"
        return (f"the {self.width:g} x {self.height:g} m rectangle about "
                f"({self.center[0]:g}, {self.center[1]:g})")


class FitConfig(Strict):
    """[fit]: what `diffdrive fit` learns of this model when --params is not given."""

    # noise parameters (names of diffdrive.logs.offline.NOISE_PARAMS, checked by `fit`)
    params: list[str] = []
    # the fitted reading σ's scaled by √τ, τ the integrated autocorrelation time of their
    # innovations (diffdrive.logs.fit.decorrelated): for readings whose errors persist
    correlated_readings: bool = False

    @field_validator("params")
    @classmethod
    def _distinct(cls, v: list[str]) -> list[str]:
        for i, n in enumerate(v):
            if not n.strip():
                raise ValueError(f"a parameter name, not {n!r} (item {i})")
            if n in v[:i]:
                raise ValueError(f"each parameter once; {n!r} is given twice")
        return v


class Scenario(Strict):
    name: str = "scenario"
    description: str = ""
    duration: Positive = 10.0
    dt: BoundedPositive = 0.01  # tiny dt and long durations are the run budget's to refuse
    seed: Annotated[int, Field(ge=0)] = 0
    robot: RobotConfig = RobotConfig()
    reference: ReferenceConfig = LineReference()
    controller: ControllerConfig = ControllerConfig()
    arena: ArenaConfig | None = None
    sensors: SensorsConfig = SensorsConfig()
    estimation: EstimationConfig = EstimationConfig()
    fit: FitConfig | None = None

    @model_validator(mode="after")
    def _consistent(self) -> Scenario:
        if self.duration < self.dt:
            raise ValueError(f"duration ({self.duration}) must be at least dt ({self.dt})")
        steps = self.duration / self.dt
        if not steps <= MAX_STEPS:  # the run budget refuses long runs well before this
            raise ValueError(f"duration ({self.duration}) / dt ({self.dt}) = {steps:.3g} steps: "
                             "expected at most 2**53, the most a float counts exactly")
        if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
            raise ValueError(
                f"duration ({self.duration}) must be a whole number of steps dt ({self.dt})"
            )
        if (self.robot.mode == "kinematic") != (self.controller.dynamic == "none"):
            raise ValueError(
                'robot.mode = "kinematic" goes with controller.dynamic = "none", '
                'and robot.mode = "dynamic" with controller.dynamic = "torque"'
            )
        if self.robot.plant == "mujoco":
            ts = options_from(self.robot.preset, self.robot.mujoco).timestep
            n = self.dt / ts
            if abs(n - round(n)) > 1e-9 * max(1.0, n) or round(n) < 1:
                raise ValueError(f"robot.mujoco.timestep = {ts}: dt = {self.dt} is {n:.6g} "
                                 f"physics steps; expected a whole number")
        if self.controller.C2 == 0.0:
            raise ValueError("controller.C2 must not be 0: V1 divides by it")
        for name in SENSOR_KINDS:
            rate = getattr(self.sensors, name).rate_hz
            if rate is not None:
                ratio = 1.0 / (rate * self.dt) if rate * self.dt > 0.0 else math.inf
                if not ratio <= MAX_STEPS or round(ratio) < 1 or abs(
                        ratio - round(ratio)) > 1e-9 * max(ratio, 1.0):
                    raise ValueError(f"sensors.{name}.rate_hz = {rate}: 1/rate must be a whole "
                                     f"number of steps dt = {self.dt}, at most 2**53")
        if self.sensors.ranges.enabled and self.estimation.enabled and self.arena is None:
            raise ValueError("sensors.ranges needs an [arena] whose walls the beams can hit")
        if self.arena is not None:
            from diffdrive.sensors.walls import WallMap

            a = self.arena
            walls = (WallMap.polygon(a.vertices) if a.kind == "polygon" and a.vertices
                     else WallMap.rectangle(a.width, a.height, a.center))
            x, y = self.robot.initial_pose[:2]
            if not walls.contains([x, y]):  # the loop would stop it at once, "left_arena"
                raise ValueError(f"robot.initial_pose ({x:g}, {y:g}) is outside the arena, "
                                 f"{a.describe()}: expected a start inside the walls")
        last = (self.steps - 1) * self.dt  # t_k of the last plant step
        for j, kn in enumerate(self.robot.faults.kidnap):
            if kn.t > last:
                raise ValueError(f"robot.faults.kidnap[{j}].t = {kn.t!r}: no plant step starts "
                                 f"at or after it (the last starts at {last:g} s); expected "
                                 f"t ≤ duration − dt")
        if self.robot.faults.kidnap and self.robot.plant not in ("model", "mujoco"):
            raise ValueError(f"robot.faults.kidnap with robot.plant = {self.robot.plant!r}: a "
                             "user's plant keeps its own state, which the loop cannot move; "
                             "expected plant = \"model\" or \"mujoco\"")
        e = self.estimation
        if (e.enabled and e.pose_filter == "pf" and e.pf.augmented
                and not self.sensors.pose.enabled and self.arena is None):
            raise ValueError(f"estimation.pf.alpha_fast = {e.pf.alpha_fast!r}: augmented MCL "
                             "draws its new particles from the pose sensor's reading or over "
                             "the arena; expected sensors.pose.enabled = true or an [arena]")
        if self.reference.kind == "wheel_rates" and self.controller.kinematic != "feedforward":
            raise ValueError('reference.kind = "wheel_rates" is open loop: it needs '
                             'controller.kinematic = "feedforward"')
        return self

    @property
    def steps(self) -> int:
        """Number of plant steps; the run logs steps + 1 rows, t = 0 … duration."""
        return int(round(self.duration / self.dt))


def theory_warnings(s: Scenario) -> list[str]:
    """Choices that are valid but void the Lyapunov argument of model.md §6."""
    out = []
    c = s.controller
    if c.kinematic == "bioinspired" and not math.isclose(c.B, c.D):
        out.append(f"controller.B ({c.B}) != controller.D ({c.D}): the Lyapunov argument "
                   "for V1 needs B = D")
    for key in ("C2", "C3"):
        if getattr(c, key) <= 0.0:
            out.append(f"controller.{key} = {getattr(c, key)} <= 0: V1 is no longer a Lyapunov "
                       "function")
    for name, builtins, key in ((c.kinematic, KINEMATIC_LAWS, "params"),
                                (c.dynamic, DYNAMIC_LAWS, "dynamic_params")):
        if name in builtins and getattr(c, key):
            out.append(f"controller.{key} {sorted(getattr(c, key))} is not used: the built-in "
                       f"law {name!r} takes its gains from controller.C1 … C5")
    if c.kinematic == "backstepping" and c.C1 <= 0.0:
        out.append(f"controller.C1 = {c.C1} <= 0: the conventional law does not converge")
    return out
