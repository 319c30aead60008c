"""Robot models: parameter presets, kinematics, torque dynamics, wheel model."""

from diffdrive.models.dynamics import acceleration, input_matrix, torques_for_acceleration
from diffdrive.models.kinematics import (
    arc_jacobians,
    arc_step,
    body_to_wheels,
    limit_wheel_rates,
    rk4_step_linear_velocity,
    wheels_to_body,
)
from diffdrive.models.params import PRESETS, RobotParams, get_preset

__all__ = [
    "PRESETS",
    "RobotParams",
    "acceleration",
    "arc_jacobians",
    "arc_step",
    "body_to_wheels",
    "get_preset",
    "input_matrix",
    "limit_wheel_rates",
    "rk4_step_linear_velocity",
    "torques_for_acceleration",
    "wheels_to_body",
]
