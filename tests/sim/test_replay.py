"""Replay equals the run: a recorded run's log, replayed through the loop's own filters,
gives the run's x̂ and P at every step, bit for bit (the run records its estimates itself)."""

from __future__ import annotations

import numpy as np
import pytest

from diffdrive.logs.estimate import estimate_log
from diffdrive.logs.record import record_log
from diffdrive.scenario import load_scenario
from diffdrive.sim.engine import simulate

CASES = [
    ("paper-straight-ukf", []),  # dynamic, additive UKF, KF on V
    ("paper-straight-ukf", ["estimation.pose_filter=ekf"]),
    ("pset-trial-5", []),  # kinematic, augmented UKF, heading and range finders
    ("pset-trial-5", ["estimation.ukf_noise=additive"]),
    ("pset-trial-5", ["estimation.pose_filter=ekf"]),
    ("every-feature", []),  # faults, gates, gyro, wheel rates, stuck wheel
    ("mrclam-like", []),  # the landmark camera, several readings a step, EKF
    ("mrclam-like", ["estimation.pose_filter=ukf"]),
    ("mrclam-like", ["estimation.pose_filter=ukf", "estimation.ukf_noise=additive",
                     "sensors.landmarks.mount=[0.1,0.02]", "sensors.landmarks.range_bias=0.05",
                     "sensors.landmarks.range_scale=1.02", "estimation.gate_prob=0.99"]),
    # velocity inputs simulated: the odometry's (v, ω) with their noise drive the pose filter
    ("mrclam-like", ["robot.inputs=velocity", "robot.velocity_noise.sigma_v=0.02",
                     "robot.velocity_noise.alpha4=0.01"]),
]


@pytest.mark.parametrize(("name", "extra"), CASES,
                         ids=["-".join([c[0], *c[1]]) for c in CASES])
def test_the_replay_of_a_recorded_run_is_the_run(name: str, extra: list[str]) -> None:
    # the run's first estimate is drawn about the nominal pose; a log starts at the nominal
    s = load_scenario(name, ["duration=2", "estimation.initial_error_std=[0,0,0]", *extra])
    log = record_log(s, 7, ros=False)  # the loop's float64 readings as they were
    run = simulate(s, [7], keep=1).trajectories
    est = estimate_log(log, s)
    n = log.t.size
    assert n == s.steps + 1
    x = np.stack([run[c][:n, 0] for c in ("x_hat", "y_hat", "theta_hat")], axis=1)
    np.testing.assert_array_equal(est.x, x)
    for c, (a, b) in {"P_xx": (0, 0), "P_yy": (1, 1), "P_thth": (2, 2), "P_xy": (0, 1),
                      "P_xtheta": (0, 2), "P_ytheta": (1, 2)}.items():
        np.testing.assert_array_equal(est.P[:, a, b], run[c][:n, 0], err_msg=c)
    if "v_hat" in run and est.V is not None:
        np.testing.assert_array_equal(est.V[:, 0], run["v_hat"][:n, 0])
