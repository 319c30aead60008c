"""The closed loop against the paper's claims, closed forms and invariants (issue: foundation)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from diffdrive.control import kinematic_command, shunting_step, torque_law, tracking_error
from diffdrive.models import get_preset
from diffdrive.scenario import load_scenario
from diffdrive.sim.build import build_reference
from diffdrive.sim.engine import simulate


def run(name, *sets, **kw):
    return simulate(load_scenario(name, list(sets)), **kw)


def slowest_shunting_rate(A, B):
    """Linearised longitudinal loop ė_D = −v_s, v̇_s = −A v_s + B e_D: s² + A s + B = 0."""
    return (-A + math.sqrt(A * A - 4 * B)) / 2


def test_paper_straight_converges_at_10_and_20_s():
    r10 = run("paper-straight")
    assert r10.status[0] == "ok"
    assert r10.metrics["final_position_error_m"][0] < 5e-3
    r20 = run("paper-straight", "duration=20")
    assert r20.metrics["final_position_error_m"][0] < 1e-4


def log_slope(t, e, t0, t1):
    m = (t >= t0) & (t <= t1)
    return np.polyfit(t[m], np.log(e[m]), 1)[0]


def test_slowest_mode_is_the_shunting_neuron():
    tr = run("paper-straight", "duration=20").member_trajectory(0)
    rate = log_slope(tr["t"], tr["position_error"], 8.0, 18.0)
    expected = slowest_shunting_rate(5.0, 3.0)  # −0.697
    assert expected == pytest.approx(-0.697, abs=1e-3)
    assert rate == pytest.approx(expected, rel=0.05)
    conv = run("paper-straight", "duration=20", "controller.kinematic=backstepping")
    tc = conv.member_trajectory(0)
    assert conv.metrics["final_position_error_m"][0] < 1e-4
    # lateral mode s² + C3 s + C2 (−1 ± 2i) now dominates: faster than the neuron
    assert log_slope(tc["t"], tc["position_error"], 4.0, 12.0) < rate - 0.2


def test_engine_matches_independent_filterpy_free_loop():
    from benchmarks.baseline_filterpy import run_baseline

    base = run_baseline(use_filters=False, noise=False)
    tr = run("paper-straight").member_trajectory(0)
    for k in ("x", "y", "theta", "v", "omega", "v_s", "tau_R", "tau_L"):
        np.testing.assert_allclose(tr[k], np.asarray(base[k]), atol=1e-12, rtol=0, err_msg=k)


@pytest.mark.parametrize("preset", ["paper-straight", "paper-circle", "speed-jump", "figure8"])
def test_shunting_bound_on_every_step(preset):
    s = load_scenario(preset, ["duration=5"])
    rng = np.random.default_rng(7)
    n = 40
    poses = np.asarray(s.robot.initial_pose) + rng.normal(0, [5, 5, 1.5], (n, 3))
    r = simulate(s, seeds=list(range(n)), initial_poses=poses, keep=n)
    c = s.controller
    t = np.arange(s.steps + 1) * s.dt
    v_d_max = float(np.abs(build_reference(s)(t).v).max())  # the reference's own speed
    vs = r.trajectories["v_s"]
    assert vs.min() >= -c.D and vs.max() <= c.B
    assert np.abs(r.trajectories["v_cmd"]).max() <= max(c.B, c.D) + v_d_max + 1e-12
    assert (r.metrics["v_s_min"] >= -c.D).all() and (r.metrics["v_s_max"] <= c.B).all()


def test_speed_jump_conventional_grows_bioinspired_bounded():
    peaks = {}
    for kind in ("backstepping", "bioinspired"):
        peaks[kind] = []
        for e0 in (1.0, 5.0, 20.0):
            r = run("speed-jump", f"reference.start=[{e0}, 0.0]", "duration=3",
                    f"controller.kinematic={kind}")
            peaks[kind].append(r.metrics["max_abs_v_cmd"][0])
    conv, bio = np.array(peaks["backstepping"]), np.array(peaks["bioinspired"])
    # the conventional command starts at C1 e_D(0) + v_d and grows linearly with the error
    e0 = np.array([1.0, 5.0, 20.0])
    assert np.all(conv >= 5.0 * e0 + 1.0 - 1e-9)
    np.testing.assert_allclose(conv / e0, 5.0, rtol=0.25)
    assert (bio <= 3.0 + 1.0).all()
    assert np.all(np.diff(conv) > 0)


def kinematic_scenario(dt):
    return load_scenario("paper-straight", ["robot.mode=kinematic", "controller.dynamic=none",
                                            f"dt={dt}", "duration=4"])


@settings(max_examples=25, deadline=None)
@given(ex=st.floats(-3, 3), ey=st.floats(-3, 3), eth=st.floats(-1.5, 1.5),
       kind=st.sampled_from(["bioinspired", "backstepping"]))
def test_v1_does_not_increase_beyond_dt_squared(ex, ey, eth, kind):
    # reference at t=0 is (0, 4, 0); put the robot at the given error from it
    dt = 0.01
    s = kinematic_scenario(dt)
    pose = np.array([[-ex, 4.0 - ey, -eth]])
    s2 = s.model_copy(update={"controller": s.controller.model_copy(update={"kinematic": kind})})
    r = simulate(s2, initial_poses=pose)
    assert r.metrics["lyapunov_max_increase"][0] <= 60.0 * dt**2


def test_v1_increase_scales_with_dt_squared():
    rng = np.random.default_rng(3)
    n = 50
    e = rng.uniform(-3, 3, (n, 3)) * [1, 1, 0.5]
    poses = np.column_stack([-e[:, 0], 4 - e[:, 1], -e[:, 2]])
    inc = [simulate(kinematic_scenario(dt), seeds=list(range(n)), initial_poses=poses,
                    keep=0).metrics["lyapunov_max_increase"].max() for dt in (0.02, 0.01)]
    assert inc[1] < inc[0] / 3.0  # second order: halving dt quarters it


def test_torque_law_gives_exponential_velocity_error():
    p = get_preset("xu2020")
    rng = np.random.default_rng(0)
    n = 100
    v_r, w_r, vdot, wdot, v, w = rng.normal(size=(6, n))
    tau = torque_law(v_r, w_r, vdot, wdot, v, w, 5.0, 5.0, p)
    acc_v = (tau[:, 0] + tau[:, 1]) / (p.m * p.r)
    acc_w = p.l * (tau[:, 0] - tau[:, 1]) / (p.I * p.r)
    # ė_v = v̇_r − v̇ = −C4 e_v and ė_ω = −C5 e_ω on the nominal model
    np.testing.assert_allclose(vdot - acc_v, -5.0 * (v_r - v), atol=1e-12)
    np.testing.assert_allclose(wdot - acc_w, -5.0 * (w_r - w), atol=1e-12)


def test_velocity_error_decays_at_C4_in_the_loop():
    tr = run("paper-straight", "duration=2", "dt=0.001").member_trajectory(0)
    e_v = tr["v_cmd"] - tr["v"]
    e_w = tr["omega_cmd"] - tr["omega"]
    t = tr["t"]
    k = np.searchsorted(t, 0.5)
    # with ZOH the discrete loop gives e_v(t) ≈ e_v(0) e^{−C4 t} to O(dt)
    np.testing.assert_allclose(e_v[k], e_v[0] * np.exp(-5.0 * t[k]), rtol=0.02, atol=1e-4)
    np.testing.assert_allclose(e_w[k], e_w[0] * np.exp(-5.0 * t[k]), rtol=0.02, atol=1e-3)


def test_analytic_command_derivative_matches_finite_difference():
    # v̇_r, ω̇_r from the error dynamics equal the time derivative along the true motion
    rng = np.random.default_rng(5)
    pose = rng.normal(size=(1, 3))
    V = np.array([[0.8, 0.3]])
    v_s = np.array([0.4])
    h = 1e-6
    from diffdrive.references import Circle
    ref = Circle((0, 0), 3.0, 1.0)

    def command(t, pose, v_s):
        r = ref(np.array(t))
        e = tracking_error(pose, r.x, r.y, r.theta)
        return kinematic_command("bioinspired", e, v_s, V[:, 0], V[:, 1], r.v, r.omega,
                                 r.v_dot, r.omega_dot, 5, 5, 2, 5, 3, 3), e

    c0, e0 = command(0.0, pose, v_s)
    rate = np.array([V[0, 0] * np.cos(pose[0, 2]), V[0, 0] * np.sin(pose[0, 2]), V[0, 1]])
    vs_dot = -5 * v_s + (3 - v_s) * max(e0.e_D[0], 0) - (3 + v_s) * max(-e0.e_D[0], 0)
    cp, _ = command(h, pose + h * rate, v_s + h * vs_dot)
    cm, _ = command(-h, pose - h * rate, v_s - h * vs_dot)
    np.testing.assert_allclose(c0.v_r_dot, (cp.v_r - cm.v_r) / (2 * h), rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(c0.omega_r_dot, (cp.omega_r - cm.omega_r) / (2 * h), rtol=1e-6,
                               atol=1e-8)


def test_shunting_step_is_exact_for_held_error():
    # closed form of the linear ODE v̇ = −a v + b against a fine RK4 integration
    v, e = np.array([0.5, -1.0, 2.9]), np.array([2.0, -0.5, 10.0])
    got = shunting_step(v, e, 5.0, 3.0, 3.0, 0.1)
    x = v.copy()
    n = 10000
    for _ in range(n):
        def f(y):
            return -5 * y + (3 - y) * np.maximum(e, 0) - (3 + y) * np.maximum(-e, 0)
        k1 = f(x)
        k2 = f(x + 0.05 / n * k1 * 1)
        k2 = f(x + 0.5 * 0.1 / n * k1)
        k3 = f(x + 0.5 * 0.1 / n * k2)
        k4 = f(x + 0.1 / n * k3)
        x = x + 0.1 / n / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    np.testing.assert_allclose(got, x, atol=1e-12)


def test_batch_equals_single_runs():
    s = load_scenario("paper-circle", ["duration=4"])
    rng = np.random.default_rng(11)
    n = 12
    poses = np.asarray(s.robot.initial_pose) + rng.normal(0, [1, 1, 0.5], (n, 3))
    seeds = list(range(100, 100 + n))
    batch = simulate(s, seeds=seeds, initial_poses=poses, keep=n)
    for i in range(n):
        one = simulate(s, seeds=[seeds[i]], initial_poses=poses[i:i + 1])
        for k, v in one.trajectories.items():
            np.testing.assert_allclose(batch.trajectories[k][:, i], v[:, 0], atol=1e-12,
                                       rtol=0, err_msg=k)
        for k, v in one.metrics.items():
            np.testing.assert_allclose(batch.metrics[k][i], v[0], atol=1e-12, err_msg=k)


def test_kinematic_mode_applies_command_directly():
    r = run("paper-straight", "robot.mode=kinematic", "controller.dynamic=none", "duration=1")
    tr = r.member_trajectory(0)
    # the velocity at step k+1 is the command of step k
    np.testing.assert_allclose(tr["v"][1:], tr["v_cmd"][:-1], atol=1e-15)
    np.testing.assert_allclose(tr["omega"][1:], tr["omega_cmd"][:-1], atol=1e-15)
    assert np.all(tr["tau_R"] == 0)


def test_saturation_limits_command_and_torque():
    r = run("speed-jump", "controller.kinematic=backstepping", "controller.v_max=2.0",
            "robot.tau_max=50", "duration=3")
    assert r.metrics["max_abs_v_cmd"][0] <= 2.0
    assert r.metrics["max_abs_torque"][0] <= 50.0


def test_disturbances_are_seeded_and_change_the_run():
    a = run("paper-straight", "robot.torque_noise_std=0.5", "robot.slip_std=0.05")
    b = run("paper-straight", "robot.torque_noise_std=0.5", "robot.slip_std=0.05")
    c = run("paper-straight", "robot.torque_noise_std=0.5", "robot.slip_std=0.05", "seed=1")
    clean = run("paper-straight")
    np.testing.assert_array_equal(a.trajectories["x"], b.trajectories["x"])
    assert not np.array_equal(a.trajectories["x"], c.trajectories["x"])
    assert not np.array_equal(a.trajectories["x"], clean.trajectories["x"])
    assert a.metrics["final_position_error_m"][0] < 0.1


def test_wheel_rate_limit_in_kinematic_mode():
    s = ["robot.mode=kinematic", "controller.dynamic=none", "robot.wheel_rate_max=2.0",
         "controller.kinematic=backstepping", "duration=2"]
    tr = run("speed-jump", *s).member_trajectory(0)
    p = get_preset("xu2020")
    right = (tr["v"] + p.l * tr["omega"]) / p.r
    left = (tr["v"] - p.l * tr["omega"]) / p.r
    assert np.abs(right).max() <= 2.0 + 1e-12 and np.abs(left).max() <= 2.0 + 1e-12
