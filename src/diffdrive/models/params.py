"""Robot parameter presets.

`xu2020` comes from Xu, Yang and Gadsden, IEEE Access 8 (2020) 125899, as re-derived in the seed
report; its garbled "m = 10, l = 0.1, l = 1, r = 1" is read as m = 10 kg, I = 0.1 kg m², l = 1 m,
r = 1 m (see ``docs/presets.md``). `ucla-pset` is the small two-wheeled robot of the problem-set
write-up: r = 20 mm, wheel separation 85 mm, 130 rpm motors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace


@dataclass(frozen=True)
class RobotParams:
    """Physical parameters of a differential-drive robot.

    Attributes:
        m: mass [kg].
        I: yaw inertia about the centre [kg m²].
        l: half the distance between the wheels [m].
        r: wheel radius [m].
        wheel_rate_max: wheel-rate limit [rad/s]; ``inf`` for none.
        tau_max: per-wheel torque limit [N m]; ``inf`` for none.
    """

    m: float
    I: float
    l: float
    r: float
    wheel_rate_max: float = math.inf
    tau_max: float = math.inf

    def with_(self, **changes: float) -> RobotParams:
        """Return a copy with some fields changed."""
        return replace(self, **changes)


PRESETS: dict[str, RobotParams] = {
    # Xu et al. 2020 via the seed report (see module docstring).
    "xu2020": RobotParams(m=10.0, I=0.1, l=1.0, r=1.0),
    # Problem-set robot: 130 rpm top speed = 13.61 rad/s. Mass and inertia are not given in the
    # write-up (it is driven at wheel-rate level); 0.2 kg and a 85 mm-wide solid block are assumed.
    "ucla-pset": RobotParams(
        m=0.2,
        I=0.2 * (0.085**2) / 12.0,
        l=0.0425,
        r=0.020,
        wheel_rate_max=130.0 * 2.0 * math.pi / 60.0,
    ),
    # ROBOTIS TurtleBot3 Burger (e-Manual, "Specifications"): wheel radius 33 mm, wheel
    # separation 160 mm, about 1 kg, 0.22 m/s and 2.84 rad/s at most; I assumed a solid block of
    # its 138 mm x 178 mm footprint; 1.4 N m the XL430-W250 servo's stall torque at 11.1 V.
    "turtlebot3-burger": RobotParams(
        m=1.0,
        I=1.0 * (0.138**2 + 0.178**2) / 12.0,
        l=0.080,
        r=0.033,
        wheel_rate_max=0.22 / 0.033,
        tau_max=1.4,
    ),
    # iRobot Create (the UTIAS MRCLAM robots; iRobot Create Open Interface manual): 258 mm
    # between the wheels, 0.5 m/s at most; the wheel radius (36 mm), 2.5 kg and I of a solid
    # 330 mm disc are assumed.
    "irobot-create": RobotParams(
        m=2.5,
        I=2.5 * 0.165**2 / 2.0,
        l=0.129,
        r=0.036,
        wheel_rate_max=0.5 / 0.036,
    ),
}


def get_preset(name: str) -> RobotParams:
    """Look up a robot preset by name (``KeyError`` if unknown)."""
    return PRESETS[name]
