"""diffdrive.filterpy.ExtendedKalmanFilter against FilterPy (oracle) on FilterPy's radar
example and on a subclass with a nonlinear predict_x."""

from __future__ import annotations

import math

import numpy as np
from filterpy import kalman as fpk
from filterpy.examples import RadarSim
from fp_helpers import close_attrs

from diffdrive import filterpy as ddk

STATE = "x P x_prior P_prior x_post P_post y S K log_likelihood mahalanobis"


def slant_range(x):
    """Radar range to an aircraft at (x[0], x[2]) (state: position, velocity, altitude)."""
    return np.array([[math.hypot(x[0, 0], x[2, 0])]])


def range_jacobian(x):
    r = math.hypot(x[0, 0], x[2, 0])
    return np.array([[x[0, 0] / r, 0.0, x[2, 0] / r]])


def radar_filter(mod, dt):
    f = mod.ExtendedKalmanFilter(dim_x=3, dim_z=1)
    f.x = np.array([[-100.0], [100.0], [1000.0]])
    f.F = np.eye(3) + np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]) * dt
    f.R = np.array([[25.0]])
    f.Q = np.diag([0.0, 0.1, 0.1]) * dt
    f.P *= 50
    return f


def test_radar_example():
    dt = 0.05
    np.random.seed(7)  # noqa: NPY002 - FilterPy's RadarSim draws from the global generator
    radar = RadarSim(dt, pos=0.0, vel=100.0, alt=1000.0)
    ours, theirs = radar_filter(ddk, dt), radar_filter(fpk, dt)
    for k in range(60):
        z = radar.get_range()
        for f in (ours, theirs):
            if k % 7 == 3:
                f.update(None, range_jacobian, slant_range)
            else:
                f.update(np.array([z]), range_jacobian, slant_range)
            f.predict()
        close_attrs(ours, theirs, STATE)
    assert ours.repairs == 0


def subclassed(mod):
    """FilterPy's book style: override predict_x with the nonlinear model, set F to its
    Jacobian before each predict, update with a bearing (angle residual) and hx_args."""

    class Unicycle(mod.ExtendedKalmanFilter):
        def predict_x(self, u=0):
            v, w = u
            th = self.x[2, 0]
            self.x = self.x + 0.1 * np.array([[v * math.cos(th)], [v * math.sin(th)], [w]])

    f = Unicycle(dim_x=3, dim_z=1)
    f.x = np.array([[0.0], [0.0], [3.0]])
    f.P = np.diag([0.1, 0.1, 0.05])
    f.Q = np.eye(3) * 1e-4
    f.R = 0.01
    return f


def bearing(x, lm):
    return np.array([[math.atan2(lm[1] - x[1, 0], lm[0] - x[0, 0]) - x[2, 0]]])


def bearing_jacobian(x, lm):
    dx, dy = lm[0] - x[0, 0], lm[1] - x[1, 0]
    q = dx * dx + dy * dy
    return np.array([[dy / q, -dx / q, -1.0]])


def wrapped(a, b):
    y = a - b
    return (y + math.pi) % (2 * math.pi) - math.pi


def test_subclassed_predict_x_angle_residual_and_args():
    ours, theirs = subclassed(ddk), subclassed(fpk)
    lm = (-4.0, 1.0)
    for k in range(30):
        u = (1.0, 0.3)
        z = math.pi - 0.02 * k  # near ±π: the residual must wrap
        for f in (ours, theirs):
            th = f.x[2, 0]
            f.F = np.array([[1, 0, -0.1 * u[0] * math.sin(th)], [0, 1, 0.1 * u[0] * math.cos(th)],
                            [0, 0, 1]])
            f.predict(u=u)
            f.update(z, bearing_jacobian, bearing, args=(lm,), hx_args=(lm,), residual=wrapped)
        close_attrs(ours, theirs, STATE)


def test_predict_update_is_predict_then_update():
    """As FilterPy's later releases (2.0.0 evaluated H before the predict): the same as
    FilterPy's separate calls."""
    ours, theirs = radar_filter(ddk, 0.1), radar_filter(fpk, 0.1)
    ours.predict_update(1010.0, range_jacobian, slant_range)
    theirs.predict()
    theirs.update(np.array([1010.0]), range_jacobian, slant_range)
    close_attrs(ours, theirs, STATE)
