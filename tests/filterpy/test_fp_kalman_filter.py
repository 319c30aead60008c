"""diffdrive.filterpy.KalmanFilter and the procedural functions against FilterPy (oracle)."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy import kalman as fpk
from filterpy.common import Q_discrete_white_noise, Saver
from fp_helpers import close, close_attrs

from diffdrive import filterpy as ddk

STATE = "x P x_prior P_prior x_post P_post"
INNOV = "y S SI K log_likelihood likelihood mahalanobis"


def cv_filter(mod, column: bool = True):
    """A FilterPy user's constant-velocity tracker (their docs' first example)."""
    f = mod.KalmanFilter(dim_x=2, dim_z=1)
    f.x = np.array([[2.0], [0.0]]) if column else np.array([2.0, 0.0])
    f.F = np.array([[1.0, 1.0], [0.0, 1.0]])
    f.H = np.array([[1.0, 0.0]])
    f.P *= 1000.0  # in place, on the filter's own array
    f.R = 5
    f.Q = Q_discrete_white_noise(dim=2, dt=0.1, var=0.13)
    return f


def measurements(T: int = 40, seed: int = 3) -> list:
    rng = np.random.default_rng(seed)
    return [k * 0.7 + rng.normal() * 2.0 for k in range(T)]


@pytest.mark.parametrize("column", [True, False])
def test_step_by_step(column):
    ours, theirs = cv_filter(ddk, column), cv_filter(fpk, column)
    for z in measurements():
        for f in (ours, theirs):
            f.predict()
        close_attrs(ours, theirs, STATE)
        for f in (ours, theirs):
            f.update(z)
        close_attrs(ours, theirs, STATE + " " + INNOV)
    assert ours.x.shape == theirs.x.shape == ((2, 1) if column else (2,))
    assert ours.repairs == 0


def test_batch_filter_missing_data_and_rts():
    zs = measurements(60)
    zs[10:14] = [None] * 4
    zs[0] = None
    ours, theirs = cv_filter(ddk), cv_filter(fpk)
    s_ours, s_theirs = Saver(ours), Saver(theirs)
    out_o = ours.batch_filter(zs, saver=s_ours)
    out_t = theirs.batch_filter(zs, saver=s_theirs)
    for a, b in zip(out_o, out_t, strict=True):
        close(a, b)
    for a, b in zip(ours.rts_smoother(out_o[0], out_o[1]),
                    theirs.rts_smoother(out_t[0], out_t[1]), strict=True):
        close(a, b)
    for key in ("x", "P", "K", "y", "log_likelihood", "mahalanobis"):
        close(np.array(s_ours._DL[key]), np.array(s_theirs._DL[key]))


def test_time_varying_lists_and_controls():
    T = 25
    rng = np.random.default_rng(5)
    dts = rng.uniform(0.05, 0.3, T)
    Fs = [np.array([[1.0, dt], [0.0, 1.0]]) for dt in dts]
    Qs = [Q_discrete_white_noise(2, dt, 0.5) for dt in dts]
    Rs = [np.array([[r]]) for r in rng.uniform(1.0, 4.0, T)]
    Bs = [np.array([[0.5 * dt * dt], [dt]]) for dt in dts]
    us = [np.array([[a]]) for a in rng.normal(size=T)]
    zs = list(rng.normal(size=T))
    outs = []
    for mod in (ddk, fpk):
        f = cv_filter(mod)
        outs.append(f.batch_filter(zs, Fs=Fs, Qs=Qs, Rs=Rs, Bs=Bs, us=us, update_first=True))
        outs.append(f.rts_smoother(outs[-1][0], outs[-1][1], Fs=Fs, Qs=Qs))
    for a, b in zip(outs[0] + outs[1], outs[2] + outs[3], strict=True):
        close(a, b)


def test_scalar_semantics_match_filterpy():
    """FilterPy adds a scalar self.Q to every entry of P; a scalar P acts as P·I; a scalar
    argument Q or R means Q·I. Same results, including dim_z = 1's scalar R."""
    for Q_attr, Q_arg in ((0.02, None), (np.eye(2) * 0.02, 0.3)):
        filters = []
        for mod in (ddk, fpk):
            f = cv_filter(mod)
            f.P = 50.0
            f.Q = Q_attr
            f.predict(Q=Q_arg)
            f.update(1.5, R=2.0)
            f.predict()
            filters.append(f)
        close_attrs(*filters, STATE + " " + INNOV)


def test_in_place_edits_and_ownership():
    ours, theirs = cv_filter(ddk), cv_filter(fpk)
    for f in (ours, theirs):
        f.predict()
        f.P *= 2.0
        f.x[1] = 0.5
        f.Q[0, 0] += 0.1
    mine = np.array([[1.0], [2.0]])
    ours.x = mine
    theirs.x = mine.copy()
    mine[0] = 99.0  # the drop-in owns its copy: this edit does not reach it
    for f in (ours, theirs):
        f.update(3.0)
    close_attrs(ours, theirs, STATE)


def test_alpha_fading_memory():
    filters = []
    for mod in (ddk, fpk):
        f = cv_filter(mod)
        f.alpha = 1.02
        for z in measurements(15):
            f.predict()
            f.update(z)
        filters.append(f)
    close_attrs(*filters, STATE + " alpha")
    with pytest.raises(ValueError):
        filters[0].alpha = 0.5


def test_sequential_and_correlated_updates():
    def make(mod):
        f = mod.KalmanFilter(dim_x=3, dim_z=3)
        f.x = np.array([[0.5], [-1.0], [2.0]])
        f.P = np.array([[2.0, 0.3, 0.1], [0.3, 1.0, -0.2], [0.1, -0.2, 1.5]])
        f.H = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 1.0], [1.0, -1.0, 0.0]])
        f.R = np.diag([0.3, 0.5, 0.4])
        f.M = np.array([[0.05, 0.0, 0.01], [0.0, 0.02, 0.0], [0.01, 0.0, 0.03]])
        return f

    z = np.array([1.0, 0.2, 1.4])
    seq_o, seq_t, cor_o, cor_t = make(ddk), make(fpk), make(ddk), make(fpk)
    for f in (seq_o, seq_t):
        f.update_sequential(0, z[:1])
        f.update_sequential(1, z[1:])
    close_attrs(seq_o, seq_t, "x P")
    close(seq_o.y, seq_t.y)
    close(seq_o.K, seq_t.K)
    # sequential over independent components = one joint update (closed form)
    joint = make(ddk)
    joint.update(z)
    close(seq_o.x, joint.x)
    close(seq_o.P, joint.P)
    for f in (cor_o, cor_t):
        f.update_correlated(z)
    close_attrs(cor_o, cor_t, "x P y S K")


def test_get_prediction_update_and_helpers():
    ours, theirs = cv_filter(ddk), cv_filter(fpk)
    for f in (ours, theirs):
        f.predict()
        f.update(1.0)
    for a, b in zip(ours.get_prediction(), theirs.get_prediction(), strict=True):
        close(a, b)
    for a, b in zip(ours.get_update(2.0), theirs.get_update(2.0), strict=True):
        close(a, b)
    close(ours.residual_of(2.0), theirs.residual_of(2.0))
    close(ours.measurement_of_state(ours.x), theirs.measurement_of_state(theirs.x))
    close(ours.log_likelihood_of(2.0), theirs.log_likelihood_of(2.0))
    ours.test_matrix_dimensions()
    ours.H = np.zeros((2, 2))
    with pytest.raises(AssertionError):
        ours.test_matrix_dimensions()


def test_procedural_functions():
    x, P = np.array([1.0, 0.5]), np.array([[2.0, 0.1], [0.1, 1.0]])
    F, Q, H = np.array([[1.0, 0.2], [0.0, 1.0]]), np.eye(2) * 0.01, np.array([[1.0, 0.0]])
    for a, b in zip(ddk.predict(x, P, F, Q), fpk.predict(x, P, F, Q), strict=True):
        close(a, b)
    for a, b in zip(ddk.update(x, P, 1.3, 0.5, H, return_all=True),
                    fpk.update(x, P, 1.3, 0.5, H, return_all=True), strict=True):
        close(a, b)
    # FilterPy's 1-D, all-scalar style (the g-h chapter of its book)
    xs, Ps = np.float64(10.0), 5.0
    assert ddk.predict(xs, Ps, Q=1.0) == pytest.approx(fpk.predict(xs, Ps, Q=1.0), abs=1e-12)
    assert ddk.update(xs, Ps, 12.0, 2.0) == pytest.approx(fpk.update(xs, Ps, 12.0, 2.0), abs=1e-12)
    assert ddk.update(x, P, None, 1.0) == (x, P)
    zs = [np.array([v]) for v in measurements(20)]
    zs[4] = None
    T = len(zs)
    args = (x, P, zs, [F] * T, [Q] * T, [H] * T, [np.eye(1)] * T)
    for a, b in zip(ddk.batch_filter(*args), fpk.batch_filter(*args), strict=True):
        close(a, b)
