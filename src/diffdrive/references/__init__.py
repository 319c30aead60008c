"""Reference trajectories with analytic feed-forward signals."""

from diffdrive.references.base import Reference, RefState
from diffdrive.references.curves import Circle, FigureEight, StraightLine, Waypoints

__all__ = ["Circle", "FigureEight", "RefState", "Reference", "StraightLine", "Waypoints"]
