"""The MuJoCo plant against MuJoCo's own numbers (mj_fullM, mj_ray), the model plant on short
open-loop horizons where the physics must agree, and its invariants (N, threads, traps)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

pytest.importorskip("mujoco")
import mujoco  # noqa: E402

from diffdrive.models import kernels as mk  # noqa: E402
from diffdrive.models.params import get_preset  # noqa: E402
from diffdrive.plants.mjcf import (  # noqa: E402
    PRESETS,
    MujocoOptions,
    MujocoTrapWarning,
    build_mjcf,
    check,
    damping_time_constant,
)
from diffdrive.plants.mujoco import MujocoPlant  # noqa: E402
from diffdrive.sensors import WallMap  # noqa: E402

TB = PRESETS["turtlebot3-burger"]  # its dc motor enforces its wheel-rate limit
# MuJoCo's own contact defaults
MUJOCO_DEFAULTS = TB.with_(solref=(0.02, 1.0), solimp=(0.9, 0.95, 0.001, 0.5, 2.0),
                           impratio=1.0)
NONE = np.array([0.0, 0.0, 1.0, 1.0])  # no stuck wheel, no slip episode
PENTAGON = np.array([(0.0, 0.0), (2.0, 0.1), (1.6, 0.9), (2.2, 1.8), (1.0, 1.3), (0.2, 2.0),
                     (0.5, 1.0), (-0.3, 0.6)])  # non-convex, three reflex vertices


def _run(plant: MujocoPlant, cmd: np.ndarray, steps: int, faults: np.ndarray = NONE,
         eps: np.ndarray | None = None):
    n = plant.n
    plant.reset(np.zeros((n, 3)), np.zeros((n, 2)))
    e = np.zeros((n, 15)) if eps is None else eps
    out = None
    for k in range(steps):
        out = plant.step(k, cmd, faults, e)
    return out


@pytest.mark.parametrize("preset", ["xu2020", "ucla-pset", "turtlebot3-burger"])
def test_effective_inertia_is_robotparams_by_mj_fullM(preset: str) -> None:
    """Gᵀ M G over the rolling map (v, ω) → q̇ is diag(m, I), M from MuJoCo's mj_fullM."""
    rb = get_preset(preset)
    m = mujoco.MjModel.from_xml_string(build_mjcf(rb, MujocoOptions()))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)
    G = np.zeros((m.nv, 2))  # q = (x, y, z, yaw, φ_R, φ_L) at θ = 0
    G[0, 0], G[3, 1] = 1.0, 1.0
    G[4] = (1 / rb.r, rb.l / rb.r)
    G[5] = (1 / rb.r, -rb.l / rb.r)
    np.testing.assert_allclose(G.T @ M @ G, np.diag([rb.m, rb.I]), rtol=1e-12, atol=1e-15)


def test_ranges_match_wallmap_over_1000_poses() -> None:
    walls = WallMap.polygon(PENTAGON[::-1])  # given clockwise: WallMap re-orients
    rng = np.random.default_rng(3)
    pts = []
    while len(pts) < 1000:  # poses inside the arena
        p = rng.uniform((-0.3, 0.0), (2.2, 2.0))
        if walls.contains(p[None])[0]:
            pts.append(p)
    pose = np.column_stack([np.array(pts), rng.uniform(-math.pi, math.pi, 1000)])
    plant = MujocoPlant(get_preset("ucla-pset"), PRESETS["ucla-pset"], 0.01, 1000, walls=walls,
                        threads=1, kinematic=True)
    plant.reset(pose, np.zeros((1000, 2)))
    beams = np.array([0.0, 0.5 * math.pi, -2.0, 3.0])
    got = plant.ranges(beams, math.inf)
    want = walls.ray_distance(pose[:, None, :2], pose[:, 2:3] + beams)
    assert np.max(np.abs(got - want)) < 1e-9
    # clipped beyond max_range
    assert np.all(plant.ranges(beams, 0.3) <= 0.3)


def test_straight_and_spin_agree_with_plant_step() -> None:
    """Constant torques from rest for 1 s: the model plant is exact for these, so the physics
    must agree (no lateral force, no slip below the friction limit)."""
    rb = get_preset("xu2020")
    pp = mk.PlantParams(rb.m, rb.I, rb.l, rb.r, math.inf, math.inf, False, False, 0.0, 0.0,
                        0.0, False)
    for tau in ((1.0, 1.0), (0.5, -0.5), (0.7, 0.4)):
        plant = MujocoPlant(rb, MujocoOptions(), 0.01, 1, threads=1)
        got = _run(plant, np.array([[0.0, 0.0, *tau]]), 100)
        x = y = th = v = w = 0.0
        for _ in range(100):
            x, y, th, v, w, *_ = mk.plant_step(x, y, th, v, w, 0.0, 0.0, tau[0], tau[1],
                                               np.zeros(6), False, False, 1.0, 1.0, pp, 0.01)
        # pure straight and pure spin to 3e-4 (the wheels creep under traction); combined, the
        # lateral creep under the centripetal load costs a few 0.1 % (halving with the timestep)
        tol = 3e-4 if tau[0] * tau[1] < 0 or tau[0] == tau[1] else 5e-3
        np.testing.assert_allclose(got.V[0], (v, w), rtol=tol, atol=1e-6)
        np.testing.assert_allclose(got.Vg[0], (v, w), rtol=tol, atol=1e-6)
        dth = (got.pose[0, 2] - th + math.pi) % (2 * math.pi) - math.pi
        assert abs(dth) < 10 * tol * max(1.0, abs(th))


def test_results_do_not_depend_on_n_or_threads() -> None:
    rb = get_preset("turtlebot3-burger")
    rng = np.random.default_rng(1)
    cmd = np.column_stack([np.zeros((7, 2)), rng.uniform(-0.05, 0.05, (7, 2))])
    runs = []
    for n, th in ((7, 1), (7, 2)):
        plant = MujocoPlant(rb, TB, 0.01, n, threads=th)
        runs.append(_run(plant, cmd[:n], 30).pose)
    alone = MujocoPlant(rb, TB, 0.01, 1, threads=1)
    runs.append(_run(alone, cmd[3:4], 30).pose)
    assert np.array_equal(runs[0], runs[1])
    assert np.array_equal(runs[0][3], runs[2][0])


def test_stuck_wheel_locks_and_slip_episode_shows_on_encoders() -> None:
    rb = get_preset("xu2020")
    plant = MujocoPlant(rb, MujocoOptions(), 0.01, 1, threads=1)
    s = _run(plant, np.array([[0.0, 0.0, 2.0, 2.0]]), 50, faults=np.array([1.0, 0.0, 1.0, 1.0]))
    left = (s.V[0, 0] - rb.l * s.V[0, 1]) / rb.r
    assert abs(left) < 1e-3  # the left wheel does not turn: the robot pivots about it
    # and the ground holds it: the chassis' centre moves at l ω (a lock by damping alone, which
    # the contact solver does not see, let the wheel slide: 0.199 against l ω = 0.146 at 2 ms)
    assert s.V[0, 1] > 0.01 and s.Vg[0, 0] == pytest.approx(rb.l * s.Vg[0, 1], rel=1e-2)
    # almost no friction on both wheels while torque is applied: the wheels spin, the body not
    s = _run(plant, np.array([[0.0, 0.0, 20.0, 20.0]]), 50,
             faults=np.array([0.0, 0.0, 0.01, 0.01]))
    assert s.V[0, 0] > 5.0 * s.Vg[0, 0]


def test_dc_motor_saturates_at_no_load_speed() -> None:
    rb = get_preset("turtlebot3-burger")
    o = TB.with_(no_load_speed=rb.wheel_rate_max)
    plant = MujocoPlant(rb, o, 0.01, 1, threads=1)
    s = _run(plant, np.array([[0.0, 0.0, 1.4, 1.4]]), 300)
    assert s.V[0, 0] / rb.r == pytest.approx(rb.wheel_rate_max, rel=1e-2)
    assert s.V[0, 0] / rb.r <= rb.wheel_rate_max * (1 + 1e-9)  # never beyond it
    assert plant.saturated[0] > 100  # the envelope, not the command, set the torque


# ----------------------------------------------------------------------------- traps
def test_dt_must_be_whole_physics_steps() -> None:
    with pytest.raises(ValueError, match="whole number"):
        check(get_preset("xu2020"), MujocoOptions(timestep=0.003), 0.01)


def test_solref_below_two_timesteps_is_refused_because_mujoco_raises_it() -> None:
    rb = get_preset("xu2020")
    with pytest.raises(ValueError, match="silently raised"):
        check(rb, MujocoOptions(solref=(0.001, 1.0)), 0.01)
    # the reason: MuJoCo runs 0.25 × timestep exactly as 2 × timestep
    out = []
    ts = MujocoOptions().timestep
    for tc in (0.25 * ts, 2.0 * ts):
        m = mujoco.MjModel.from_xml_string(build_mjcf(rb, MujocoOptions(solref=(tc, 1.0))))
        d = mujoco.MjData(m)
        for _ in range(300):
            mujoco.mj_step(m, d)
        out.append(d.qpos.copy())
    assert np.array_equal(out[0], out[1])


def test_slip_std_and_high_com_are_refused() -> None:
    rb = get_preset("xu2020")
    with pytest.raises(ValueError, match="slip_std"):
        check(rb, MujocoOptions(), 0.01, slip_std=0.01)
    with pytest.raises(ValueError, match="flips"):
        check(rb, MujocoOptions(body="free", com_height=rb.r), 0.01)


def test_com_at_axle_height_flips_a_free_robot() -> None:
    """Why the check: with no casters and the centre of mass on the axle, the motors'
    reaction turns the chassis over; below the axle it hangs like a pendulum."""
    rb = get_preset("turtlebot3-burger")
    tilt = []
    for h in (0.2 * rb.r, 1.0 * rb.r):
        o = MujocoOptions(body="free", com_height=h)
        m = mujoco.MjModel.from_xml_string(build_mjcf(rb, o))
        d = mujoco.MjData(m)
        d.ctrl[:] = 0.05
        up = 1.0
        for _ in range(1000):
            mujoco.mj_step(m, d)
            up = min(up, 1 - 2 * (d.qpos[4] ** 2 + d.qpos[5] ** 2))  # chassis z · world z
        tilt.append(up)
    assert tilt[0] > 0.9 and tilt[1] < 0.0


def test_soft_solref_warns_that_wheels_sink() -> None:
    rb = get_preset("turtlebot3-burger")
    with pytest.warns(MujocoTrapWarning, match="sink"):
        MujocoPlant(rb, MUJOCO_DEFAULTS, 0.01, 1, threads=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        p = MujocoPlant(rb, TB, 0.01, 1, threads=1)
    assert p.sink < 1e-3 * rb.r


def test_casters_on_the_ground_take_the_load_and_warn() -> None:
    rb = get_preset("xu2020")
    with pytest.warns(MujocoTrapWarning, match="casters carry"):
        p = MujocoPlant(rb, MujocoOptions(body="free", casters=True, caster_clearance=0.0),
                        0.01, 1, threads=1)
    assert p.caster_load > 0.5


def test_cylinder_wheels_warn_and_scrub() -> None:
    """On a turn the cylinder's two rim contacts resist the yaw: its heading falls behind the
    sphere's (and the model's), and the gap grows with time."""
    rb = get_preset("turtlebot3-burger")
    cmd = np.array([[0.0, 0.0, 0.02, -0.02]])
    with pytest.warns(MujocoTrapWarning, match="cylinder"):
        cyl = MujocoPlant(rb, TB.with_(wheel="cylinder"), 0.01, 1, threads=1)
    sph = MujocoPlant(rb, TB, 0.01, 1, threads=1)
    gaps = []
    for steps in (20, 60):
        gaps.append(abs(_run(sph, cmd, steps).V[0, 1] - _run(cyl, cmd, steps).V[0, 1]))
    assert gaps[1] > gaps[0] > 0.0


def test_missing_mujoco_is_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    from diffdrive.plants.mujoco import import_mujoco
    from diffdrive.scenario.loader import ScenarioError, load_scenario

    monkeypatch.setitem(sys.modules, "mujoco", None)  # import mujoco now raises ImportError
    with pytest.raises(ImportError, match=r"pip install 'diffdrive\[mujoco\]'"):
        import_mujoco()
    with pytest.raises(ScenarioError, match=r"needs the mujoco package: pip install"):
        load_scenario("paper-straight", ["robot.plant=mujoco"])


def test_a_users_mjcf_file_runs_like_the_generated_one(tmp_path) -> None:
    """A user's model is found by its joint, actuator and body names; the generated model
    written to a file and loaded back steps to the same bits."""
    rb = get_preset("turtlebot3-burger")
    path = tmp_path / "robot.xml"
    path.write_text(build_mjcf(rb, TB))
    cmd = np.array([[0.0, 0.0, 0.02, 0.01]])
    a = _run(MujocoPlant(rb, TB, 0.01, 1, threads=1), cmd, 20)
    b = _run(MujocoPlant(rb, TB.with_(mjcf=str(path)), 0.01, 1, threads=1), cmd, 20)
    assert np.array_equal(a.pose, b.pose) and np.array_equal(a.V, b.V)
    with pytest.raises(ValueError, match="needs joints"):
        MujocoPlant(rb, TB.with_(mjcf=str(path), joints=("a", "b")), 0.01, 1, threads=1)


def test_an_ideal_motor_does_not_enforce_the_wheel_rate_limit() -> None:
    rb = get_preset("turtlebot3-burger")
    with pytest.warns(MujocoTrapWarning, match="not enforced"):
        check(rb, MujocoOptions(motor="ideal"), 0.01)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check(rb, TB.with_(no_load_speed=6.0), 0.01)
        check(rb, MujocoOptions(motor="ideal"), 0.01, kinematic=True)  # servos: limited command


# ----------------------------------------------------------------------------- speed settings
def test_damping_time_constant_is_the_decay_mujoco_shows() -> None:
    """With the voltage at zero, the dc motors' back-EMF alone brakes a rolling (spinning)
    TurtleBot: v (ω) decays as exp(−t/τ) with τ = m r²/(2b) (I r²/(2b l²)), b = stall_torque /
    no_load_speed, at a timestep 1/20 of τ. Slow enough that friction never limits it."""
    rb = get_preset("turtlebot3-burger")
    h = 1e-4
    b = TB.stall_torque / TB.no_load_speed
    tau_w, what = damping_time_constant(rb, TB)  # the shorter of the two: the yaw's
    assert what == "ω" and damping_time_constant(rb, MujocoOptions()) == (math.inf, "")
    tau = {"v": rb.m * rb.r**2 / (2 * b), "ω": tau_w}
    for what, V, dof in (("v", (0.01, 0.0), 0), ("ω", (0.0, 0.1), 3)):
        plant = MujocoPlant(rb, TB.with_(timestep=h), 10 * h, 1, threads=1)
        plant.reset(np.zeros((1, 3)), np.array([V]))
        m, d = plant.model, mujoco.MjData(plant.model)
        mujoco.mj_setState(m, d, plant.state[0], mujoco.mjtState.mjSTATE_FULLPHYSICS.value)
        n = round(tau[what] / h)
        for _ in range(n):
            mujoco.mj_step(m, d)  # d.ctrl = 0: no voltage
        assert d.qvel[dof] / max(V) == pytest.approx(math.exp(-n * h / tau[what]), rel=0.05)


def test_a_timestep_above_the_damping_time_constant_warns_and_the_wheels_slip() -> None:
    """MuJoCo integrates the motors' damping implicitly but solves the contacts without it: at
    a timestep above τ (1.7 ms on the TurtleBot) the wheels slip against their own motors."""
    rb = get_preset("turtlebot3-burger")
    with pytest.warns(MujocoTrapWarning, match="slip against their motors"):
        check(rb, TB.with_(timestep=0.002), 0.01)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check(rb, TB, 0.01)  # the preset's 1 ms
    slip = []
    for h in (0.0005, 0.002):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", MujocoTrapWarning)
            plant = MujocoPlant(rb, TB.with_(timestep=h), 0.01, 1, threads=1)
        plant.reset(np.zeros((1, 3)), np.zeros((1, 2)))
        worst = 0.0
        for k in range(30):
            s = plant.step(k, np.array([[0.0, 0.0, 0.03, 0.01]]), NONE, np.zeros((1, 15)))
            worst = max(worst, abs(s.V[0, 1] - s.Vg[0, 1]))  # the wheels' ω against the body's
        slip.append(worst)
    assert slip[1] > 10.0 * slip[0], slip


def test_the_wheels_touch_the_ground_only() -> None:
    """xu2020's spheres (l = r = 1 m) touch each other at the axle's centre; MuJoCo's contact
    list at rest holds the two wheel–ground contacts and no other."""
    rb = get_preset("xu2020")
    m = mujoco.MjModel.from_xml_string(build_mjcf(rb, MujocoOptions()))
    d = mujoco.MjData(m)
    for _ in range(200):
        mujoco.mj_step(m, d)
    ground = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "ground")
    pairs = sorted(tuple(sorted((int(c.geom1), int(c.geom2)))) for c in d.contact[:d.ncon])
    wheels = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"wheel_{s}_geom")
              for s in ("right", "left")]
    assert pairs == sorted(tuple(sorted((ground, w))) for w in wheels)


def test_the_rollout_hooks_keep_the_physics_and_are_put_back() -> None:
    """Within HOOKS.held MuJoCo's profiler clock is off (mjData.timer stays at zero) and its
    warnings are collected; after it, both are as before; the plant's bits do not change."""
    from diffdrive.plants import mujoco as pm

    rb = get_preset("xu2020")
    m = mujoco.MjModel.from_xml_string(build_mjcf(rb, MujocoOptions()))

    def timed() -> float:
        d = mujoco.MjData(m)
        for _ in range(5):
            mujoco.mj_step(m, d)
        return float(d.timer[mujoco.mjtTimer.mjTIMER_STEP].duration)

    warn = mujoco.get_mju_user_warning()
    assert timed() > 0.0
    with pm.HOOKS.held(mujoco) as messages:
        with pm.HOOKS.held(mujoco):
            pass
        assert timed() == 0.0  # the inner exit did not put the clock back
        d = mujoco.MjData(m)
        d.qvel[0] = 1e11  # above mjMAXVAL: MuJoCo warns
        mujoco.mj_step(m, d)
        assert messages and "QVEL" in messages[0]
    assert timed() > 0.0 and mujoco.get_mju_user_warning() is warn
    cmd = np.array([[0.0, 0.0, 0.7, 0.4]])
    a = _run(MujocoPlant(rb, MujocoOptions(), 0.01, 1, threads=1), cmd, 20)

    class Unhooked:
        @staticmethod
        def held(mj):
            return __import__("contextlib").nullcontext([])

    saved, pm.HOOKS = pm.HOOKS, Unhooked()
    try:
        b = _run(MujocoPlant(rb, MujocoOptions(), 0.01, 1, threads=1), cmd, 20)
    finally:
        pm.HOOKS = saved
    assert np.array_equal(a.pose, b.pose) and np.array_equal(a.V, b.V)


def test_a_diverged_member_stays_diverged_and_writes_no_log(tmp_path, monkeypatch) -> None:
    """A member whose state MuJoCo calls unstable keeps it (MuJoCo's auto-reset would put it
    back at the origin, at rest, and the run would go on), the other members do not notice,
    MuJoCo's warning is one RuntimeWarning, and no MUJOCO_LOG.TXT appears."""
    monkeypatch.chdir(tmp_path)
    rb = get_preset("xu2020")
    pose0, V0 = np.array([[1.0, 2.0, 0.0]] * 2), np.array([[0.5, 0.0]] * 2)
    runs = []
    for bad in (True, False):
        plant = MujocoPlant(rb, MujocoOptions(), 0.01, 2, threads=2)
        plant.reset(pose0, V0)
        if bad:
            plant.state[0, plant._qvel0] = 1e11  # x's rate above mjMAXVAL
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            for k in range(3):
                out = plant.step(k, np.zeros((2, 4)), NONE, np.zeros((2, 15)))
        runs.append((out.pose, [str(w.message) for w in caught if w.category is RuntimeWarning]))
    (bad_pose, bad_warn), (good_pose, good_warn) = runs
    assert not np.isfinite(bad_pose[0, 0]) or abs(bad_pose[0, 0]) > 1e6  # the loop's bound
    assert np.array_equal(bad_pose[1], good_pose[1])
    assert bad_warn and "unstable" in bad_warn[0] and not good_warn
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
