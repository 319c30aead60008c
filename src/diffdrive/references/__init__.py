"""Reference trajectories with analytic feed-forward signals."""

from diffdrive.references.base import Reference, RefState
from diffdrive.references.curves import Circle, FigureEight, StraightLine, Waypoints
from diffdrive.references.wheel_rates import WheelRateProgramme

__all__ = ["Circle", "FigureEight", "RefState", "Reference", "StraightLine", "Waypoints",
           "WheelRateProgramme"]
