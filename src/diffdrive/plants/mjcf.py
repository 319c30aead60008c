"""MJCF for a differential-drive robot, generated from :class:`RobotParams` (docs/model.md,
"The MuJoCo plant").

The robot: a chassis (``planar``: slide x, y, z and a yaw hinge, so it cannot roll or pitch;
``free``: a free joint, with optional front and back casters), two driven wheels on hinges
about the body's y axis (the right one at y = −l), torque actuators ordered (τ_R, τ_L) (or
velocity servos in kinematic mode), a ground plane, and the arena's walls as thin boxes in
their own geom group, excluded from collisions, for the range finders' rays.

The masses are chosen so that the robot's *effective* inertia in (v, ω), wheel spin included,
is RobotParams' (m, I): with wheel mass m_w, spin inertia J_s = m_w r²/2 and diametral inertia
J_d = m_w r²/4,

    m = m_c + 2 m_w + 2 J_s / r²,     I = I_c + 2 (m_w l² + J_d) + 2 J_s l² / r².

The traps that the settings alone reveal are refused or warned about here, each with one line
(:func:`check`); the soft-contact sink is measured by the plant on the built model.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from diffdrive.models.params import RobotParams

__all__ = ["PRESETS", "WALL_GROUP", "MujocoOptions", "MujocoTrapWarning", "build_mjcf",
           "check", "damping_time_constant", "options_from", "servo_gain", "wheel_masses"]

WALL_GROUP = 3  # the walls' geom group: rays see only it, so they never hit the robot
GRAVITY = 9.81


class MujocoTrapWarning(UserWarning):
    """A MuJoCo setting that runs but does not model what the scenario means."""


@dataclass(frozen=True)
class MujocoOptions:
    """The physics plant's settings (the ``[robot.mujoco]`` table, docs/scenario.md).

    Attributes:
        timestep: physics step [s]; the control step must be a whole number of them. 2 ms by
            default; the presets whose actuators damp the wheels (a dc motor, velocity servos)
            take 1 ms (:func:`damping_time_constant`, docs/model.md).
        body: "planar" (no roll or pitch) or "free" (6 dof, casters optional).
        casters: a frictionless caster sphere in front and behind (free body only).
        caster_clearance: the casters' gap above the ground at rest, in units of r.
        wheel: contact shape, "sphere" (one contact point) or "cylinder" (scrubs, warned).
        wheel_mass: each wheel's mass [kg]; None: 10 % of what m and I can spare (see
            :func:`wheel_masses`).
        friction: (sliding, torsional, rolling) of the wheels' contacts.
        solref: (time constant [s], damping ratio) of the contacts; None: (2 timestep, 1).
        solimp: MuJoCo's (d0, dwidth, width, midpoint, power) impedance. The wheels' sink at
            rest is about (1 − d0)/d0 · g · tc² (tc the solref time constant): d0 = 0.9975 keeps
            it at what 0.99 gave with a 1 ms timestep (7 µm on xu2020) at 2 ms.
        cone: friction cone, "elliptic" or "pyramidal".
        impratio: frictional-to-normal impedance ratio.
        integrator: MuJoCo's integrator.
        iterations, tolerance: the constraint solver's.
        com_height: the chassis' centre of mass above the ground [m]; None: r / 2.
        com_offset: forward offset of the chassis' centre of mass from the axle [m].
        motor: "ideal" (torque as commanded, clipped to tau_max) or "dc": a torque–speed line
            from stall_torque at rest to 0 at no_load_speed, the voltage held over the step.
        stall_torque [N m], no_load_speed [rad/s]: the dc motor's envelope.
        servo_gain: velocity servos' gain [N m s/rad] in kinematic mode; None: 100 m r².
        mjcf: a user's MJCF file instead of the generated one; it must name the joints and
            actuators below (and a ground), the chassis body ``chassis_body``.
        joints: (right, left) wheel hinge names; actuators: (right, left) actuator names.
        chassis_body: the chassis body's name.
    """

    timestep: float = 0.002
    body: Literal["planar", "free"] = "planar"
    casters: bool = False
    caster_clearance: float = 0.02
    wheel: Literal["sphere", "cylinder"] = "sphere"
    wheel_mass: float | None = None
    friction: tuple[float, float, float] = (1.0, 0.0, 0.0)
    solref: tuple[float, float] | None = None
    solimp: tuple[float, float, float, float, float] = (0.9975, 0.999, 0.001, 0.5, 2.0)
    cone: Literal["elliptic", "pyramidal"] = "elliptic"
    impratio: float = 10.0
    integrator: Literal["Euler", "implicit", "implicitfast", "RK4"] = "implicitfast"
    iterations: int = 50
    tolerance: float = 1e-10
    com_height: float | None = None
    com_offset: float = 0.0
    motor: Literal["ideal", "dc"] = "ideal"
    stall_torque: float = math.inf
    no_load_speed: float = math.inf
    servo_gain: float | None = None
    mjcf: str | None = None
    joints: tuple[str, str] = ("wheel_right", "wheel_left")
    actuators: tuple[str, str] = ("motor_right", "motor_left")
    chassis_body: str = "chassis"

    def with_(self, **changes: object) -> MujocoOptions:
        return replace(self, **changes)  # type: ignore[arg-type]

    def solref_used(self) -> tuple[float, float]:
        return self.solref if self.solref is not None else (2.0 * self.timestep, 1.0)


def wheel_masses(robot: RobotParams, opts: MujocoOptions) -> tuple[float, float, float, float]:
    """The split of the effective (m, I) into wheels and chassis (module docstring).

    Returns:
        (m_w, m_c, I_c, J_s): wheel mass, chassis mass, chassis yaw inertia about its centre
        of mass, wheel spin inertia.
    """
    r, l = robot.r, robot.l
    per_m, per_I = 3.0, 3.0 * l * l + 0.5 * r * r  # what one kg of wheel adds to m and to I
    mw = opts.wheel_mass if opts.wheel_mass is not None else 0.1 * min(
        robot.m / per_m, robot.I / per_I)
    m_c = robot.m - per_m * mw
    # the chassis' yaw inertia about the axle centre, less the parallel-axis term of its offset
    I_c = robot.I - per_I * mw - m_c * opts.com_offset**2
    if m_c <= 0.0 or I_c <= 0.0:
        raise ValueError(f"robot.mujoco.wheel_mass = {mw:g} kg leaves the chassis no mass or "
                         f"yaw inertia (m = {robot.m:g}, I = {robot.I:g}); expected a smaller "
                         f"wheel mass")
    return mw, m_c, I_c, 0.5 * mw * r * r


def servo_gain(robot: RobotParams, opts: MujocoOptions) -> float:
    """The velocity servos' gain [N m s/rad] of kinematic mode: ``servo_gain``, else 100 m r²."""
    return opts.servo_gain if opts.servo_gain is not None else 100.0 * robot.m * robot.r**2


def damping_time_constant(robot: RobotParams, opts: MujocoOptions,
                          kinematic: bool = False) -> tuple[float, str]:
    """The shortest time constant [s] in which the actuators' velocity gain b [N m s/rad per
    wheel] damps the robot through rolling wheels, and what it damps ("v" or "ω"); (inf, "")
    for ideal torque motors.

    A wheel torque −b φ̇ with φ̇ = (v ± l ω)/r is a ground force −b φ̇ / r per wheel, so
    m v̇ = −(2b/r²) v and I ω̇ = −(2b l²/r²) ω: τ_v = m r² / (2b), τ_ω = I r² / (2b l²).
    b is the servos' gain in kinematic mode, stall_torque / no_load_speed for the dc motor.
    MuJoCo integrates that damping implicitly (implicitfast) but solves the contacts with the
    explicit mass matrix, so with a timestep near or above τ the wheels slip against their
    own actuators (docs/model.md, "The MuJoCo plant").
    """
    if kinematic:
        b = servo_gain(robot, opts)
    elif opts.motor == "dc":
        b = opts.stall_torque / opts.no_load_speed
    else:
        return math.inf, ""
    if not b > 0.0:
        return math.inf, ""
    r, l = robot.r, robot.l
    tau_v, tau_w = robot.m * r * r / (2.0 * b), robot.I * r * r / (2.0 * b * l * l)
    return (tau_v, "v") if tau_v <= tau_w else (tau_w, "ω")


def check(robot: RobotParams, opts: MujocoOptions, dt: float | None = None,
          slip_std: float = 0.0, where: str = "robot.mujoco", kinematic: bool = False) -> None:
    """Refuse the settings that cannot mean what they say; warn about those that silently
    change the physics. Each message is one line naming the key, the value and what is
    expected."""
    n = None if dt is None else dt / opts.timestep
    if n is not None and (abs(n - round(n)) > 1e-9 * max(1.0, n) or round(n) < 1):
        raise ValueError(f"{where}.timestep = {opts.timestep:g} s: the control step dt = "
                         f"{dt:g} s is {n:.6g} physics steps; expected a whole number")
    tc, _ = opts.solref_used()
    if tc > 0.0 and tc < 2.0 * opts.timestep:
        raise ValueError(f"{where}.solref = ({tc:g}, …): a time constant below 2 × timestep = "
                         f"{2 * opts.timestep:g} s is silently raised to it by MuJoCo; expected "
                         f"≥ {2 * opts.timestep:g}")
    if slip_std > 0.0:
        raise ValueError(f"robot.slip_std = {slip_std:g} has no meaning on robot.plant = "
                         f"\"mujoco\": slip comes from friction; expected 0 (set "
                         f"{where}.friction or a slip episode)")
    if opts.body == "free" and not opts.casters:
        h = opts.com_height if opts.com_height is not None else 0.5 * robot.r
        if h >= robot.r:
            raise ValueError(f"{where}.com_height = {h:g} m is at or above the axle (r = "
                             f"{robot.r:g} m) with no casters: the chassis flips under the "
                             f"motors' reaction; expected < {robot.r:g} or casters = true")
    if not kinematic and opts.motor == "ideal" and math.isfinite(robot.wheel_rate_max):
        warnings.warn(f"robot.wheel_rate_max = {robot.wheel_rate_max:g} rad/s is not enforced "
                      f"by {where}.motor = \"ideal\" (the model plant clips the wheel rates); "
                      f"expected motor = \"dc\" with no_load_speed", MujocoTrapWarning,
                      stacklevel=2)
    tau, what = damping_time_constant(robot, opts, kinematic)
    if opts.mjcf is None and opts.timestep > tau:  # a user's model has its own actuators
        act = "velocity servos" if kinematic else "dc motors' back-EMF"
        warnings.warn(f"{where}.timestep = {opts.timestep:g} s is above the {tau * 1e3:.3g} ms in "
                      f"which the {act} damp the robot's {what} through the wheels: MuJoCo "
                      f"solves the contacts without that damping, so the wheels slip against "
                      f"their motors; expected timestep ≤ {tau:.3g} s (or a smaller "
                      f"{'servo_gain' if kinematic else 'stall_torque / no_load_speed'})",
                      MujocoTrapWarning, stacklevel=2)
    if opts.wheel == "cylinder":
        warnings.warn(f"{where}.wheel = \"cylinder\": a cylinder's rim touches the plane at "
                      f"two points whose friction resists turning (scrub), so the yaw tracks "
                      f"worse; expected \"sphere\"", MujocoTrapWarning, stacklevel=2)


def _f(x: float) -> str:
    return repr(float(x))


def _walls_xml(vertices: NDArray[np.float64] | None, height: float) -> str:
    """Each wall a thin box whose inner face lies on the segment (counter-clockwise polygon:
    the interior is on the left, the outward normal the direction turned by −90°)."""
    if vertices is None:
        return ""
    v = np.asarray(vertices, dtype=np.float64)
    out = []
    thick = 0.05 * float(np.max(np.ptp(v, axis=0)))
    for k in range(len(v)):
        a, b = v[k], v[(k + 1) % len(v)]
        d = b - a
        L = float(np.hypot(d[0], d[1]))
        nx, ny = d[1] / L, -d[0] / L
        cx = 0.5 * (a[0] + b[0]) + 0.5 * thick * nx
        cy = 0.5 * (a[1] + b[1]) + 0.5 * thick * ny
        ang = math.atan2(d[1], d[0])
        out.append(f'<geom name="wall{k}" type="box" group="{WALL_GROUP}" contype="0" '
                   f'conaffinity="0" pos="{_f(cx)} {_f(cy)} {_f(0.5 * height)}" '
                   f'euler="0 0 {_f(ang)}" size="{_f(0.5 * L)} {_f(0.5 * thick)} '
                   f'{_f(0.5 * height)}" rgba="0.6 0.6 0.6 0.3"/>')
    return "\n    ".join(out)


def build_mjcf(robot: RobotParams, opts: MujocoOptions, *, kinematic: bool = False,
               walls: NDArray[np.float64] | None = None) -> str:
    """The MJCF text of one robot on a plane, with the walls (K, 2) counter-clockwise if given.

    The chassis frame sits at axle height (z = r) above the body's (x, y); the sensors' rays
    start there."""
    r, l = robot.r, robot.l
    mw, m_c, I_c, J_s = wheel_masses(robot, opts)
    J_d = 0.5 * J_s
    h = opts.com_height if opts.com_height is not None else 0.5 * r
    tc, zeta = opts.solref_used()
    sr = f'solref="{_f(tc)} {_f(zeta)}" solimp="{" ".join(_f(s) for s in opts.solimp)}"'
    fr = " ".join(_f(f) for f in opts.friction)
    # the chassis: a yaw inertia I_c, and roll/pitch inertias that satisfy the triangle
    # inequality (they matter only on the free body)
    inertial = (f'<inertial pos="{_f(opts.com_offset)} 0 {_f(h - r)}" mass="{_f(m_c)}" '
                f'diaginertia="{_f(0.5 * I_c)} {_f(0.5 * I_c)} {_f(I_c)}"/>')
    if opts.body == "planar":
        joints = ('<joint name="x" type="slide" axis="1 0 0"/>\n'
                  '      <joint name="y" type="slide" axis="0 1 0"/>\n'
                  '      <joint name="z" type="slide" axis="0 0 1"/>\n'
                  '      <joint name="yaw" type="hinge" axis="0 0 1"/>')
    else:
        joints = '<freejoint name="root"/>'
    if opts.wheel == "sphere":
        wgeom = f'type="sphere" size="{_f(r)}"'
    else:
        wgeom = f'type="cylinder" size="{_f(r)} {_f(0.1 * r)}" zaxis="0 1 0"'
    wheel_inertial = (f'<inertial pos="0 0 0" mass="{_f(mw)}" '
                      f'diaginertia="{_f(J_d)} {_f(J_s)} {_f(J_d)}"/>')
    casters = ""
    if opts.body == "free" and opts.casters:
        # casters of radius r/4 ahead of and behind the axle, opts.caster_clearance above the
        # ground: touching it, they would take the load from the light wheels, whose contacts
        # MuJoCo makes softer (its impedance scales with the bodies' inverse weights)
        cr = 0.25 * r
        for name, x in (("caster_front", 0.8 * l), ("caster_back", -0.8 * l)):
            casters += (f'\n      <geom name="{name}" type="sphere" size="{_f(cr)}" '
                        f'pos="{_f(x)} 0 {_f(cr - r + opts.caster_clearance * r)}" condim="1" '
                        f'{sr}/>')
    if kinematic:
        kv = servo_gain(robot, opts)
        acts = (f'<velocity name="{opts.actuators[0]}" joint="{opts.joints[0]}" kv="{_f(kv)}"/>'
                f'\n    <velocity name="{opts.actuators[1]}" joint="{opts.joints[1]}" '
                f'kv="{_f(kv)}"/>')
    elif opts.motor == "dc":
        # τ = τ_s u − (τ_s/ω_0) φ̇, u ∈ [−1, 1] the held voltage fraction
        g = opts.stall_torque
        b = -opts.stall_torque / opts.no_load_speed
        acts = "\n    ".join(
            f'<general name="{a}" joint="{j}" gainprm="{_f(g)}" biastype="affine" '
            f'biasprm="0 0 {_f(b)}" ctrlrange="-1 1" ctrllimited="true"/>'
            for a, j in zip(opts.actuators, opts.joints, strict=True))
    else:
        acts = "\n    ".join(f'<motor name="{a}" joint="{j}" gear="1"/>'
                             for a, j in zip(opts.actuators, opts.joints, strict=True))
    # the wheels touch the ground only: with l ≤ r (xu2020: l = r = 1 m) the two spheres would
    # touch each other too, a contact the solver pays for at every step
    touch = 'contype="0" conaffinity="1"'
    # a stuck wheel's dry friction (the plant sets it) is as stiff a constraint as the contacts
    lock = sr.replace("solref=", "solreffriction=").replace("solimp=", "solimpfriction=")
    span = 2.0 * max(10.0, 10.0 * l) if walls is None else 4.0 * float(np.max(np.abs(walls)))
    wall_h = 4.0 * r
    return f"""<mujoco model="diffdrive">
  <compiler angle="radian"/>
  <option timestep="{_f(opts.timestep)}" integrator="{opts.integrator}" cone="{opts.cone}"
          impratio="{_f(opts.impratio)}" iterations="{opts.iterations}"
          tolerance="{_f(opts.tolerance)}" gravity="0 0 {_f(-GRAVITY)}"/>
  <!-- the wheels have priority: their friction, not the ground's, is the contacts' -->
  <default><geom {sr}/></default>
  <worldbody>
    <geom name="ground" type="plane" size="{_f(span)} {_f(span)} 0.1" friction="{fr}"
          condim="3"/>
    {_walls_xml(walls, wall_h)}
    <body name="{opts.chassis_body}" pos="0 0 {_f(r)}">
      {joints}
      {inertial}{casters}
      <body name="right" pos="0 {_f(-l)} 0">
        <joint name="{opts.joints[0]}" type="hinge" axis="0 1 0" {lock}/>
        {wheel_inertial}
        <geom name="wheel_right_geom" {wgeom} friction="{fr}" condim="3"
              priority="1" {touch}/>
      </body>
      <body name="left" pos="0 {_f(l)} 0">
        <joint name="{opts.joints[1]}" type="hinge" axis="0 1 0" {lock}/>
        {wheel_inertial}
        <geom name="wheel_left_geom" {wgeom} friction="{fr}" condim="3"
              priority="1" {touch}/>
      </body>
    </body>
  </worldbody>
  <actuator>
    {acts}
  </actuator>
</mujoco>
"""


# The robot presets in MuJoCo form (docs/presets.md): the settings a preset runs with when
# robot.plant = "mujoco" and [robot.mujoco] leaves them unset.
# A preset whose actuators damp the wheels takes a timestep below damping_time_constant: the
# servos of kinematic mode damp ucla-pset's yaw in 1.7 ms, the TurtleBot's dc motors its yaw in
# 1.7 ms as well (2 ms there lets the wheels slip against their motors, docs/model.md).
PRESETS: dict[str, MujocoOptions] = {
    "xu2020": MujocoOptions(),
    "ucla-pset": MujocoOptions(timestep=0.001),
    "irobot-create": MujocoOptions(),
    # the XL430-W250's envelope: 1.4 N m at stall, no load at the robot's 0.22 m/s
    "turtlebot3-burger": MujocoOptions(timestep=0.001, motor="dc", stall_torque=1.4,
                                       no_load_speed=0.22 / 0.033),
}


def options_from(preset: str, table: object | None) -> MujocoOptions:
    """The preset's MuJoCo form with the set keys of a ``[robot.mujoco]`` table
    (scenario.schema.MujocoConfig) applied."""
    base = PRESETS.get(preset, MujocoOptions())
    if table is None:
        return base
    fields = set(MujocoOptions.__dataclass_fields__)
    changes = {k: v for k, v in vars(table).items() if v is not None and k in fields}
    return replace(base, **changes)
