"""An open-loop wheel-rate programme as a reference (the problem set's spiral).

The wheel rates are piecewise linear in time through a table and held beyond its ends. The
reference signals are those of the noise-free robot under the programme: v_d, ω_d from the
rates at t, v̇_d, ω̇_d from their slopes, and the pose integrated along exact arcs with the rates
held over each step dt, from the start pose (so a noise-free run tracks it exactly).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from diffdrive._jit import entry
from diffdrive.models.kernels import arc_step
from diffdrive.models.kinematics import clip, wheels_to_body
from diffdrive.models.params import RobotParams
from diffdrive.references.base import Array, Reference, RefState


@entry
def _integrate(x0: float, y0: float, th0: float, v: Array, w: Array, dt: float,
               out: Array) -> None:
    """out[k] = the pose after k arc steps of (v[j], ω[j]) held over [j dt, (j+1) dt)."""
    x, y, th = x0, y0, th0
    out[0, 0], out[0, 1], out[0, 2] = x, y, th
    for k in range(1, out.shape[0]):
        x, y, th = arc_step(x, y, th, v[k - 1], w[k - 1], dt)
        out[k, 0], out[k, 1], out[k, 2] = x, y, th


class WheelRateProgramme(Reference):
    """Wheel rates (φ̇_L, φ̇_R) through (times, left, right); the path from ``start``.

    Args:
        times, left, right: the table [s], [rad/s]; times increasing.
        start: (x, y, θ) at t = 0.
        p: the robot (its l, r and wheel-rate limit).
        dt: the step over which the loop holds a command.
    """

    def __init__(self, times: Sequence[float], left: Sequence[float], right: Sequence[float],
                 start: Sequence[float], p: RobotParams, dt: float) -> None:
        self.times = np.asarray(times, float)
        self.left = np.asarray(left, float)
        self.right = np.asarray(right, float)
        self.start = tuple(float(a) for a in start)
        self.p, self.dt = p, dt
        self._path = np.zeros((1, 3))
        self._path[0] = self.start

    def derivatives(self, t: Array) -> tuple[Array, ...]:  # pragma: no cover - not a curve
        raise NotImplementedError("a wheel-rate programme is not given by a curve")

    def rates(self, t: Array) -> tuple[Array, Array, Array, Array]:
        """(φ̇_L, φ̇_R) at t (limited) and their slopes (right-continuous, 0 outside the table)."""
        tt = np.asarray(t, float)
        left = clip(np.interp(tt, self.times, self.left), self.p.wheel_rate_max)
        right = clip(np.interp(tt, self.times, self.right), self.p.wheel_rate_max)
        seg = np.searchsorted(self.times, tt, side="right") - 1
        inside = (seg >= 0) & (seg < len(self.times) - 1)
        s = np.clip(seg, 0, max(len(self.times) - 2, 0))
        if len(self.times) > 1:
            span = self.times[s + 1] - self.times[s]
            dl = np.where(inside, (self.left[s + 1] - self.left[s]) / span, 0.0)
            dr = np.where(inside, (self.right[s + 1] - self.right[s]) / span, 0.0)
        else:
            dl = dr = np.zeros_like(tt)
        return left, right, dl, dr

    def _path_to(self, k_max: int) -> None:
        """Extend the integrated path to step k_max."""
        have = self._path.shape[0]
        if k_max < have:
            return
        n = max(k_max + 1, 2 * have)
        t = np.arange(n, dtype=np.float64) * np.float64(self.dt)
        left, right, _, _ = self.rates(t)
        v, w = self._body(left, right)
        out = np.zeros((n, 3))
        _integrate(self.start[0], self.start[1], self.start[2], v, w, self.dt, out)
        self._path = out

    def __call__(self, t: Array | float) -> RefState:
        tt = np.asarray(t, dtype=float)
        left, right, dl, dr = self.rates(tt)
        v, w = self._body(left, right)
        vd, wd = self._body(dl, dr)
        k = np.rint(tt / self.dt).astype(np.int64)
        if k.size:
            self._path_to(int(k.max()))
        pose = self._path[k] if k.size else np.zeros((*tt.shape, 3))
        return RefState(pose[..., 0], pose[..., 1], pose[..., 2], v, w, vd, wd)

    def _body(self, left: Array, right: Array) -> tuple[Array, Array]:
        """(v, ω) of wheel-rate arrays (any shape), by the robot's wheel model."""
        V = wheels_to_body(np.stack([left, right], axis=-1), self.p)
        return V[..., 0], V[..., 1]

    @property
    def min_speed(self) -> float:
        return 0.0
