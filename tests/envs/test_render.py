"""The single env as standard tooling makes it: render modes, the rgb_array frame, the
normalised action Box, and gymnasium's checker without a single warning."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from diffdrive.envs import DiffDriveTrackingEnv, DiffDriveVectorEnv
from diffdrive.envs import render as rd

KINEMATIC = ["robot.mode=kinematic", "controller.dynamic=none"]


def _pixels(frame: np.ndarray, colour: tuple[int, int, int]) -> np.ndarray:
    """(rows, cols) of the pixels of exactly ``colour``."""
    return np.argwhere((frame == np.array(colour, dtype=np.uint8)).all(axis=2))


@pytest.mark.parametrize("action", ["velocity", "torque"])
def test_check_env_without_any_warning(action: str) -> None:
    """gym.make's env with rgb_array and normalised actions: the checker, its render checks
    included (it makes the env again through its spec for every declared mode), warns of
    nothing, and every warning is an error here."""
    env = gym.make("DiffDriveTracking-v0", render_mode="rgb_array", normalize_actions=True,
                   action=action, overrides=["duration=0.2"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)


def test_the_default_action_box_is_the_only_advice() -> None:
    """Without normalize_actions the Box is in physical units: the checker's one remark is its
    advice to normalise it (what the docs point to), nothing else."""
    env = gym.make("DiffDriveTracking-v0", overrides=["duration=0.2"])
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=True)
    messages = {str(w.message) for w in seen}
    assert len(messages) == 1 and "symmetric and normalized space" in messages.pop()


def test_render_modes_through_make() -> None:
    env = gym.make("DiffDriveTracking-v0", render_mode=None, overrides=["duration=0.1"])
    env.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the logger's note that there is no render mode
        assert env.render() is None
    env = gym.make("DiffDriveTracking-v0", render_mode="rgb_array",
                   overrides=["duration=0.1", "dt=0.02"])
    assert env.metadata["render_modes"] == ["rgb_array"]
    assert env.metadata["render_fps"] == 50  # one frame an env-step: 1 / dt
    env.reset(seed=0)
    frame = env.render()
    assert isinstance(frame, np.ndarray) and frame.dtype == np.uint8
    assert frame.shape == (rd.HEIGHT, rd.WIDTH, 3)
    assert frame.min() < 100 < 250 <= frame.max()  # something is drawn on the white


def test_frame_shows_the_path_the_trail_and_the_robot() -> None:
    """paper-straight's reference is the line y = 4 (heading 0) at 1 m/s, the robot starts at
    (0, 3) facing +x. Over a 2 s episode the path is 2 m long; driving the robot straight at
    1 m/s for 1 s draws a trail 1 m long, 1 m below the path: with equal scales on both axes,
    the trail's length and its gap to the path are the same number of pixels, half the
    path's length."""
    env = DiffDriveTrackingEnv("paper-straight", ["duration=2", *KINEMATIC],
                               render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    for _ in range(100):
        env.step(np.array([1.0, 0.0]))
    frame = env.render()
    assert frame is not None and first is not None
    path = _pixels(frame, rd.REFERENCE)
    trail = _pixels(frame, rd.TRAIL)
    heading = _pixels(frame, rd.HEADING)
    assert len(path) and len(trail) and len(heading)
    # the reference path: one horizontal line (its ring at the reference point aside)
    path_row = np.median(path[:, 0])
    line = path[np.abs(path[:, 0] - path_row) <= 1]
    # the trail: horizontal too, below the path (image rows grow downwards)
    assert np.ptp(trail[:, 0]) <= 2
    trail_row = trail[:, 0].mean()
    gap_px = trail_row - path_row
    length_px = np.ptp(trail[:, 1])
    assert gap_px > 10
    assert length_px == pytest.approx(gap_px, abs=3)  # 1 m along x, 1 m across
    assert np.ptp(line[:, 1]) == pytest.approx(2 * length_px, abs=4)  # the path: 2 m
    assert line[:, 1].min() == pytest.approx(trail[:, 1].min(), abs=2)  # both from x = 0
    # the robot faces +x: its heading line starts at the trail's end and runs right
    assert heading[:, 1].min() >= trail[:, 1].max() - 2
    assert abs(heading[:, 0].mean() - trail_row) <= 2
    # the first frame: no trail yet, the robot on the row the trail later takes
    assert len(_pixels(first, rd.TRAIL)) == 0
    assert abs(_pixels(first, rd.HEADING)[:, 0].mean() - trail_row) <= 2


def test_the_estimate_is_drawn_with_estimation_on() -> None:
    env = DiffDriveTrackingEnv("paper-straight-ukf", ["duration=0.5"], render_mode="rgb_array")
    env.reset(seed=0)
    assert len(_pixels(env.render(), rd.ESTIMATE)) > 0
    env = DiffDriveTrackingEnv("paper-straight", ["duration=0.5"], render_mode="rgb_array")
    env.reset(seed=0)
    assert len(_pixels(env.render(), rd.ESTIMATE)) == 0


def test_normalised_actions_are_scaled_by_the_physical_bounds() -> None:
    """An action a in [-1, 1] is a · bounds: the same episode as the physical action, step by
    step, observation and reward; the bounds are the scenario's limits (else the defaults)."""
    over = ["duration=0.3", "controller.v_max=2.0"]
    norm = DiffDriveTrackingEnv("paper-straight", over, normalize_actions=True)
    phys = DiffDriveTrackingEnv("paper-straight", over)
    assert (norm.action_space.low == -1).all() and (norm.action_space.high == 1).all()
    np.testing.assert_array_equal(norm.action_high, [2.0, 5.0])  # v_max; ω: the default
    np.testing.assert_array_equal(phys.action_space.high, norm.action_high)
    o1, _ = norm.reset(seed=3)
    o2, _ = phys.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = rng.uniform(-1, 1, 2)
        o1, r1, *_ = norm.step(a)
        o2, r2, *_ = phys.step(a * np.array([2.0, 5.0]))
        np.testing.assert_array_equal(o1, o2)
        assert r1 == r2  # the reward is given the physical action
    venv = DiffDriveVectorEnv(2, "paper-straight", over, normalize_actions=True)
    assert (venv.single_action_space.high == 1).all()
    v1, _ = venv.reset(seed=[3, 3])
    a = np.array([[0.5, -0.2], [0.5, -0.2]])
    v1, *_ = venv.step(a)
    phys.reset(seed=3)
    o2, *_ = phys.step(a[0] * [2.0, 5.0])
    np.testing.assert_array_equal(v1[0], o2)


def test_bad_render_mode_and_render_before_reset() -> None:
    with pytest.raises(ValueError, match=r"render_mode: 'ansi'; expected None or one of"):
        DiffDriveTrackingEnv("paper-straight", render_mode="ansi")
    with pytest.raises(ValueError, match="the vector env does not render"):
        DiffDriveVectorEnv(2, render_mode="rgb_array")
    env = DiffDriveTrackingEnv("paper-straight", ["duration=0.1"], render_mode="rgb_array")
    with pytest.raises(RuntimeError, match="before reset"):
        env.render()


def test_observation_box_is_finite_and_holds_the_episode() -> None:
    env = DiffDriveTrackingEnv("paper-straight-ukf", ["duration=0.5"])
    box = env.observation_space
    assert np.isfinite(box.low).all() and np.isfinite(box.high).all()
    obs, _ = env.reset(seed=0)
    seen = [obs]
    done = False
    while not done:
        obs, _, term, trunc, _ = env.step(np.array([1.0, 0.1]))
        seen.append(obs)
        done = term or trunc
    assert all(box.contains(o) for o in seen)
    assert seen[-1][-1] == box.high[-1]  # t reaches the duration, the Box's bound
