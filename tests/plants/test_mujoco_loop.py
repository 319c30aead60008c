"""The closed loop on the MuJoCo plant (robot.plant = "mujoco"): the same scenario file with one
key changed, against the model plant on common random numbers (issue 13's "done when")."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

pytest.importorskip("mujoco")

from diffdrive.scenario.loader import ScenarioError, load_scenario  # noqa: E402
from diffdrive.sim.engine import simulate  # noqa: E402

TURTLE = ["robot.preset=turtlebot3-burger", "reference.radius=0.5",
          "robot.initial_pose=[0.5, 0.0, 1.5707963267948966]"]


def _xy(r):  # (T + 1, 2) of the first kept member
    return np.column_stack([r.trajectories["x"][:, 0], r.trajectories["y"][:, 0]])


def test_paper_straight_on_mujoco_converges_as_on_the_model() -> None:
    model = simulate(load_scenario("paper-straight", ["duration=20"]))
    phys = simulate(load_scenario("paper-straight", ["duration=20", "robot.plant=mujoco"]))
    assert phys.engine == "python" and "mujoco" in phys.engine_reason
    e = phys.trajectories["position_error"][:, 0]
    assert e[1000] < 2e-3  # 10 s
    assert e[-1] < 10e-6  # 20 s
    assert np.max(np.hypot(*(_xy(phys) - _xy(model)).T)) < 5e-3
    tm, tp = model.metrics["max_abs_torque"][0], phys.metrics["max_abs_torque"][0]
    assert abs(tp - tm) <= 0.01 * tm


def test_turtlebot_circle_tracks_and_reports_saturation() -> None:
    slow = simulate(load_scenario("paper-circle", TURTLE + [
        "robot.plant=mujoco", "reference.speed=0.15", "duration=30"]))
    assert slow.metrics["final_position_error_m"][0] < 2e-3
    assert slow.metrics["motor_saturated_fraction"][0] == 0.0
    # 0.21 m/s on r = 0.5 m asks the outer wheel for 7.4 rad/s; the motor gives 6.7 at most
    fast = simulate(load_scenario("paper-circle", TURTLE + [
        "robot.plant=mujoco", "reference.speed=0.21", "duration=10"]))
    assert fast.metrics["motor_saturated_fraction"][0] > 0.5


def test_paper_straight_ukf_on_mujoco_over_ten_seeds() -> None:
    s = load_scenario("paper-straight-ukf", ["robot.plant=mujoco", "robot.slip_std=0"])
    n = 10
    r = simulate(s, seeds=list(range(n)))
    assert np.all(r.metrics["final_position_error_m"] < 0.05)
    nees = r.metrics["nees_mean"]
    # the χ²(3) band of a run-average over n runs (the time average is tighter still): a
    # filter 3× overconfident (mean NEES ≈ 9) or conservative fails it. Measured: 3.06.
    lo, hi = chi2.ppf([0.025, 0.975], 3 * n) / n
    assert np.all(np.isfinite(nees)) and lo < np.mean(nees) < hi, (np.mean(nees), lo, hi)


def test_slip_episode_shows_on_encoders_and_the_gate_responds() -> None:
    base = ["robot.plant=mujoco", "robot.slip_std=0", "estimation.gate_prob=0.999",
            "duration=3"]
    episode = 'robot.faults.slip=[{t_start=0.0, t_end=1.0, fraction=0.8, wheel="both"}]'
    calm = simulate(load_scenario("paper-straight-ukf", base))
    slip = simulate(load_scenario("paper-straight-ukf", base + [episode]))
    # encoders (the wheels' joints) against the body's ground speed
    assert calm.metrics["max_slip_speed"][0] < 1e-3
    assert slip.metrics["max_slip_speed"][0] > 0.1
    assert calm.metrics["gate_rejections"][0] == 0
    assert slip.metrics["gate_rejections"][0] > 10


def test_slip_std_on_mujoco_is_one_line() -> None:
    with pytest.raises(ScenarioError, match="slip_std = 0.01 has no meaning"):
        load_scenario("paper-straight-ukf", ["robot.plant=mujoco"])


def test_a_member_on_mujoco_is_the_same_alone_and_in_a_batch() -> None:
    s = load_scenario("paper-straight-ukf", ["robot.plant=mujoco", "robot.slip_std=0",
                                             "duration=0.5"])
    batch = simulate(s, seeds=[3, 4, 5], keep=3)
    alone = simulate(s, seeds=[4], keep=1)
    for ch in ("x", "y", "theta", "v", "omega"):
        assert np.array_equal(batch.trajectories[ch][:, 1], alone.trajectories[ch][:, 0]), ch


@pytest.mark.parametrize("body", ["planar", "free"])
def test_a_kidnap_moves_the_chassis_by_the_jump(body: str) -> None:
    """robot.faults.kidnap on MuJoCo: the physics state's chassis is moved before the kidnap's
    step (k = 51: t_51 the first t_k ≥ 0.505 s), so the pose at t_k is the unkidnapped one
    plus (dx, dy, dθ) to rounding, the rows before it the same bits; and the robot drives on
    from there (its body velocity kept)."""
    from diffdrive.angles import wrap_angle

    base = TURTLE + ["reference.speed=0.15", "robot.plant=mujoco", "duration=0.8",
                     f"robot.mujoco.body={body}"]
    jump = (0.2, -0.1, 0.3)
    a = simulate(load_scenario("paper-circle", base))
    b = simulate(load_scenario("paper-circle", base + [
        f"robot.faults.kidnap=[{{t=0.505, dx={jump[0]}, dy={jump[1]}, dtheta={jump[2]}}}]"]))
    pa, pb = (np.column_stack([r.trajectories[c][:, 0] for c in ("x", "y", "theta")])
              for r in (a, b))
    assert np.array_equal(pa[:51], pb[:51])
    d = pb[51] - pa[51]
    d[2] = wrap_angle(d[2])
    assert np.allclose(d, jump, rtol=0.0, atol=1e-9), d
    for ch in ("v", "omega"):  # the body velocity kept
        assert b.trajectories[ch][51, 0] == a.trajectories[ch][51, 0], ch
    assert np.hypot(*(pb[52, :2] - pb[51, :2])) < 5e-3  # on from the moved pose, no snap back
