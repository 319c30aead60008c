"""The three-mode IMM of the velocity KF (normal, slipping, stuck left wheel) on the loop's own
readings of a run with a slip episode and a stuck left wheel (docs/api.md, "Multiple models"):
each mode's probability rises in its window, and the stuck mode within 0.2 s of its start."""

from __future__ import annotations

import numpy as np
import pytest

import diffdrive as dd
from diffdrive.estimation import IMMEstimator, velocity_modes
from diffdrive.logs.record import record_log
from diffdrive.sim.build import robot_params, velocity_kf

SLIP, STUCK = (1.5, 2.5), (3.5, 4.0)
M3 = [[0.98, 0.01, 0.01], [0.02, 0.97, 0.01], [0.02, 0.01, 0.97]]


def run(modes_F, modes_B, modes_Q, R_gyro, M, mu0, s, log):
    """The velocity filter as the loop runs it (docs/step.md, step 10) with the IMM in place of
    the KF: predict with the step's (τ_R, τ_L), update with the encoders, then the gyro.
    Returns μ (T, r) and x (T, 2)."""
    imm = IMMEstimator(dim_x=2, dim_z=2, M=M, mu=mu0, dim_u=2)
    imm.F, imm.B, imm.Q = modes_F, modes_B, modes_Q
    imm.P_modes = s.estimation.initial_variance_floor * np.eye(2)
    enc, gyro = log.readings["encoders"], log.readings["gyro"]
    R_enc = np.diag([s.sensors.encoders.sigma_v, s.sensors.encoders.sigma_omega]) ** 2
    T = len(log.t)
    mu, x = np.zeros((T, len(mu0))), np.zeros((T, 2))
    mu[0] = imm.mu
    for k in range(T - 1):
        imm.predict(log.inputs[k])
        if not np.isnan(enc[k + 1, 0]):
            imm.update(enc[k + 1], H=np.eye(2), R=R_enc)
        if not np.isnan(gyro[k + 1, 0]):
            imm.update(gyro[k + 1], H=[[0.0, 1.0]], R=R_gyro)
        mu[k + 1], x[k + 1] = imm.mu, imm.x
    return mu, x


@pytest.fixture(scope="module")
def recorded():
    s = dd.load("paper-straight-ukf", [
        "duration=5", "sensors.gyro.enabled=true",
        f'robot.faults.slip=[{{wheel="right", t_start={SLIP[0]}, t_end={SLIP[1]}, '
        'fraction=0.1}]',
        f'robot.faults.stuck=[{{wheel="left", t_start={STUCK[0]}, t_end={STUCK[1]}}}]'])
    return s, record_log(s, seed=1, ros=False)


def test_the_stuck_and_slipping_modes_rise_in_their_windows(recorded):
    s, log = recorded
    p = robot_params(s)
    Bv, Q_V = velocity_kf(s)
    md = velocity_modes(Bv, Q_V, p.l, p.r)
    assert md.names == ("normal", "slipping", "stuck_left")
    mu, x = run(md.F, md.B, md.Q, md.gyro_R(s.sensors.gyro.sigma), M3, [0.98, 0.01, 0.01], s,
                log)
    t = log.t
    assert np.all(np.abs(mu.sum(axis=1) - 1.0) < 1e-12)

    def within(a, b):
        return (t >= a - 1e-9) & (t < b - 1e-9)

    # stuck: above 0.5 within 0.2 s of the window's start, and only then
    above = t[mu[:, 2] > 0.5]
    assert STUCK[0] < above[0] <= STUCK[0] + 0.2
    assert mu[within(STUCK[0] + 0.2, STUCK[1]), 2].mean() > 0.9
    assert mu[within(0.3, STUCK[0]), 2].max() < 0.5
    assert mu[within(STUCK[1] + 0.3, 5.0), 2].max() < 0.01  # the wheel turns again
    # slipping: the gyro departs from the wheels' ω, the slipping mode takes over
    assert mu[within(SLIP[0] + 0.2, SLIP[1]), 1].mean() > 0.8
    assert mu[within(0.3, SLIP[0]), 0].mean() > 0.8
    assert mu[within(SLIP[1] + 0.3, STUCK[0]), 0].mean() > 0.8

    # the estimate of V: the stuck mode follows the wheel's stop; one KF (the normal model
    # alone: identical modes are one KF) lags it by the difference of a wheel's rate
    I2 = np.eye(2)
    _, x_kf = run(np.stack([I2, I2]), np.stack([Bv, Bv]), np.stack([Q_V, Q_V]),
                  np.full((2, 1, 1), s.sensors.gyro.sigma**2), np.eye(2), [0.5, 0.5], s, log)
    w = within(*STUCK)
    err_imm = np.sqrt(np.mean((x[w, 0] - log.truth[w, 3]) ** 2))
    err_kf = np.sqrt(np.mean((x_kf[w, 0] - log.truth[w, 3]) ** 2))
    assert err_imm < 0.02 < 0.3 < err_kf
