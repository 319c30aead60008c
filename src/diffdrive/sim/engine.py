"""The closed loop, batched: one step function over a leading axis of N robots.

Per step k (t = k dt), for every member at once::

    reference(t) → feedback (true state, or the estimators' P̂, V̂) → tracking errors
      → kinematic law (v_r, ω_r, v̇_r, ω̇_r) → torque law → saturation → plant over dt
      → shunting neuron over dt → sensors and estimators on the new state

A single run is N = 1; Monte Carlo and comparisons use the same code.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from diffdrive.analysis.lyapunov import lyapunov_v1, lyapunov_v2
from diffdrive.control import (
    kinematic_command,
    saturate,
    shunting_step,
    torque_law,
    tracking_error,
)
from diffdrive.models import (
    RobotParams,
    acceleration,
    arc_step,
    body_to_wheels,
    get_preset,
    limit_wheel_rates,
    rk4_step_linear_velocity,
    wheels_to_body,
)
from diffdrive.references import Reference
from diffdrive.scenario.schema import Scenario
from diffdrive.sim.build import build_arena, build_reference
from diffdrive.sim.faults import slip_factor, stuck_wheels
from diffdrive.sim.noise import NoiseStream
from diffdrive.sim.recorder import Recorder

Array = NDArray[np.float64]

# A state or velocity past these magnitudes counts as divergence (the loop has blown up).
DIVERGENCE_POSITION_M = 1e6
DIVERGENCE_VELOCITY = 1e6

# Noise channels drawn every step, in this order, whether or not they are switched on, so that
# variants of one scenario see the same random numbers (common random numbers in comparisons).
PLANT_NOISE_DIM = 4  # torque disturbance (2), wheel slip (2)


def robot_params(s: Scenario) -> RobotParams:
    """The preset with the scenario's overrides applied."""
    p = get_preset(s.robot.preset)
    changes = {k: getattr(s.robot, k) for k in ("m", "I", "l", "r", "wheel_rate_max", "tau_max")
               if getattr(s.robot, k) is not None}
    return p.with_(**changes)


@dataclass
class LoopState:
    """Everything that evolves, for N members."""

    pose: Array  # (N, 3) true pose
    V: Array  # (N, 2) true body velocity
    v_s: Array  # (N,) shunting neuron
    alive: NDArray[np.bool_]  # (N,) still running
    status: NDArray[np.object_]  # (N,) "ok" | "diverged" | "left_arena"
    end_step: NDArray[np.int64]  # (N,) step at which a member stopped, -1 if it did not
    reason: list[str] = field(default_factory=list)


@dataclass
class Result:
    """What a batch run produced.

    Attributes:
        scenario: the validated scenario.
        seeds: (N,) per-member seeds.
        metrics: per-member metric arrays, each (N,); see :mod:`diffdrive.sim.recorder`.
        status: (N,) status strings.
        trajectories: channel → (steps + 1, K) for the K kept members.
        kept: (K,) indices of the kept members.
    """

    scenario: Scenario
    seeds: list[int]
    metrics: dict[str, Array]
    status: NDArray[np.object_]
    reasons: list[str]
    trajectories: dict[str, Array]
    kept: NDArray[np.int64]
    extras: dict[str, Any] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return len(self.seeds)

    def member_metrics(self, i: int) -> dict[str, Any]:
        """The metrics of member i as a JSON-ready dict (the ``metrics.json`` contract)."""
        out: dict[str, Any] = {"status": str(self.status[i])}
        for k, v in self.metrics.items():
            val = v[i]
            if np.issubdtype(v.dtype, np.integer):
                out[k] = int(val)
            else:  # a value that does not exist (never settled) is None, never NaN
                out[k] = float(val) if np.isfinite(val) else None
        if self.reasons[i]:
            out["stop_reason"] = self.reasons[i]
        return out

    def member_trajectory(self, i: int) -> dict[str, Array]:
        """Channel → (steps + 1,) for kept member i (raises if it was not kept)."""
        where = np.flatnonzero(self.kept == i)
        if where.size == 0:
            raise KeyError(f"member {i} was not kept; kept: {self.kept[:10].tolist()}…")
        j = int(where[0])
        return {k: v[:, j] for k, v in self.trajectories.items()}


def initial_conditions(s: Scenario, n: int, initial_poses: Array | None,
                       noise: NoiseStream) -> tuple[Array, Array, Array]:
    """True initial poses (N, 3), their nominal values (N, 3) and velocities (N, 2).

    The true pose is the nominal one plus ``robot.initial_pose_std`` times the member's first
    three initial normals; both engines start from here.
    """
    pose0 = np.tile(np.asarray(s.robot.initial_pose, float), (n, 1))
    if initial_poses is not None:
        pose0 = np.asarray(initial_poses, float).reshape(n, 3).copy()
    nominal = pose0.copy()
    pose0 = pose0 + noise.initial[:, :3] * np.asarray(s.robot.initial_pose_std)
    V0 = np.tile(np.asarray(s.robot.initial_velocity, float), (n, 1))
    return pose0, nominal, V0


def kept_members(n: int, keep: Sequence[int] | int | None) -> NDArray[np.int64]:
    """Indices of the members whose trajectories are kept (see :func:`simulate`)."""
    if keep is None:
        return np.arange(min(n, 64))
    if isinstance(keep, int):
        return np.arange(min(n, keep))
    return np.asarray(keep, dtype=np.int64)


def simulate(scenario: Scenario, seeds: Sequence[int] | None = None,
             initial_poses: Array | None = None, keep: Sequence[int] | int | None = None,
             progress: Callable[[int], None] | None = None, envelope: bool = False,
             stream_to: Path | None = None, decimate: int = 1, engine: str = "auto") -> Result:
    """Run the closed loop for a batch of members.

    Args:
        scenario: validated scenario.
        seeds: per-member seeds; default ``[scenario.seed]`` (a single run).
        initial_poses: (N, 3) nominal initial poses per member; default the scenario's.
        keep: members whose full trajectories are kept: indices, a count (the first K), or None
            for all when N ≤ 64 and the first 64 otherwise. Metrics cover every member.
        progress: called with the number of steps done, now and then.
        envelope: also record per-step 5/50/95 % quantiles of the position error over the batch
            (``Result.extras["envelope"]``, (steps + 1, 3)).
        stream_to: write the first kept member's rows to this CSV as the run goes, so that a
            long run needs no memory for its trajectory.
        decimate: keep every ``decimate``-th row in memory (the last row always).
        engine: "auto" runs the compiled kernel of :mod:`diffdrive.sim.fast` when it covers
            the scenario and this numpy loop (the reference) otherwise; "numpy" always runs
            this loop; "fast" requires the kernel (ValueError if it does not cover it).
    Returns:
        a :class:`Result`.
    """
    if engine not in ("auto", "numpy", "fast"):
        raise ValueError(f"engine must be 'auto', 'numpy' or 'fast', not {engine!r}")
    if engine != "numpy":
        from diffdrive.sim import fast

        if fast.supports(scenario):
            return fast.simulate_fast(scenario, seeds, initial_poses, keep, progress, envelope,
                                      stream_to, decimate)
        if engine == "fast":
            raise ValueError(f"the fast engine does not cover scenario '{scenario.name}'")
    from diffdrive.sim.feedback import make_feedback

    s = scenario
    seeds = [s.seed] if seeds is None else [int(x) for x in seeds]
    N = len(seeds)
    p = robot_params(s)
    ref: Reference = build_reference(s)
    arena = build_arena(s)
    dt, T = s.dt, s.steps
    c = s.controller
    fb = make_feedback(s, p, N, seeds)
    noise = NoiseStream(seeds, PLANT_NOISE_DIM + fb.noise_dim, T + 1)

    pose0, nominal, V0 = initial_conditions(s, N, initial_poses, noise)
    st = LoopState(
        pose=pose0,
        V=V0,
        v_s=np.zeros(N),
        alive=np.ones(N, bool),
        status=np.full(N, "ok", dtype=object),
        end_step=np.full(N, -1, dtype=np.int64),
        reason=[""] * N,
    )
    fb.start(st.pose, st.V, noise.initial[:, 3:6], nominal)

    kept = kept_members(N, keep)
    rec = Recorder(N, T, dt, kept, extra_channels=fb.channels, envelope=envelope,
                   stream_to=stream_to, decimate=decimate)

    # the reference is evaluated block by block, so a long run needs no (steps,) arrays of it
    block = 1024
    R = ref(np.zeros(0))
    k0 = -block
    kinematic = s.robot.mode == "kinematic"
    integrator = s.robot.integrator
    if integrator == "auto":
        integrator = "exact" if kinematic else "rk4"
    tq = s.robot.torque_noise_std
    slip = s.robot.slip_std
    faults = s.robot.faults
    has_stuck = bool(faults.stuck)

    for k in range(T + 1):
        if k - k0 >= block:
            k0 = k
            R = ref(np.arange(k0, min(k0 + block, T + 1), dtype=np.float64) * np.float64(dt))
        j = k - k0
        t = k * dt
        xd, yd, thd = R.x[j], R.y[j], R.theta[j]
        vd, wd, vdd, wdd = R.v[j], R.omega[j], R.v_dot[j], R.omega_dot[j]
        pose_hat, V_hat = fb.estimate(st.pose, st.V)
        err = tracking_error(pose_hat, xd, yd, thd)
        v_s_used = st.v_s if c.kinematic == "bioinspired" else np.zeros(N)
        cmd = kinematic_command(c.kinematic, err, v_s_used, V_hat[:, 0], V_hat[:, 1], vd, wd,
                                vdd, wdd, c.C1, c.C2, c.C3, c.A, c.B, c.D)
        v_r = saturate(cmd.v_r, c.v_max if c.v_max is not None else np.inf)
        w_r = saturate(cmd.omega_r, c.omega_max if c.omega_max is not None else np.inf)
        if kinematic:
            tau = np.zeros((N, 2))
        else:
            tau = saturate(torque_law(v_r, w_r, cmd.v_r_dot, cmd.omega_r_dot, V_hat[:, 0],
                                      V_hat[:, 1], c.C4, c.C5, p), p.tau_max)
        # the logged errors are the true ones; the controller acts on its own (estimated) view
        true_err = err if fb.is_truth else tracking_error(st.pose, xd, yd, thd)
        V1 = lyapunov_v1(true_err.e_D, true_err.e_L, true_err.e_theta, v_s_used, c.C2, c.B)
        V2 = lyapunov_v2(V1, v_r - st.V[:, 0], w_r - st.V[:, 1])
        eps = noise.step()
        rec.record(k, t, st, (xd, yd, thd), true_err, v_r, w_r, tau, V1, V2, fb)
        if progress is not None and k % 100 == 0:
            progress(k)
        if k == T:
            break

        # plant over [t, t + dt] with the command held
        if kinematic:
            V_next = limit_wheel_rates(np.stack([v_r, w_r], axis=-1), p)
            V_start = V_next
        else:
            tau_d = tq * eps[:, 0:2]
            V_next = limit_wheel_rates(st.V + dt * acceleration(tau + tau_d, p), p)
            V_start = st.V
        if has_stuck:
            # a wheel that does not turn: its rate is 0, the other wheel keeps its own
            stuck_l, stuck_r = stuck_wheels(faults, t)
            if stuck_l or stuck_r:
                wheels = body_to_wheels(V_next, p)
                wheels[:, 0] = 0.0 if stuck_l else wheels[:, 0]
                wheels[:, 1] = 0.0 if stuck_r else wheels[:, 1]
                V_next = wheels_to_body(wheels, p)
                V_start = V_next if kinematic else V_start
        episode = slip_factor(faults, t)
        if slip > 0.0 or episode is not None:
            factor = 1.0 + slip * eps[:, 2:4]
            if episode is not None:
                factor = factor * np.asarray(episode)
            V_start = wheels_to_body(body_to_wheels(V_start, p) * factor, p)
            V_move = wheels_to_body(body_to_wheels(V_next, p) * factor, p)
        else:
            V_move = V_next
        if integrator == "exact":
            Vm = 0.5 * (V_start + V_move)
            pose_next = arc_step(st.pose, Vm[:, 0], Vm[:, 1], dt)
        else:
            pose_next = rk4_step_linear_velocity(st.pose, V_start, V_move, dt)
        v_s_next = (shunting_step(st.v_s, err.e_D, c.A, c.B, c.D, dt)
                    if c.kinematic == "bioinspired" else st.v_s)

        _advance(st, k + 1, pose_next, V_next, v_s_next, arena)
        fb.after_plant(k + 1, st.pose, st.V, tau, eps[:, PLANT_NOISE_DIM:], st.alive)
        bad = fb.failed()
        if bad is not None:
            _stop(st, bad & st.alive, k + 1, "diverged", "estimate not finite or unbounded")

    metrics = rec.finish(st)
    metrics.update(fb.metrics())
    extras = fb.extras()
    if rec.envelope is not None:
        extras["envelope"] = rec.envelope
        extras["t"] = np.arange(T + 1, dtype=np.float64) * np.float64(dt)
    return Result(s, seeds, metrics, st.status, st.reason, rec.trajectories(), kept,
                  extras=extras)


def _stop(st: LoopState, mask: NDArray[np.bool_], step: int, status: str, why: str) -> None:
    for i in np.flatnonzero(mask):
        st.status[i] = status
        st.end_step[i] = step
        st.reason[i] = f"{why} at step {step}"
    st.alive &= ~mask


def _advance(st: LoopState, step: int, pose: Array, V: Array, v_s: Array,
             arena: Any) -> None:
    """Commit the new state for members still alive; stop those that diverge or leave."""
    finite = np.isfinite(pose).all(axis=1) & np.isfinite(V).all(axis=1) & np.isfinite(v_s)
    big = (np.abs(pose[:, :2]).max(axis=1) > DIVERGENCE_POSITION_M) | (
        np.abs(V).max(axis=1) > DIVERGENCE_VELOCITY)
    diverged = st.alive & (~finite | big)
    _stop(st, diverged, step, "diverged", "state not finite or unbounded")
    ok = st.alive[:, None]
    st.pose = np.where(ok, pose, st.pose)
    st.V = np.where(ok, V, st.V)
    st.v_s = np.where(st.alive, v_s, st.v_s)
    if arena is not None:
        outside = st.alive & ~arena.contains(st.pose[:, :2])
        _stop(st, outside, step, "left_arena", "robot outside the arena")
