"""Turn scenario tables into model objects."""

from __future__ import annotations

from typing import Any

from diffdrive.references import Circle, FigureEight, Reference, StraightLine, Waypoints
from diffdrive.scenario.schema import Scenario


def build_reference(s: Scenario) -> Reference:
    """The reference trajectory the scenario names."""
    r = s.reference
    if r.kind == "line":
        return StraightLine(r.start, r.heading, r.speed)
    if r.kind == "circle":
        return Circle(r.center, r.radius, r.speed, r.phase, r.clockwise)
    if r.kind == "figure8":
        return FigureEight(r.center, r.a, r.b, r.period)
    return Waypoints(r.points, r.speed)


def build_arena(s: Scenario) -> Any:
    """The wall map, or None when the scenario has no arena."""
    if s.arena is None:
        return None
    from diffdrive.sensors import WallMap

    a = s.arena
    if a.kind == "polygon":
        assert a.vertices is not None
        return WallMap.polygon(a.vertices)
    return WallMap.rectangle(a.width, a.height, a.center)
