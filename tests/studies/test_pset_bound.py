"""The problem set's references: the regenerated readings are the loop's, the PF runs on them
beside the UKF and EKF, and the PCRLB is defined exactly where the true system has noise."""

from __future__ import annotations

import numpy as np
import pytest

from diffdrive.models.kinematics import arc_step, wheels_to_body
from diffdrive.sim.build import noise_dim, robot_params
from diffdrive.sim.noise import NoiseStream, derive_seeds
from diffdrive.studies import pset_bound as pb
from diffdrive.studies.pset import run_trial, trial_scenario


@pytest.fixture(scope="module")
def trial5():
    return run_trial(5, runs=6, particles=1000)


def test_the_random_rows_are_the_loops(trial5):
    """Row 0 of the regenerated stream moves the true pose 0 to the true pose 1 through the
    plant's wheel noise (docs/step.md columns 2–5): the rows the readings use are aligned."""
    s, truth = trial5.scenario, trial5.truth
    seeds = derive_seeds(s.seed, truth.shape[1])
    row = NoiseStream(seeds, noise_dim(s), s.steps + 1).step()
    p = robot_params(s)
    u = pb.commanded_rates(s)[0]
    rates = (u + s.robot.wheel_rate_noise_std * row[:, 4:6]) * (1 + s.robot.slip_std * row[:, 2:4])
    V = wheels_to_body(rates, p)
    assert np.allclose(arc_step(truth[0], V[:, 0], V[:, 1], s.dt), truth[1], atol=1e-12)
    z = pb.readings(s, seeds, truth)
    x0, _ = pb.initial_estimate(s, z["e0"])
    assert np.allclose(trial5.filters["ukf"].x[0], x0)


def test_pf_beside_the_kalman_filters_and_their_efficiency(trial5):
    assert set(trial5.filters) == {"ukf", "ekf", "pf"}
    b = trial5.extras["bound"]
    assert b is not None and b.form == "singular" and np.all(b.position[1:] > 0)
    est = {f: v.x for f, v in trial5.filters.items()}
    rep = pb.reference_summary(trial5.scenario, trial5.truth, trial5.alive, est, b)
    for f in ("ukf", "ekf", "pf"):
        assert 0.7 < rep["efficiency"][f]["position"] < 2.0
    e = {f: pb.position_errors(x, trial5.truth)[1:][trial5.alive[1:]] for f, x in est.items()}
    assert np.sqrt(np.mean(e["pf"] ** 2)) < 1.5 * np.sqrt(np.mean(e["ukf"] ** 2))
    assert trial5.extras["pf"]["zero_weights"] == 0
    assert any("UKF beats EKF" in f for f in rep["findings"])


@pytest.mark.parametrize("trial", [1, 2, 3])
def test_the_bound_is_zero_where_nothing_is_left_to_estimate(trial):
    assert pb.degenerate(trial_scenario(trial)) is not None
    assert pb.trial_bound(trial_scenario(trial), np.zeros((101, 1, 3))) is None
