"""Concrete references: straight line, circle, figure-eight and smooth waypoints."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.interpolate import CubicSpline

from diffdrive.references.base import Array, Reference


class StraightLine(Reference):
    """x_d = x0 + v t cos ψ, y_d = y0 + v t sin ψ: θ_d = ψ, v_d = v, ω_d = 0."""

    def __init__(self, start: Sequence[float] = (0.0, 0.0), heading: float = 0.0,
                 speed: float = 1.0) -> None:
        self.start = (float(start[0]), float(start[1]))
        self.psi = float(heading)
        self.speed = float(speed)

    def derivatives(self, t: Array) -> tuple[Array, ...]:
        c, s = math.cos(self.psi), math.sin(self.psi)
        z = np.zeros_like(t)
        return (
            self.start[0] + self.speed * t * c,
            self.start[1] + self.speed * t * s,
            z + self.speed * c,
            z + self.speed * s,
            z, z, z, z,
        )

    def heading(self, t: Array, xd: Array, yd: Array) -> Array:
        # exact ψ, not atan2 of rounded components, so θ_d = 0 stays exactly 0
        return np.full_like(t, self.psi)

    @property
    def min_speed(self) -> float:
        return self.speed


class Circle(Reference):
    """A circle of radius R about (cx, cy), run at constant speed v, counter-clockwise when
    ``clockwise`` is false: φ(t) = φ0 ± v t / R."""

    def __init__(self, center: Sequence[float] = (0.0, 0.0), radius: float = 2.0,
                 speed: float = 1.0, phase: float = 0.0, clockwise: bool = False) -> None:
        self.center = (float(center[0]), float(center[1]))
        self.radius = float(radius)
        self.speed = float(speed)
        self.phase = float(phase)
        self.sign = -1.0 if clockwise else 1.0

    def derivatives(self, t: Array) -> tuple[Array, ...]:
        R, w = self.radius, self.sign * self.speed / self.radius
        phi = self.phase + w * t
        c, s = np.cos(phi), np.sin(phi)
        return (
            self.center[0] + R * c, self.center[1] + R * s,
            -R * w * s, R * w * c,
            -R * w * w * c, -R * w * w * s,
            R * w**3 * s, -R * w**3 * c,
        )

    @property
    def min_speed(self) -> float:
        return self.speed


class FigureEight(Reference):
    """Lemniscate of Gerono: x_d = cx + a sin(Ω t), y_d = cy + (b/2) sin(2 Ω t).

    Its speed never vanishes (where ẋ = 0, |ẏ| = b Ω), so v_d > 0 holds throughout.
    """

    def __init__(self, center: Sequence[float] = (0.0, 0.0), a: float = 3.0, b: float = 3.0,
                 period: float = 30.0) -> None:
        self.center = (float(center[0]), float(center[1]))
        self.a, self.b = float(a), float(b)
        self.Om = 2.0 * math.pi / float(period)

    def derivatives(self, t: Array) -> tuple[Array, ...]:
        a, hb, W = self.a, 0.5 * self.b, self.Om
        s1, c1 = np.sin(W * t), np.cos(W * t)
        s2, c2 = np.sin(2 * W * t), np.cos(2 * W * t)
        return (
            self.center[0] + a * s1, self.center[1] + hb * s2,
            a * W * c1, 2 * hb * W * c2,
            -a * W**2 * s1, -4 * hb * W**2 * s2,
            -a * W**3 * c1, -8 * hb * W**3 * c2,
        )

    @property
    def min_speed(self) -> float:
        # v² = a²Ω² cos²u + b²Ω² cos²2u with u = Ωt; sample densely for a lower bound
        u = np.linspace(0.0, 2.0 * math.pi, 4001)
        v = self.Om * np.hypot(self.a * np.cos(u), self.b * np.cos(2 * u))
        # the grid can miss the true minimum by a hair; the margin keeps this a lower bound
        return 0.999 * float(v.min())


class Waypoints(Reference):
    """A C² cubic spline through waypoints, timed by chord length at a nominal speed.

    After the last waypoint the reference goes on straight at its final velocity, so it is
    defined for any duration.
    """

    def __init__(self, points: Sequence[Sequence[float]], speed: float = 1.0) -> None:
        pts = np.asarray(points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ValueError("waypoints need at least two (x, y) points")
        seg = np.hypot(*np.diff(pts, axis=0).T)
        if np.any(seg <= 0.0):
            raise ValueError("consecutive waypoints must differ")
        self.knots = np.concatenate([[0.0], np.cumsum(seg) / float(speed)])
        bc = "natural" if len(pts) == 2 else "not-a-knot"
        self.spline = CubicSpline(self.knots, pts, bc_type=bc if len(pts) > 2 else "natural")
        self.speed = float(speed)

    def derivatives(self, t: Array) -> tuple[Array, ...]:
        t_end = self.knots[-1]
        tc = np.clip(t, 0.0, t_end)
        p = self.spline(tc)
        d1 = self.spline(tc, 1)
        d2 = self.spline(tc, 2)
        d3 = self.spline(tc, 3)
        beyond = (t > t_end)[..., None]
        p = np.where(beyond, p + d1 * (t - t_end)[..., None], p)
        d2 = np.where(beyond, 0.0, d2)
        d3 = np.where(beyond, 0.0, d3)
        return (p[..., 0], p[..., 1], d1[..., 0], d1[..., 1], d2[..., 0], d2[..., 1],
                d3[..., 0], d3[..., 1])

    @property
    def min_speed(self) -> float:
        t = np.linspace(0.0, self.knots[-1], 2001)
        d1 = self.spline(t, 1)
        return 0.99 * float(np.hypot(d1[:, 0], d1[:, 1]).min())
