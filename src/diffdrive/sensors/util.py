"""Small helpers shared by the sensor models."""

from __future__ import annotations

from diffdrive.angles import wrap_angle

__all__ = ["wrap_angle"]
