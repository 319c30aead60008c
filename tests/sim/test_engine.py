"""The one driver: every preset and every feature on the compiled loop, and what it reports."""

from __future__ import annotations

import json

import numpy as np
import pytest

from diffdrive.cli import main
from diffdrive.scenario import load_scenario, preset_names
from diffdrive.sim.engine import simulate


@pytest.mark.parametrize("name", preset_names())
def test_every_preset_runs_on_the_compiled_loop(name, tmp_path):
    """`diffdrive run` on each shipped preset (shortened to 1 s) ends ok on the one engine."""
    s = load_scenario(name, ["duration=1"])
    r = simulate(s)
    assert r.engine == "compiled"
    assert r.status[0] in ("ok", "left_arena"), r.reasons
    out = tmp_path / name
    assert main(["run", name, "--set", "duration=1", "--out", str(out), "--quiet",
                 "--no-figures"]) == 0  # the status is what is compared
    assert json.loads((out / "metrics.json").read_text())["status"] == str(r.status[0])


def test_every_feature_scenario_exercises_every_feature():
    """The every-feature preset: range finders on a polygon, the gyro in the KF, dropouts,
    bursts, outliers, the NIS gate, a stuck wheel and a slip episode, all on, all counted."""
    s = load_scenario("every-feature")
    assert s.arena is not None and s.arena.kind == "polygon"
    assert s.sensors.ranges.enabled and s.sensors.gyro.enabled
    assert s.estimation.gate_prob is not None and s.robot.faults.stuck and s.robot.faults.slip
    r = simulate(s, seeds=list(range(8)))
    assert r.engine == "compiled"
    assert (r.status == "ok").all(), r.reasons
    m = r.metrics
    assert (m["dropouts"] > 0).all() and (m["outliers_injected"] > 0).all()
    assert (m["gate_rejections"] > 0).all()
    assert np.isfinite(m["rmse_estimation_position_m"]).all()
    # the stuck left wheel (9.5-9.6 s): the true ω jumps while v drops (pivot on the wheel)
    tr = r.member_trajectory(0)
    k = int(round(9.55 / s.dt))
    assert abs(tr["omega"][k]) > 10 * abs(tr["omega"][k - 100])


def _without_faults(s, **estimation):
    """The scenario with no sensor or plant faults and the estimation keys changed."""
    nof = s.sensors.encoders.faults.model_construct()
    sens = s.sensors.model_copy(update={k: getattr(s.sensors, k).model_copy(
        update={"faults": nof}) for k in ("encoders", "gyro", "pose", "ranges")})
    robot = s.robot.model_copy(update={"faults": s.robot.faults.model_copy(
        update={"slip": [], "stuck": []})})
    return s.model_copy(update={"robot": robot, "sensors": sens, "estimation":
                                s.estimation.model_copy(update=estimation)})


@pytest.mark.parametrize("pose_filter", ["ukf", "ekf"])
@pytest.mark.parametrize("pose_sensor", [True, False])
def test_range_finders_in_a_polygon_are_consistent(pose_filter, pose_sensor):
    """Four beams on the pentagon of the every-feature preset, the gyro in the KF, no faults:
    over 20 runs the mean NEES lies in the χ²(3) band of the run average and the mean NIS of
    the primary sensor in its χ²(dof) band (the pose sensor's 3, or the ranges' 4 when the pose
    sensor is off). Measured: NEES 3.27 / 2.63, NIS 3.04 / 4.07."""
    from scipy.stats import chi2

    base = _without_faults(load_scenario("every-feature"), gate_prob=None,
                           pose_filter=pose_filter)
    s = base.model_copy(update={"sensors": base.sensors.model_copy(update={
        "pose": base.sensors.pose.model_copy(update={"enabled": pose_sensor})})})
    n = 20
    r = simulate(s, seeds=list(range(n)))
    assert (r.status == "ok").all()
    dof = r.extras["consistency"]["nis_dof"]
    assert dof == (3 if pose_sensor else 4)
    for key, d in (("nees_mean", 3), ("nis_mean", dof)):
        lo, hi = chi2.ppf([0.025, 0.975], d * n) / n
        assert lo < r.metrics[key].mean() < hi, (key, r.metrics[key].mean(), lo, hi)


def test_gyro_and_wheel_rate_encoders_feed_the_velocity_kf():
    """With the encoders off, the KF on V still converges on the gyro and wheel-rate
    encoders: its ω̂ error is a fraction of the gyro's σ, and switching them off too leaves V̂
    open loop, with a far larger error."""
    base = ["duration=3", "sensors.encoders.enabled=false"]
    on = simulate(load_scenario("paper-straight-ukf", [*base, "sensors.gyro.enabled=true",
                                                       "sensors.wheel_rates.enabled=true"]),
                  seeds=[4])
    off = simulate(load_scenario("paper-straight-ukf", base), seeds=[4])
    err_on = np.abs(on.trajectories["omega_hat"][:, 0] - on.trajectories["omega"][:, 0])
    err_off = np.abs(off.trajectories["omega_hat"][:, 0] - off.trajectories["omega"][:, 0])
    assert err_on[100:].mean() < 0.01
    assert err_off[100:].mean() > 5 * err_on[100:].mean()


def test_an_inconsistent_filter_is_flagged_and_a_consistent_one_is_not() -> None:
    """The estimator-health bounds (docs/step.md): a KF told of 1/300 of the torque noise
    gates nearly every reading away and drifts metres off; it must not report a clean run."""
    from diffdrive.sim.engine import GATED_BOUND, NEES_BOUND_PER_DOF

    bad = simulate(load_scenario("paper-straight-ukf", [
        "estimation.gate_prob=0.99", "robot.torque_noise_std=3.0",
        "estimation.torque_noise_std=0.01"]))
    m = bad.member_metrics(0)
    assert m["status"] == "ok" and m["final_position_error_m"] > 1.0  # the run itself ends
    assert m["estimator_inconsistent"] == 1
    assert m["nees_mean"] > NEES_BOUND_PER_DOF * 3
    assert m["gate_rejections"] > GATED_BOUND * m["filter_updates"]
    assert len(m["warnings"]) == 1 and "rejected by the gate" in m["warnings"][0]
    for name in ("paper-straight-ukf", "pset-trial-1", "pset-trial-5"):
        good = simulate(load_scenario(name), seeds=list(range(20)))
        assert not good.metrics["estimator_inconsistent"].any(), name
        assert "warnings" not in good.member_metrics(0)


SETTLE_BAND_M = 0.05  # docs/scenario.md: the settling band of the position error


def _settling_from_trajectory(traj: dict[str, np.ndarray], stopped: bool) -> float:
    """The settling time recomputed from the recorded rows alone: the first t_k after which
    every recorded position error (from x, y and the reference) stays within the band, i.e. t
    of the last row above it (0 if none); NaN if the last row is above it or the run stopped."""
    err = np.hypot(traj["x"] - traj["x_ref"], traj["y"] - traj["y_ref"])
    above = np.flatnonzero(err > SETTLE_BAND_M)
    if stopped or (above.size and above[-1] == err.size - 1):
        return float("nan")
    return float(traj["t"][above[-1]]) if above.size else 0.0


@pytest.mark.parametrize("arena, wall_at_4m", [
    # walls far away: only the member started outside them stops (at its first step)
    (["arena.width=60", "arena.height=40", "arena.center=[5, 4]"], False),
    # a wall at x = 4 m: members stop there, one after its error settled within the band
    (["arena.width=8", "arena.height=40", "arena.center=[0, 4]"], True),
])
def test_settling_time_is_the_first_time_after_which_the_error_stays_in_its_band(arena,
                                                                                 wall_at_4m):
    """settling_time_s against an independent computation from each member's recorded
    trajectory, to the step: 0 for an error never above 5 cm, t of the last step above it for
    one that settles, null (NaN) for one still above at the end and for one that stopped early,
    even at its first step (which used to report one step, 0.01 s)."""
    s = load_scenario("paper-straight", ["duration=6", "robot.initial_velocity=[1.0, 0.0]",
                                         *arena])
    poses = np.array([[0.0, 4.0, 0.0],      # on the line at speed: never above the band
                      [0.0, 3.0, 0.0],      # the paper's 1 m offset: settles at 4.38 s
                      [0.0, 3.6, 0.5],      # settles at 2.16 s
                      [0.0, -14.0, 0.0],    # 18 m off: still above the band at t = 6 s
                      [100.0, 4.0, 0.0]])   # outside the walls: stops at once
    res = simulate(s, seeds=[0] * len(poses), initial_poses=poses)
    got = res.metrics["settling_time_s"]
    want = np.array([_settling_from_trajectory(res.member_trajectory(i), res.end_step[i] >= 0)
                     for i in range(len(poses))])
    np.testing.assert_array_equal(got, want)
    assert res.status[4] == "left_arena" and res.end_step[4] <= 1 and np.isnan(got[4])
    assert np.isnan(got[3])
    if not wall_at_4m:  # members that settle, one never above the band
        assert (res.status[:4] == "ok").all()
        assert got[0] == 0.0 and 0.5 < got[2] < got[1] < 6.0
    else:  # member 2 is within the band when it hits the wall: it never settled
        assert res.status[2] == "left_arena" and np.isnan(got[2])
        traj = res.member_trajectory(2)
        err = np.hypot(traj["x"] - traj["x_ref"], traj["y"] - traj["y_ref"])
        k = int(res.end_step[2])
        assert k > 300 and (err[k - 100:k] < SETTLE_BAND_M).all()
    # metrics.json: a settling time that does not exist is null
    assert res.member_metrics(4)["settling_time_s"] is None
