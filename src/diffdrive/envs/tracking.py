"""The tracking task as Gymnasium environments, stepped by :class:`~diffdrive.sim.engine.Batch`.

One env-step is one step of the closed loop (docs/step.md) with the policy's action in place
of the scenario's kinematic law (and, with ``action="torque"`` or ``"command"``, of its torque
law): ``Batch.python_step(kk, command)``. Everything else (reference, plant, noise, sensors,
filters, divergence and arena checks, metrics) is the scenario's, on the same stage kernels as
``simulate``.

Observation (OBS_DIM = 13, float64), the controller's view after the step:

====  ============  ===========================================================
0–2   e_D, e_L, e_θ  tracking errors of the feedback pose (x̂ with estimation on)
3–4   v, ω           feedback velocity (V̂ with estimation on, else the truth)
5–7   x̂, ŷ, θ̂        pose estimate (the true pose without estimation)
8–11  v_d, ω_d, …    reference v_d, ω_d, v̇_d, ω̇_d at that step
12    t              time [s]; 0 at the start of an episode
====  ============  ===========================================================

Spaces: the observation Box is finite, ±OBS_LIMIT (t: [0, duration]), which a live member
never nears (the loop stops one whose pose, estimate or velocity passes 1e6, docs/step.md);
the bounds are there for tools that want finite ones, not as a scale. The action Box is the
physical one (m/s, rad/s, N m), or [-1, 1] with ``normalize_actions=True``, an action then
being scaled by the physical bounds before the loop sees it.

Episodes: an episode is the scenario's run, steps 0 … T (T = ``scenario.steps``). It is
*truncated* when the state reaches step T and *terminated* when the member stops as the loop
stops it (``diverged`` or ``left_arena``, docs/step.md step 9 and 10).

Why the vector env holds several batches ("cohorts"): a batch has one clock (its reference
and random rows are per step, shared by its members), so one member cannot restart at t = 0
inside a running batch. A reset of some members therefore starts a new batch for just those
members; the others go on in theirs. Without early terminations (and after a full reset) all
N envs are one batch, stepped by one ``python_step`` per env-step.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from numpy.typing import NDArray

from diffdrive.control import tracking_error
from diffdrive.scenario import load_scenario
from diffdrive.scenario.schema import Scenario
from diffdrive.sim import loop
from diffdrive.sim.engine import Batch, Result
from diffdrive.sim.noise import derive_seeds

Array = NDArray[np.float64]

OBS_FIELDS = ("e_D", "e_L", "e_theta", "v", "omega", "x_hat", "y_hat", "theta_hat", "v_d",
              "omega_d", "v_d_dot", "omega_d_dot", "t")
OBS_DIM = len(OBS_FIELDS)
T_INDEX = OBS_FIELDS.index("t")
# action columns per action mode
ACTIONS = {"velocity": ("v_r", "omega_r"), "torque": ("tau_R", "tau_L"),
           "command": ("v_r", "omega_r", "tau_R", "tau_L")}
# action bounds where the scenario sets no limit (v_max, omega_max, tau_max)
DEFAULT_V_BOUND, DEFAULT_OMEGA_BOUND, DEFAULT_TAU_BOUND = 5.0, 5.0, 50.0
# the observation Box's bound (t aside): finite for gymnasium's checker, and 1000 × the loop's
# divergence bound (1e6 m, 1e6 m/s), so that no live member's observation comes near it
OBS_LIMIT = 1e9
RENDER_MODES = ["rgb_array"]

# reward(true_errors (N, 3) = (e_D, e_L, e_θ) of the true pose, obs (N, OBS_DIM),
#        action (N, A)) → (N,)
RewardFn = Callable[[Array, Array, Array], Array]


@dataclass(frozen=True)
class TrackingReward:
    """The default reward: −(e_D² + e_L²) − heading_weight (1 − cos e_θ) − effort_weight ‖a‖²,
    on the true errors after the step (so a policy gains nothing by fooling the estimator)."""

    heading_weight: float = 1.0
    effort_weight: float = 1e-3

    def __call__(self, errors: Array, obs: Array, action: Array) -> Array:
        effort = sum(action[:, j] ** 2 for j in range(action.shape[1]))  # per column: fast
        return (-(errors[:, 0] ** 2 + errors[:, 1] ** 2)
                - self.heading_weight * (1.0 - np.cos(errors[:, 2]))
                - self.effort_weight * effort)


def episode_seed(base: int, episode: int) -> int:
    """The seed of an env's episode ``episode`` (0, 1, …) from its base seed: the base itself
    for the first, then ``SeedSequence([base, episode])`` (as ``derive_seeds`` derives)."""
    if episode == 0:
        return int(base)
    return int(np.random.SeedSequence([int(base), int(episode)]).generate_state(
        1, np.uint64)[0] >> np.uint64(1))


def _scenario(scenario: str | Path | Scenario, overrides: Sequence[str]) -> Scenario:
    if isinstance(scenario, Scenario):
        if overrides:
            raise ValueError("overrides: given with a Scenario object; expected a preset name "
                             "or TOML path with them (or apply them with load_scenario)")
        return scenario
    return load_scenario(str(scenario), list(overrides))


def _action_space(s: Scenario, action: str, high: Sequence[float] | None) -> spaces.Box:
    if action not in ACTIONS:
        raise ValueError(f"action: {action!r}; expected one of {sorted(ACTIONS)}")
    if action != "velocity" and s.robot.mode != "dynamic":
        raise ValueError(f"action: {action!r} needs robot.mode = 'dynamic' (the scenario's is "
                         f"{s.robot.mode!r}); expected action='velocity'")
    c, tau = s.controller, s.robot.tau_max or DEFAULT_TAU_BOUND
    vel = [c.v_max or DEFAULT_V_BOUND, c.omega_max or DEFAULT_OMEGA_BOUND]
    default = {"velocity": vel, "torque": [tau, tau], "command": vel + [tau, tau]}[action]
    h = np.asarray(default if high is None else high, dtype=np.float64)
    if h.shape != (len(ACTIONS[action]),) or not (np.all(h > 0) and np.all(np.isfinite(h))):
        raise ValueError(f"action_high: {list(np.ravel(h))}; expected {len(ACTIONS[action])} "
                         f"positive finite bounds for {ACTIONS[action]}")
    return spaces.Box(-h, h, dtype=np.float64)


def _observation_space(s: Scenario) -> spaces.Box:
    high = np.full(OBS_DIM, OBS_LIMIT)
    low = -high
    low[T_INDEX], high[T_INDEX] = 0.0, s.steps * s.dt  # t = k dt, k ≤ T: the same product
    return spaces.Box(low, high, dtype=np.float64)


def _normalized(space: spaces.Box) -> spaces.Box:
    return spaces.Box(-1.0, 1.0, space.shape, dtype=np.float64)


def _fps(dt: float) -> float | int:
    """Frames per second of real time, one frame an env-step (an int when it is whole, as
    video writers prefer)."""
    fps = 1.0 / dt
    return int(round(fps)) if abs(fps - round(fps)) < 1e-9 * fps else fps


class _Episode:
    """One batch advanced env-step by env-step (its members share its clock k)."""

    def __init__(self, s: Scenario, seeds: list[int], keep: int,
                 components: dict[str, Any] | None) -> None:
        if s.steps < 1:
            raise ValueError(f"duration: {s.duration} s with dt = {s.dt} s is no step; "
                             f"expected duration ≥ dt")
        self.batch = b = Batch(s, seeds, keep=keep, components=components)
        self.n = b.N
        self.k = 0
        self.kk = 0
        b.load_chunk(0)
        # column-major: the observation is written (and policies read it) field by field
        self.obs = np.zeros((self.n, OBS_DIM), order="F")
        self._observe()

    @property
    def at_end(self) -> bool:
        return self.k >= self.batch.T

    def _observe(self) -> None:
        b, o = self.batch, self.obs
        o[:, 0:5] = b.errors(self.kk)
        o[:, 5:8] = b.st.xh if b.est else b.st.pose
        o[:, 8:12] = b.ref[3:7, self.kk]
        o[:, T_INDEX] = self.k * b.lp.dt  # the loop's t_k

    def true_errors(self) -> Array:
        """(n, 3) (e_D, e_L, e_θ) of the true pose at the current step."""
        b = self.batch
        if not b.est:
            return self.obs[:, 0:3]
        r = b.ref[0:3, self.kk]
        te = tracking_error(b.st.pose, r[0], r[1], r[2])
        return np.stack([te.e_D, te.e_L, te.e_theta], axis=1)

    def advance(self, command: Array) -> None:
        """Step k → k + 1 with ``command`` ((n, 2) or (n, 4), Batch.python_step's), then the
        observation of k + 1 (the next chunk's rows loaded when this one is used up)."""
        b = self.batch
        b.python_step(self.kk, command)
        self.k += 1
        self.kk += 1
        if self.kk == b.size:
            b.close_chunk()
            b.load_chunk(self.k)
            self.kk = 0
        self._observe()

    def finish(self, command: Array | None) -> Result:
        """The episode's Result. At step T, the row T is recorded with ``command`` held (it
        moves nothing: the loop's step T only records)."""
        b = self.batch
        if command is not None and self.at_end:
            b.python_step(self.kk, command)
        b.close_chunk()
        return b.result()


class _Commands:
    """Actions (n, A) → the command rows python_step takes."""

    def __init__(self, action: str) -> None:
        self.action = action
        self.dim = len(ACTIONS[action])

    def __call__(self, a: Array, obs: Array) -> Array:
        if self.action == "torque":  # no velocity reference: record the feedback velocity
            return np.concatenate([obs[:, 3:5], a], axis=1)
        return np.ascontiguousarray(a, dtype=np.float64)


def _check_action(a: Any, shape: tuple[int, ...]) -> Array:
    arr = np.asarray(a, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"action: shape {arr.shape}; expected {shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("action: not finite; expected finite numbers")
    return arr


class DiffDriveTrackingEnv(gym.Env[Array, Array]):
    """One robot tracking the scenario's reference (``DiffDriveTracking-v0``).

    Args:
        scenario: a preset name, a TOML path, or a validated :class:`Scenario`.
        overrides: ``--set``-style ``key=value`` overrides (with a name or path).
        action: "velocity" (v_r, ω_r), "torque" (τ_R, τ_L) or "command"
            (v_r, ω_r, τ_R, τ_L), see docs/api.md.
        reward: a :data:`RewardFn` on (1, …) arrays; default :class:`TrackingReward`.
        action_high: bounds of the action Box (default the scenario's limits, else
            DEFAULT_*_BOUND); actions outside it are saturated by the loop only.
        components: users' components, as for ``simulate``.
        record: keep the episode's trajectory for :meth:`result` (its metrics are always
            there); False saves the (34, T + 1) rows per episode.
        render_mode: None, or "rgb_array": :meth:`render` returns the 2-D frame
            (:mod:`diffdrive.envs.render`) as an (H, W, 3) uint8 array. For "human",
            ``gym.make`` wraps the "rgb_array" frames in gymnasium's HumanRendering (pygame).
        normalize_actions: the action Box is [-1, 1] per column, an action scaled by the
            physical bounds (``action_high``, the scenario's limits) before the loop sees it;
            the reward is given the physical action.

    ``reset(seed=s)`` runs the episode of ``simulate(scenario, seeds=[s])``; ``reset()``
    without a seed runs the next episode of the same chain (:func:`episode_seed`).
    :meth:`result` is the finished episode's :class:`Result` (metrics, trajectory).
    """

    # render_fps: one frame an env-step, so 1 / dt; each instance sets its scenario's
    metadata: dict[str, Any] = {"render_modes": RENDER_MODES, "render_fps": 100}

    def __init__(self, scenario: str | Path | Scenario = "paper-straight",
                 overrides: Sequence[str] = (), action: str = "velocity",
                 reward: RewardFn | None = None, action_high: Sequence[float] | None = None,
                 components: dict[str, Any] | None = None, record: bool = True,
                 render_mode: str | None = None, normalize_actions: bool = False) -> None:
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(f"render_mode: {render_mode!r}; expected None or one of "
                             f"{RENDER_MODES} (gym.make turns 'human' into a window over "
                             "'rgb_array')")
        self.scenario = _scenario(scenario, overrides)
        self.render_mode = render_mode
        self.metadata = {**type(self).metadata, "render_fps": _fps(self.scenario.dt)}
        self._keep = 1 if record else 0
        physical = _action_space(self.scenario, action, action_high)
        #: the physical bounds: a normalised action is scaled by them
        self.action_high = physical.high.copy()
        self._normalize = bool(normalize_actions)
        # Box is Space[NDArray[Any]] to the type checker; its samples are float64 here
        self.action_space = (_normalized(physical)  # type: ignore[assignment]
                             if self._normalize else physical)
        self.observation_space = _observation_space(self.scenario)  # type: ignore[assignment]
        self.reward_fn: RewardFn = reward if reward is not None else TrackingReward()
        self._cmd = _Commands(action)
        self._components = components
        self._ep: _Episode | None = None
        self._result: Result | None = None
        self._base: int | None = None
        self._episode = 0
        self._trail: list[tuple[float, float]] = []
        self._path: Array | None = None  # the reference's (x_d, y_d) over the episode

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[Array, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self._base, self._episode = int(seed), 0
        elif self._base is None:  # never seeded: a random chain (gymnasium's convention)
            self._base, self._episode = int(self.np_random.integers(2**62)), 0
        else:
            self._episode += 1
        s = episode_seed(self._base, self._episode)
        self._ep = _Episode(self.scenario, [s], self._keep, self._components)
        self._result = None
        if self.render_mode is not None:
            pose = self._ep.batch.st.pose[0]
            self._trail = [(float(pose[0]), float(pose[1]))]
            self._path = _reference_path(self._ep.batch)
        return self._ep.obs[0].copy(), {"seed": s}

    def step(self, action: Array) -> tuple[Array, float, bool, bool, dict[str, Any]]:
        ep = self._ep
        if ep is None or self._result is not None:
            raise RuntimeError("step() before reset() or after the episode ended; "
                               "expected reset() first")
        a = _check_action(action, (1, self._cmd.dim) if np.ndim(action) == 2
                          else (self._cmd.dim,)).reshape(1, -1)
        if self._normalize:
            a = a * self.action_high
        cmd = self._cmd(a, ep.obs)
        ep.advance(cmd)
        if self.render_mode is not None:
            pose = ep.batch.st.pose[0]
            self._trail.append((float(pose[0]), float(pose[1])))
        r = float(self.reward_fn(ep.true_errors(), ep.obs, a)[0])
        terminated = not bool(ep.batch.st.alive[0])
        truncated = ep.at_end and not terminated
        info: dict[str, Any] = {}
        if terminated or truncated:
            self._result = ep.finish(self._cmd(a, ep.obs) if truncated else None)
            info["status"] = str(self._result.status[0])
        return ep.obs[0].copy(), r, terminated, truncated, info

    def render(self) -> NDArray[np.uint8] | None:  # type: ignore[override]
        """The current frame, (H, W, 3) uint8, with ``render_mode="rgb_array"``: the
        reference path, the trail of the true pose, the robot (docs/api.md); None without a
        render mode."""
        if self.render_mode is None:
            gym.logger.warn("render() without a render mode returns None; expected "
                            "render_mode='rgb_array' when the env is made")
            return None
        ep = self._ep
        if ep is None or self._path is None:
            raise RuntimeError("render() before reset(); expected reset() first")
        from diffdrive.envs.render import draw_frame
        from diffdrive.sim.build import build_arena
        from diffdrive.sim.engine import robot_params

        b = ep.batch
        t = ep.k * b.lp.dt
        arena = build_arena(self.scenario)
        return draw_frame(self._path, np.asarray(self._trail, dtype=np.float64),
                          b.st.pose[0], _reference_at(b, t), t, robot_params(self.scenario).l,
                          b.st.xh[0] if b.est else None,
                          None if arena is None else np.asarray(arena.vertices))

    def result(self) -> Result:
        """The finished episode's :class:`Result` (raises while it runs)."""
        if self._result is None:
            raise RuntimeError("result(): the episode has not ended; expected a step that "
                               "returned terminated or truncated")
        return self._result


def _reference_at(b: Batch, t: float | Array) -> Array:
    """(x_d, y_d) of the batch's reference at times ``t``: (2,) or (2, n)."""
    R = b.refs.ref(np.atleast_1d(np.asarray(t, dtype=np.float64)))
    xy = np.stack([np.broadcast_to(np.asarray(v, dtype=np.float64), np.shape(R[0]))
                   for v in R[:2]])
    return xy[:, 0] if np.ndim(t) == 0 else xy


def _reference_path(b: Batch) -> Array:
    """(n, 2) the reference's positions over the episode, at most MAX_POINTS steps apart
    evenly (at the loop's own times, k dt)."""
    from diffdrive.envs.render import MAX_POINTS

    k = np.unique(np.linspace(0, b.T, min(b.T + 1, MAX_POINTS)).round())
    return _reference_at(b, k * b.lp.dt).T.copy()


@dataclass
class _Cohort:
    """A batch and the env index of each of its rows (−1: the env has moved on)."""

    ep: _Episode
    envs: NDArray[np.int64]
    identity: bool = False  # rows are envs 0 … N − 1 in order: no gather or scatter


class DiffDriveVectorEnv(VectorEnv[Array, Array, Array]):
    """N robots in the batched engine; one env-step is one ``Batch.python_step`` per cohort.

    Args:
        num_envs: N.
        scenario, overrides, action, reward, action_high, components, normalize_actions:
            as :class:`DiffDriveTrackingEnv`; ``reward`` works on (N, …) arrays.
        render_mode: None (the vector env draws nothing; a DiffDriveTrackingEnv does).
        autoreset_mode: gymnasium's :class:`~gymnasium.vector.AutoresetMode` (default
            NEXT_STEP): an ended env is reset on the next step (its action ignored, reward 0),
            on the same step (the last observation in ``info["final_obs"]``), or only through
            ``reset(options={"reset_mask": mask})`` (DISABLED; stepping an ended env raises).

    Seeds: ``reset(seed=S)`` gives env i the base seed ``derive_seeds(S, N)[i]`` (member i of
    ``simulate(scenario, seeds=derive_seeds(S, N))``, run i of ``montecarlo --seed S``); a
    list gives the bases; env i's later episodes use ``episode_seed(base_i, j)``, so each env's
    episodes do not depend on the others'.
    """

    def __init__(self, num_envs: int, scenario: str | Path | Scenario = "paper-straight",
                 overrides: Sequence[str] = (), action: str = "velocity",
                 reward: RewardFn | None = None, action_high: Sequence[float] | None = None,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
                 components: dict[str, Any] | None = None, render_mode: str | None = None,
                 normalize_actions: bool = False) -> None:
        if render_mode is not None:
            raise ValueError(f"render_mode: {render_mode!r}; the vector env does not render, "
                             "expected None (DiffDriveTrackingEnv renders 'rgb_array')")
        if not isinstance(num_envs, int | np.integer) or num_envs < 1:
            raise ValueError(f"num_envs: {num_envs!r}; expected a positive integer")
        try:
            mode = AutoresetMode(autoreset_mode)
        except ValueError:
            raise ValueError(f"autoreset_mode: {autoreset_mode!r}; expected one of "
                             f"{[m.value for m in AutoresetMode]}") from None
        self.num_envs = int(num_envs)
        self.scenario = _scenario(scenario, overrides)
        self.autoreset_mode = mode
        self.metadata = {"autoreset_mode": mode, "render_modes": []}
        self.render_mode = None
        physical = _action_space(self.scenario, action, action_high)
        self.action_high = physical.high.copy()
        self._normalize = bool(normalize_actions)
        self.single_action_space = _normalized(physical) if self._normalize else physical
        self.single_observation_space = _observation_space(self.scenario)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.reward_fn: RewardFn = reward if reward is not None else TrackingReward()
        self._cmd = _Commands(action)
        self._components = components
        N = self.num_envs
        self._cohorts: list[_Cohort] = []
        self._obs = np.zeros((N, OBS_DIM), order="F")
        self._base = np.zeros(N, dtype=np.int64)
        self._episode = np.zeros(N, dtype=np.int64)
        self._seeded = False
        self._ended = np.zeros(N, dtype=np.bool_)  # terminated or truncated, not yet reset

    # -- resets ----------------------------------------------------------------------------

    def _start(self, envs: NDArray[np.int64]) -> _Cohort:
        """A new cohort for ``envs``, at t = 0; their rows in older cohorts are let go."""
        for c in self._cohorts:
            c.envs[np.isin(c.envs, envs)] = -1
            c.identity = False
        self._cohorts = [c for c in self._cohorts if (c.envs >= 0).any()]
        seeds = [episode_seed(int(self._base[i]), int(self._episode[i])) for i in envs]
        ep = _Episode(self.scenario, seeds, 0, self._components)
        cohort = _Cohort(ep, envs.copy(), envs.size == self.num_envs)
        self._cohorts.append(cohort)
        self._obs[envs] = ep.obs
        self._ended[envs] = False
        return cohort

    def reset(self, *, seed: int | list[int | None] | None = None,
              options: dict[str, Any] | None = None) -> tuple[Array, dict[str, Any]]:
        N = self.num_envs
        mask = np.ones(N, dtype=np.bool_)
        if options and "reset_mask" in options:
            m = np.asarray(options["reset_mask"])
            if m.shape != (N,) or m.dtype != np.bool_ or not m.any():
                raise ValueError(f"reset_mask: shape {m.shape}, dtype {m.dtype}; expected a "
                                 f"({N},) bool array with at least one True")
            mask = m
        if isinstance(seed, int | np.integer):
            self._base[mask] = np.asarray(derive_seeds(int(seed), N), dtype=np.int64)[mask]
            self._episode[mask] = 0
            super().reset(seed=int(seed))
        elif seed is not None:
            if len(seed) != N:
                raise ValueError(f"seed: a list of {len(seed)}; expected {N} seeds (or one int)")
            given = np.array([x is not None for x in seed]) & mask
            self._base[given] = [int(x) for x, g in zip(seed, given, strict=True)
                                 if g and x is not None]
            self._episode[given] = 0
            self._episode[mask & ~given] += 1
        elif not self._seeded:  # never seeded: a random S (gymnasium's convention)
            S = int(np.random.SeedSequence().generate_state(1, np.uint64)[0] >> np.uint64(2))
            self._base[:] = derive_seeds(S, N)
        else:
            self._episode[mask] += 1
        self._seeded = True
        if mask.all():
            self._cohorts = []
        self._start(np.flatnonzero(mask))
        return self._obs.copy(order="K"), {}

    # -- steps -----------------------------------------------------------------------------

    # gymnasium types the flags with the observations' array type; they are bool arrays
    def step(self, actions: Array) -> tuple[  # type: ignore[override]
            Array, Array, NDArray[np.bool_], NDArray[np.bool_], dict[str, Any]]:
        N = self.num_envs
        if not self._cohorts:
            raise RuntimeError("step() before reset(); expected reset() first")
        a = _check_action(actions, (N, self._cmd.dim))
        if self._normalize:
            a = a * self.action_high
        mode = self.autoreset_mode
        rew = np.zeros(N)
        term = np.zeros(N, dtype=np.bool_)
        trunc = np.zeros(N, dtype=np.bool_)
        info: dict[str, Any] = {}
        fresh: _Cohort | None = None
        if self._ended.any():
            if mode == AutoresetMode.DISABLED:
                raise RuntimeError(f"step(): envs {np.flatnonzero(self._ended)[:8].tolist()} "
                                   "ended; expected reset(options={'reset_mask': …}) first "
                                   "(autoreset_mode DISABLED)")
            # NEXT_STEP: they start again now; their actions are ignored, reward 0
            idx = np.flatnonzero(self._ended)
            self._episode[idx] += 1
            fresh = self._start(idx)
        stops: dict[int, str] = {}  # env → how its episode ended
        for c in list(self._cohorts):
            if c is not fresh:  # a cohort started now shows its first observation
                self._step_cohort(c, a, rew, term, trunc, stops)
        ended = term | trunc
        self._ended = ended
        if stops:
            status = np.full(N, "", dtype=object)
            for env, why in stops.items():
                status[env] = why
            info["status"], info["_status"] = status, ended.copy()
            if mode == AutoresetMode.SAME_STEP:
                final = np.full(N, None, dtype=object)
                for i in np.flatnonzero(ended):
                    final[i] = self._obs[i].copy()
                info["final_obs"], info["_final_obs"] = final, ended.copy()
                info["final_info"] = {"status": status, "_status": ended.copy()}
                info["_final_info"] = ended.copy()
                idx = np.flatnonzero(ended)
                self._episode[idx] += 1
                self._start(idx)
        self._cohorts = [c for c in self._cohorts if (c.envs >= 0).any()]
        return self._obs.copy(order="K"), rew, term, trunc, info

    def _step_cohort(self, c: _Cohort, a: Array, rew: Array, term: NDArray[np.bool_],
                     trunc: NDArray[np.bool_], stops: dict[int, str]) -> None:
        ep = c.ep
        if c.identity:  # the common case: all N envs, in order
            acts, obs_in = a, self._obs
        else:
            live = c.envs >= 0
            acts = np.zeros((ep.n, self._cmd.dim))
            acts[live] = a[c.envs[live]]
            obs_in = ep.obs
        alive0 = ep.batch.st.alive.copy()
        ep.advance(self._cmd(acts, obs_in))
        r = self.reward_fn(ep.true_errors(), ep.obs, acts)
        alive = ep.batch.st.alive
        t = alive0 & ~alive
        u = alive if ep.at_end else np.zeros(ep.n, dtype=np.bool_)
        codes = ep.batch.st.status
        if c.identity:
            self._obs[:] = ep.obs
            rew[:], term[:], trunc[:] = r, t, u
            rows = envs = np.flatnonzero(t | u) if ep.at_end or t.any() else np.zeros(0, int)
        else:
            live = c.envs >= 0
            envs = c.envs[live]
            self._obs[envs] = ep.obs[live]
            rew[envs], term[envs], trunc[envs] = r[live], t[live], u[live]
            rows = np.flatnonzero(live & (t | u))
            envs = c.envs[rows]
        for row, env in zip(rows.tolist(), envs.tolist(), strict=True):
            stops[env] = loop.STATUSES[codes[row]]
