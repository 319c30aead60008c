"""The Gymnasium environments against ``simulate`` (the compiled loop) and gymnasium's checker."""

from __future__ import annotations

import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from diffdrive.envs import (
    OBS_FIELDS,
    BioinspiredPolicy,
    DiffDriveTrackingEnv,
    DiffDriveVectorEnv,
    TrackingReward,
    episode_seed,
)
from diffdrive.sim.engine import simulate
from diffdrive.sim.noise import derive_seeds

TOL = 1e-12
# a small arena that random actions leave at different steps (kinematic: velocity actions)
KINEMATIC = ["robot.mode=kinematic", "controller.dynamic=none"]
ARENA = [*KINEMATIC, "duration=1", "arena.center=[0.0, 3.0]", "arena.width=0.6",
         "arena.height=0.6", "robot.initial_pose_std=[0.05, 0.05, 0.1]"]


def _col(name: str) -> int:
    return OBS_FIELDS.index(name)


@pytest.mark.parametrize("overrides, action", [
    (["duration=0.3"], "velocity"),
    (["duration=0.3"], "torque"),
    (["duration=0.3", *KINEMATIC], "velocity"),
])
def test_check_env(overrides: list[str], action: str) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the checker's warnings are failures here, except
        # its advice to normalise the action Box: the default actions are physical units
        # (normalize_actions=True gives [-1, 1]: tests/envs/test_render.py checks it warning-free)
        warnings.filterwarnings("ignore", message=".*symmetric and normalized space")
        check_env(DiffDriveTrackingEnv("paper-straight", overrides, action=action),
                  skip_render_check=True)


def test_registered_make() -> None:
    env = gym.make("DiffDriveTracking-v0", scenario="paper-straight", overrides=["duration=0.1"])
    obs, _ = env.reset(seed=1)
    assert obs.shape == (len(OBS_FIELDS),)
    venv = gym.make_vec("DiffDriveTracking-v0", num_envs=3, vectorization_mode="vector_entry_point",
                        overrides=["duration=0.1"])
    assert isinstance(venv.unwrapped, DiffDriveVectorEnv)
    assert venv.reset(seed=1)[0].shape == (3, len(OBS_FIELDS))


def test_bioinspired_policy_matches_run() -> None:
    """The paper's law as a policy in the single env gives ``diffdrive run paper-straight``:
    every metric and every trajectory row (the command of row T, which moves nothing, is the
    last action held, so it is compared on rows 0 … T − 1)."""
    env = DiffDriveTrackingEnv("paper-straight", action="command")
    pol = BioinspiredPolicy(env.scenario, "command")
    obs, _ = env.reset(seed=env.scenario.seed)
    done = False
    while not done:
        obs, _, term, trunc, _ = env.step(pol(obs))
        done = term or trunc
    assert trunc and not term
    got, ref = env.result(), simulate(env.scenario)
    assert ref.engine == "compiled"
    for k, v in ref.metrics.items():
        np.testing.assert_allclose(got.metrics[k], v, rtol=TOL, atol=TOL, err_msg=k)
    assert got.metrics["final_position_error_m"][0] < 0.01  # the run converges
    held = {"v_cmd", "omega_cmd", "tau_R", "tau_L", "V2"}
    for ch, v in ref.trajectories.items():
        rows = slice(0, -1) if ch in held else slice(None)
        np.testing.assert_allclose(got.trajectories[ch][rows], v[rows], rtol=TOL, atol=TOL,
                                   err_msg=ch)


@pytest.mark.parametrize("name, overrides, action, channels", [
    ("paper-straight", ["duration=2", *KINEMATIC], "velocity",
     {"e_D": "e_D", "e_L": "e_L", "e_theta": "e_theta", "x_hat": "x", "y_hat": "y",
      "theta_hat": "theta", "v": "v", "omega": "omega"}),
    ("paper-straight-ukf", ["duration=2"], "command",
     {"x_hat": "x_hat", "y_hat": "y_hat", "theta_hat": "theta_hat", "v": "v_hat",
      "omega": "omega_hat"}),
])
def test_vector_bioinspired_matches_simulate(name: str, overrides: list[str], action: str,
                                             channels: dict[str, str]) -> None:
    """Member i of the vector env after reset(seed=S) is member i of
    simulate(seeds=derive_seeds(S, N)), observation by observation."""
    N, S = 3, 11
    env = DiffDriveVectorEnv(N, name, overrides, action=action)
    pol = BioinspiredPolicy(env.scenario, action)
    obs, _ = env.reset(seed=S)
    seen = [obs]
    for _ in range(env.scenario.steps):
        obs, _, term, trunc, info = env.step(pol(obs))
        seen.append(obs)
    assert trunc.all() and not term.any() and list(info["status"]) == ["ok"] * N
    X = np.stack(seen)  # (T + 1, N, OBS_DIM)
    ref = simulate(env.scenario, seeds=derive_seeds(S, N))
    for field, ch in channels.items():
        np.testing.assert_allclose(X[:, :, _col(field)], ref.trajectories[ch], rtol=TOL,
                                   atol=TOL, err_msg=field)
    final = np.hypot(X[-1, :, _col("e_D")], X[-1, :, _col("e_L")])
    if "e_D" in channels:  # without estimation the observed errors are the truth's
        np.testing.assert_allclose(final, ref.metrics["final_position_error_m"], rtol=TOL)
    # the next step is the autoreset (NEXT_STEP): the first observation, reward 0
    obs, rew, term, trunc, _ = env.step(pol(obs))
    assert (obs[:, _col("t")] == 0).all() and (rew == 0).all() and not (term | trunc).any()
    assert len(env._cohorts) == 1  # all N envs again in one batch: one python_step per step


def test_random_policy_and_autoreset_per_member() -> None:
    """Random actions leave a small arena at different steps: each terminated env restarts
    alone (its next episode is that of a single env with the chain's seed), the others go on."""
    N, S = 6, 5
    env = DiffDriveVectorEnv(N, "paper-straight", ARENA)
    env.action_space.seed(0)
    obs, _ = env.reset(seed=S)
    follow, acts, first = -1, [], None
    for _ in range(150):
        a = env.action_space.sample()
        if follow >= 0:
            acts.append(a[follow])
        prev_t = obs[:, _col("t")].copy()
        obs, rew, term, trunc, info = env.step(a)
        assert np.isfinite(obs).all() and np.isfinite(rew).all()
        if follow < 0 and term.any():
            follow = int(np.flatnonzero(term)[0])
            assert info["status"][follow] == "left_arena"
            others = ~term
        elif follow >= 0 and first is None:
            first = obs[follow].copy()  # the restarted episode's first observation
            assert first[_col("t")] == 0.0
            # the others' clocks went on
            live = others & (prev_t > 0)
            np.testing.assert_allclose(obs[live, _col("t")], prev_t[live] + 0.01, rtol=1e-12)
            acts, track = [], [first]
        elif first is not None:
            track.append(obs[follow].copy())
            if term[follow] or trunc[follow] or len(track) == 10:
                break
    assert first is not None and len(track) >= 5, "no env left the arena and went on"
    single = DiffDriveTrackingEnv("paper-straight", ARENA)
    o, _ = single.reset(seed=episode_seed(derive_seeds(S, N)[follow], 1))
    np.testing.assert_array_equal(o, track[0])
    for a, want in zip(acts, track[1:], strict=False):
        o, *_ = single.step(a)
        np.testing.assert_allclose(o, want, rtol=TOL, atol=TOL)


def test_same_step_and_disabled_modes() -> None:
    env = DiffDriveVectorEnv(2, "paper-straight", ["duration=0.02"], autoreset_mode="SameStep")
    env.reset(seed=0)
    env.step(np.zeros((2, 2)))
    obs, _, _, trunc, info = env.step(np.zeros((2, 2)))
    assert trunc.all() and (obs[:, _col("t")] == 0).all()
    assert all(f[_col("t")] == pytest.approx(0.02) for f in info["final_obs"])

    env = DiffDriveVectorEnv(2, "paper-straight", ["duration=0.02"], autoreset_mode="Disabled")
    env.reset(seed=0)
    env.step(np.zeros((2, 2)))
    env.step(np.zeros((2, 2)))
    with pytest.raises(RuntimeError, match="reset_mask"):
        env.step(np.zeros((2, 2)))
    obs, _ = env.reset(options={"reset_mask": np.array([True, False])})
    assert obs[0, _col("t")] == 0.0 and obs[1, _col("t")] == pytest.approx(0.02)
    with pytest.raises(RuntimeError, match=r"envs \[1\] ended"):
        env.step(np.zeros((2, 2)))


def test_seeds_reproducible() -> None:
    N = 3
    env = DiffDriveVectorEnv(N, "paper-straight-ukf", ["duration=0.1"])
    a = np.tile([1.0, 0.1], (N, 1))
    runs = []
    for _ in range(2):
        obs, _ = env.reset(seed=4)
        runs.append([obs] + [env.step(a)[0] for _ in range(5)])
    np.testing.assert_array_equal(np.stack(runs[0]), np.stack(runs[1]))
    single = DiffDriveTrackingEnv("paper-straight-ukf", ["duration=0.1"])
    for i, s in enumerate(derive_seeds(4, N)):
        o, _ = single.reset(seed=s)
        np.testing.assert_array_equal(o, runs[0][0][i])
        for k in range(5):
            o, *_ = single.step(a[i])
            np.testing.assert_allclose(o, runs[0][k + 1][i], rtol=TOL, atol=TOL)
    assert not np.array_equal(runs[0][0][0], runs[0][0][1])  # members differ


def test_reward_default_and_callable() -> None:
    seen = {}

    def mine(errors: np.ndarray, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        seen["shapes"] = errors.shape, obs.shape, action.shape
        return -np.abs(errors[:, 1])

    env = DiffDriveVectorEnv(4, "paper-straight", ["duration=0.1"], reward=mine)
    env.reset(seed=0)
    a = np.tile([0.5, 0.2], (4, 1))
    obs, rew, *_ = env.step(a)
    assert seen["shapes"] == ((4, 3), (4, len(OBS_FIELDS)), (4, 2))
    np.testing.assert_array_equal(rew, -np.abs(obs[:, _col("e_L")]))
    env = DiffDriveVectorEnv(4, "paper-straight", ["duration=0.1"])
    env.reset(seed=0)
    obs, rew, *_ = env.step(a)
    e = obs[:, :3]  # no estimation: the observed errors are the true ones
    want = -(e[:, 0] ** 2 + e[:, 1] ** 2) - (1 - np.cos(e[:, 2])) - 1e-3 * (a ** 2).sum(axis=1)
    np.testing.assert_allclose(rew, want, rtol=1e-14)
    assert TrackingReward(heading_weight=0, effort_weight=0)(e, obs, a) == pytest.approx(
        -(e[:, 0] ** 2 + e[:, 1] ** 2))


@pytest.mark.parametrize("kwargs, match", [
    ({"action": "wheels"}, "action: 'wheels'; expected one of"),
    ({"action": "torque", "overrides": KINEMATIC}, "needs robot.mode"),
    ({"action_high": [1.0]}, "action_high"),
    ({"overrides": ["controller.C9=1"]}, "C9"),
])
def test_bad_options(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        DiffDriveTrackingEnv("paper-straight", **kwargs)


def test_bad_vector_input() -> None:
    with pytest.raises(ValueError, match="num_envs"):
        DiffDriveVectorEnv(0)
    with pytest.raises(ValueError, match="autoreset_mode"):
        DiffDriveVectorEnv(2, autoreset_mode="Sometimes")
    env = DiffDriveVectorEnv(2, "paper-straight", ["duration=0.1"])
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action: shape \(2, 3\); expected \(2, 2\)"):
        env.step(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="reset_mask"):
        env.reset(options={"reset_mask": np.array([1, 0])})


def test_missing_gymnasium_message() -> None:
    code = ("import sys; sys.modules['gymnasium'] = None\n"
            "try:\n    import diffdrive.envs\nexcept ImportError as e:\n    print(e)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "diffdrive.envs needs gymnasium: pip install 'diffdrive[gym]'"


def test_api_example_runs() -> None:
    """The worked example of docs/api.md, as written."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[2] / "docs" / "api.md").read_text()
    section = text.split("## Gymnasium environments", 1)[1]
    code = section.split("```python\n", 1)[1].split("```", 1)[0]
    ns: dict = {}
    exec(compile(code, "docs/api.md", "exec"), ns)
    # what its comments say: env i is member i of derive_seeds(7, 100) under the paper's law
    venv, obs = ns["venv"], ns["obs"]
    ref = simulate(venv.scenario, seeds=derive_seeds(7, 100), keep=100)
    for field in ("x_hat", "y_hat", "theta_hat"):
        np.testing.assert_allclose(obs[:, _col(field)], ref.trajectories[field][-1], rtol=TOL,
                                   atol=TOL, err_msg=field)
    assert ns["e_D"].shape == (100,)


def test_gymnasium_episode_statistics() -> None:
    """gymnasium's own RecordEpisodeStatistics (written for NEXT_STEP autoreset) sees
    episodes of the scenario's length whose return is the sum of the step rewards."""
    from gymnasium.wrappers.vector import RecordEpisodeStatistics

    env = RecordEpisodeStatistics(DiffDriveVectorEnv(3, "paper-straight", ["duration=0.05"]))
    env.reset(seed=0)
    total, ends = np.zeros(3), 0
    for _ in range(12):
        _, rew, _, _, info = env.step(np.tile([1.0, 0.3], (3, 1)))
        total += rew
        if "episode" in info:
            ends += 1
            np.testing.assert_allclose(info["episode"]["r"], total, rtol=1e-12)
            assert (info["episode"]["l"] == 5).all()
            total[:] = 0.0
    assert ends == 2  # steps 1–5 and, after the reset step, 7–11


def test_divergence_terminates() -> None:
    """Torques that spin the robot past the loop's 1e6 rad/s bound stop it as "diverged"."""
    env = DiffDriveTrackingEnv("paper-straight", ["duration=0.1"], action="torque")
    assert env.scenario.robot.tau_max is None  # nothing clips the torques
    env.reset(seed=0)
    _, _, term, trunc, info = env.step(np.array([1e9, -1e9]))
    assert term and not trunc and info["status"] == "diverged"
    assert env.result().status[0] == "diverged"
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2))
