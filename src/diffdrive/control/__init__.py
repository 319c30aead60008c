"""Controllers: conventional and bioinspired backstepping, the torque law, saturation."""

from diffdrive.control.backstepping import (
    KinematicCommand,
    TrackingError,
    error_rates,
    kinematic_command,
    shunting_rate,
    shunting_step,
    tracking_error,
    wrap_angle,
)
from diffdrive.control.torque import saturate, torque_law

__all__ = [
    "KinematicCommand",
    "TrackingError",
    "error_rates",
    "kinematic_command",
    "saturate",
    "shunting_rate",
    "shunting_step",
    "torque_law",
    "tracking_error",
    "wrap_angle",
]
