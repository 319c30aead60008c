"""Sensor models: wall maps and range finders, encoders, pose/heading sensors and a gyro.

Every sensor shares one interface (:class:`Sensor`): ``dim``, ``noise_dim``, ``rate_hz``,
``is_due(step, dt)``, ``h(state)`` (noise-free), ``measure(state, eps)`` (noise from pre-drawn
standard normals ``eps`` of shape (N, noise_dim), never drawn inside), ``R(state)`` and
``residual(z, z_hat)``.
"""

from .base import Sensor, period_steps
from .basic import Gyro, HeadingSensor, PoseSensor, WheelEncoders, WheelRateEncoders
from .range_finder import RangeFinders
from .util import wrap_angle
from .walls import WallMap

__all__ = [
    "Gyro",
    "HeadingSensor",
    "PoseSensor",
    "RangeFinders",
    "Sensor",
    "WallMap",
    "WheelEncoders",
    "WheelRateEncoders",
    "period_steps",
    "wrap_angle",
]
