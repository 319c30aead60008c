"""diffdrive.filterpy's UKF, sigma points and unscented transform against FilterPy (oracle):
Merwe, Julier and Simplex points, FilterPy-style angle hooks, missing data, the smoother."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
from filterpy import kalman as fpk
from filterpy.common import Saver
from fp_helpers import close, close_attrs

from diffdrive import filterpy as ddk

LANDMARK = np.array([4.0, 3.0])
STATE = "x P x_prior P_prior sigmas_f y S K sigmas_h log_likelihood mahalanobis"


def fx(x, dt, v=1.0, w=0.2):
    """Unicycle step, FilterPy style: one (3,) point."""
    return np.array([x[0] + dt * v * math.cos(x[2]), x[1] + dt * v * math.sin(x[2]),
                     x[2] + dt * w])


def hx(x):
    """Range and bearing to the landmark."""
    d = LANDMARK - x[:2]
    return np.array([math.hypot(*d), math.atan2(d[1], d[0]) - x[2]])


def wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def residual_x(a, b):  # written for (3,) vectors, indexing as FilterPy users do
    y = a - b
    y[2] = wrap(y[2])
    return y


def residual_z(a, b):
    y = a - b
    y[1] = wrap(y[1])
    return y


def state_mean(sigmas, Wm):  # written for one (S, 3) set, as FilterPy passes it
    x = np.zeros(3)
    x[0] = np.sum(sigmas[:, 0] * Wm)
    x[1] = np.sum(sigmas[:, 1] * Wm)
    x[2] = math.atan2(np.sum(np.sin(sigmas[:, 2]) * Wm), np.sum(np.cos(sigmas[:, 2]) * Wm))
    return x


def z_mean(sigmas, Wm):
    return np.array([np.sum(sigmas[:, 0] * Wm),
                     math.atan2(np.sum(np.sin(sigmas[:, 1]) * Wm),
                                np.sum(np.cos(sigmas[:, 1]) * Wm))])


POINTS = {
    "merwe": lambda m: m.MerweScaledSigmaPoints(3, alpha=0.5, beta=2.0, kappa=0.0),
    "julier": lambda m: m.JulierSigmaPoints(3, kappa=0.0),
    "simplex": lambda m: m.SimplexSigmaPoints(3),
    "merwe-sqrtm": lambda m: m.MerweScaledSigmaPoints(3, 0.5, 2.0, 0.0,
                                                      sqrt_method=scipy.linalg.sqrtm,
                                                      subtract=residual_x),
}


def make(mod, points, hooks=True):
    kw = dict(x_mean_fn=state_mean, z_mean_fn=z_mean, residual_x=residual_x,
              residual_z=residual_z) if hooks else {}
    f = mod.UnscentedKalmanFilter(dim_x=3, dim_z=2, dt=0.1, hx=hx, fx=fx,
                                  points=POINTS[points](mod), **kw)
    f.x = np.array([0.0, 0.0, 3.0])  # heading near π: the hooks matter
    f.P *= 0.05
    f.Q = np.diag([1e-4, 1e-4, 1e-3])
    f.R = np.diag([0.01, 0.002])
    return f


def zs(T=30):
    rng = np.random.default_rng(11)
    x = np.array([0.0, 0.0, 3.0])
    out = []
    for _ in range(T):
        x = fx(x, 0.1)
        out.append(hx(x) + rng.normal(size=2) * [0.1, 0.04])
    return out


@pytest.mark.parametrize("points", list(POINTS))
def test_step_by_step_with_hooks(points):
    ours, theirs = make(ddk, points), make(fpk, points)
    for k, z in enumerate(zs()):
        for f in (ours, theirs):
            f.predict(v=1.0, w=0.2)
            if k % 5 == 2:
                f.x[2] = wrap(f.x[2])  # users edit the state in place between calls
            f.update(z)
        close_attrs(ours, theirs, STATE)
    assert ours.repairs == 0


@pytest.mark.parametrize("points", ["merwe", "julier", "simplex"])
def test_batch_filter_missing_data_and_rts(points):
    data = zs(40)
    data[17:20] = [None] * 3
    ours, theirs = make(ddk, points), make(fpk, points)
    s_o, s_t = Saver(ours), Saver(theirs)
    mo, co = ours.batch_filter(data, saver=s_o)
    mt, ct = theirs.batch_filter(data, saver=s_t)
    close(mo, mt)
    close(co, ct)
    for key in ("x", "P", "K"):
        close(np.array(s_o._DL[key]), np.array(s_t._DL[key]))
    for a, b in zip(ours.rts_smoother(mo, co), theirs.rts_smoother(mt, ct), strict=True):
        close(a, b)


def test_plain_linear_filter_and_per_step_dts():
    """No hooks, a linear model: the FilterPy default path (np.subtract, np.add)."""

    def f_lin(x, dt):
        return np.array([x[0] + dt * x[1], x[1]])

    def make_lin(mod):
        f = mod.UnscentedKalmanFilter(2, 1, 0.1, lambda x: x[:1], f_lin,
                                      mod.MerweScaledSigmaPoints(2, 0.1, 2.0, 1.0))
        f.P = 10.0 * np.eye(2)
        f.Q = 0.01
        f.R = 0.5
        return f

    rng = np.random.default_rng(2)
    data = [np.array([0.3 * k + rng.normal()]) for k in range(30)]
    dts = list(rng.uniform(0.05, 0.2, 30))
    ours, theirs = make_lin(ddk), make_lin(fpk)
    out_o = ours.batch_filter(data, dts=dts)
    out_t = theirs.batch_filter(data, dts=dts)
    for a, b in zip(out_o, out_t, strict=True):
        close(a, b)
    for a, b in zip(ours.rts_smoother(*out_o, dts=dts), theirs.rts_smoother(*out_t, dts=dts),
                    strict=True):
        close(a, b)


@pytest.mark.parametrize("points", list(POINTS))
def test_sigma_points_and_transform(points):
    x = np.array([0.3, -1.0, 3.1])
    P = np.array([[0.5, 0.1, 0.0], [0.1, 0.4, 0.05], [0.0, 0.05, 0.3]])
    ours, theirs = POINTS[points](ddk), POINTS[points](fpk)
    s_o, s_t = ours.sigma_points(x, P), theirs.sigma_points(x, P)
    close(s_o, s_t)
    close(ours.Wm, theirs.Wm)
    close(ours.Wc, theirs.Wc)
    assert ours.num_sigmas() == theirs.num_sigmas()
    for kw in ({}, {"noise_cov": 0.01}, {"mean_fn": state_mean, "residual_fn": residual_x}):
        for a, b in zip(ddk.unscented_transform(s_t, theirs.Wm, theirs.Wc, **kw),
                        fpk.unscented_transform(s_t, theirs.Wm, theirs.Wc, **kw), strict=True):
            close(a, b)


def test_compute_process_sigmas_and_cross_variance():
    ours, theirs = make(ddk, "merwe"), make(fpk, "merwe")
    z = zs(1)[0]
    for f in (ours, theirs):
        f.compute_process_sigmas(0.1)
        f.update(z)
    close_attrs(ours, theirs, "x P sigmas_f sigmas_h")
    close(ours.cross_variance(ours.x, z, ours.sigmas_f, ours.sigmas_h),
          theirs.cross_variance(theirs.x, z, theirs.sigmas_f, theirs.sigmas_h))


def test_custom_unscented_transform_is_refused():
    f = make(ddk, "merwe")
    with pytest.raises(NotImplementedError):
        f.predict(UT=lambda *a: a)
