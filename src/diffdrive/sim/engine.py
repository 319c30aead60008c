"""``simulate``: the one driver of the closed loop.

Setup (:mod:`diffdrive.sim.build`) → the compiled step loop over chunks of steps
(:mod:`diffdrive.sim.loop`), fed per chunk with the reference, the members' random numbers and
the plant-fault timeline → the metrics, trajectories and per-step batch statistics, gathered
into a :class:`Result`. A single run is N = 1; Monte Carlo and comparisons use the same call.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numba
import numpy as np
from numpy.typing import NDArray

from diffdrive.scenario.schema import Scenario
from diffdrive.sensors.kernels import SENSOR_KINDS
from diffdrive.sim import loop
from diffdrive.sim.build import (
    any_faults,
    build_reference,
    fault_row_dim,
    loop_params,
    noise_dim,
    plant_faults,
    robot_params,
)
from diffdrive.sim.noise import NoiseStream, fault_seeds
from diffdrive.sim.recorder import BASE_CHANNELS, ESTIMATION_CHANNELS, CsvSink

if TYPE_CHECKING:
    import pandas as pd

Array = NDArray[np.float64]

# Batches at least this large spread their members over numba.get_num_threads() threads.
PARALLEL_MIN_MEMBERS = 64
# The reference is evaluated in blocks of this many steps (no (steps,) arrays of it).
REFERENCE_BLOCK = 1024

__all__ = ["Result", "initial_conditions", "kept_members", "robot_params", "simulate"]


@dataclass
class Result:
    """What a batch run produced.

    Attributes:
        scenario: the validated scenario.
        seeds: (N,) per-member seeds.
        metrics: per-member metric arrays, each (N,); see docs/step.md.
        status: (N,) "ok" | "diverged" | "left_arena".
        reasons: (N,) why a member stopped, "" if it did not.
        trajectories: channel → (rows, K) for the K kept members.
        kept: (K,) indices of the kept members.
        end_step: (N,) the step at which a member stopped, −1 if it ran to the end.
        engine: which loop ran: "compiled" (the only one today).
    """

    scenario: Scenario
    seeds: list[int]
    metrics: dict[str, Array]
    status: NDArray[np.object_]
    reasons: list[str]
    trajectories: dict[str, Array]
    kept: NDArray[np.int64]
    extras: dict[str, Any] = field(default_factory=dict)
    end_step: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    engine: str = "compiled"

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
        """Channel → (rows,) for kept member i (raises if it was not kept)."""
        where = np.flatnonzero(self.kept == i)
        if where.size == 0:
            raise KeyError(f"member {i} was not kept; kept: {self.kept[:10].tolist()}…")
        j = int(where[0])
        return {k: v[:, j] for k, v in self.trajectories.items()}

    def to_dataframe(self, format: Literal["long", "wide"] = "long") -> pd.DataFrame:  # noqa: A002
        """The kept members' trajectories as a pandas DataFrame, "long" (one row a member and
        step) or "wide" (one row a step, columns (channel, member)); needs the pandas extra.
        See :func:`diffdrive.sim.frames.trajectory_frame`."""
        from diffdrive.sim.frames import trajectory_frame

        return trajectory_frame(self, format)

    def metrics_frame(self) -> pd.DataFrame:
        """Every member's metrics as a pandas DataFrame, one row a member; needs the pandas
        extra. See :func:`diffdrive.sim.frames.metrics_frame`."""
        from diffdrive.sim.frames import metrics_frame

        return metrics_frame(self)


def initial_conditions(s: Scenario, n: int, initial_poses: Array | None,
                       initial: Array) -> tuple[Array, Array, Array]:
    """True initial poses (N, 3), their nominal values (N, 3) and velocities (N, 2).

    The true pose is the nominal one plus ``robot.initial_pose_std`` times the member's first
    three initial normals (``initial``: (N, 8)).
    """
    pose0 = np.tile(np.asarray(s.robot.initial_pose, float), (n, 1))
    if initial_poses is not None:
        pose0 = np.asarray(initial_poses, float).reshape(n, 3).copy()
    nominal = pose0.copy()
    pose0 = pose0 + initial[:, :3] * np.asarray(s.robot.initial_pose_std)
    V0 = np.tile(np.asarray(s.robot.initial_velocity, float), (n, 1))
    return pose0, nominal, V0


def kept_members(n: int, keep: Sequence[int] | int | None) -> NDArray[np.int64]:
    """Indices of the members whose trajectories are kept (see :func:`simulate`)."""
    if keep is None:
        return np.arange(min(n, 64))
    if isinstance(keep, int):
        return np.arange(min(n, keep))
    return np.asarray(keep, dtype=np.int64)


def _state(s: Scenario, n: int, pose0: Array, nominal: Array, V0: Array,
           initial: Array) -> loop.LoopState:
    e = s.estimation
    xh = nominal + initial[:, 3:6] * np.asarray(e.initial_error_std)
    var0 = np.asarray(s.robot.initial_pose_std) ** 2 + np.asarray(e.initial_error_std) ** 2
    P = np.tile(np.diag(np.maximum(var0, e.initial_variance_floor)), (n, 1, 1))
    PV = np.tile(np.diag([e.initial_variance_floor] * 2), (n, 1, 1))
    return loop.LoopState(
        pose=np.ascontiguousarray(pose0), V=V0.copy(), Vg=V0.copy(), v_s=np.zeros(n),
        xh=np.ascontiguousarray(xh), P=P, Vh=V0.copy(), PV=PV,
        burst=np.zeros((n, 6), dtype=np.bool_), alive=np.ones(n, dtype=np.bool_),
        status=np.zeros(n, dtype=np.int64), reason=np.zeros(n, dtype=np.int64),
        end=np.full(n, -1, dtype=np.int64))


def _accumulators(n: int) -> loop.Accumulators:
    f = np.zeros
    i = np.int64
    return loop.Accumulators(
        n_recorded=f(n, i), sum_sq=f(n), peak=f(n), final=f(n), max_v=f(n), max_w=f(n),
        max_tau=f(n), v_s_min=f(n), v_s_max=f(n), V1_prev=np.full(n, np.nan),
        V1_inc=np.full(n, -np.inf), last_unsettled=np.full(n, -1, i), e_count=f(n, i),
        e_sum_sq=f(n), e_max=f(n), e_sum_th=f(n), e_sum_nees=f(n), nees_last=f(n),
        nis_sum=f(n), nis_count=f(n, i), repairs=f(n, i), dropouts=f(n, i), outliers=f(n, i),
        rejected=f(n, i))


class _ReferenceBlocks:
    """The reference in blocks of REFERENCE_BLOCK steps, handed out per chunk as (7, rows)."""

    def __init__(self, ref: Any, steps: int, dt: float) -> None:
        self.ref, self.steps, self.dt = ref, steps, dt
        self.start = -1
        self.values = np.zeros((7, 0))

    def rows(self, a: int, b: int) -> Array:
        out = np.empty((7, b - a))
        k = a
        while k < b:
            start = k - k % REFERENCE_BLOCK
            if start != self.start:
                t = np.arange(start, min(start + REFERENCE_BLOCK, self.steps + 1),
                              dtype=np.float64) * np.float64(self.dt)
                R = self.ref(t)
                self.values = np.stack([np.broadcast_to(np.asarray(v, float), t.shape)
                                        for v in R])
                self.start = start
            take = min(b, start + self.values.shape[1]) - k
            out[:, k - a:k - a + take] = self.values[:, k - start:k - start + take]
            k += take
        return out


def _batch_sums(vals: Array, ok: NDArray[np.bool_]) -> tuple[Array, NDArray[np.int64]]:
    """Per row, the sum of the values whose flag is set, and how many. vals, ok: (rows, N)."""
    n = ok.sum(axis=1).astype(np.int64)
    return np.where(ok, vals, 0.0).sum(axis=1), n


def _percentiles(env: Array, k0: int, err: Array, ok: NDArray[np.bool_]) -> None:
    """Envelope rows k0 … from a chunk's position errors (size, N) and alive flags."""
    full = ok.all(axis=1)
    rows = np.flatnonzero(full)
    if rows.size:
        env[k0 + rows] = np.percentile(err[rows], [5.0, 50.0, 95.0], axis=1).T
    for r in np.flatnonzero(~full & ok.any(axis=1)):
        env[k0 + r] = np.percentile(err[r][ok[r]], [5.0, 50.0, 95.0])


def simulate(scenario: Scenario, seeds: Sequence[int] | None = None,
             initial_poses: Array | None = None, keep: Sequence[int] | int | None = None,
             progress: Callable[[int], None] | None = None, envelope: bool = False,
             stream_to: Path | None = None, decimate: int = 1) -> Result:
    """Run the closed loop for a batch of members (docs/step.md).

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
    Returns:
        a :class:`Result`.
    """
    s = scenario
    seeds = [s.seed] if seeds is None else [int(x) for x in seeds]
    N = len(seeds)
    T = s.steps
    est = bool(s.estimation.enabled)
    D = noise_dim(s)
    noise = NoiseStream(seeds, D, T + 1)
    pose0, nominal, V0 = initial_conditions(s, N, initial_poses, noise.initial)

    kept = kept_members(N, keep)
    slot = np.full(N, -1, dtype=np.int64)
    dups: list[tuple[int, int]] = []
    for jj, member in enumerate(kept.tolist()):
        if not -N <= member < N:
            raise IndexError(f"kept member {member} is out of range for {N} members")
        member %= N
        if slot[member] < 0:
            slot[member] = jj
        else:
            dups.append((jj, int(slot[member])))
    channels = BASE_CHANNELS + (ESTIMATION_CHANNELS if est else ())
    dec = max(1, int(decimate))
    rows = T // dec + 1 + (1 if T % dec else 0)
    traj = np.zeros((len(channels), rows, len(kept)))
    sink = CsvSink(stream_to, channels) if stream_to is not None and len(kept) > 0 else None

    p = robot_params(s)
    lp, cs = loop_params(s, p, envelope, dec, int(kept[0]) % N if sink is not None else -1)
    st = _state(s, N, pose0, nominal, V0, noise.initial)
    ac = _accumulators(N)

    refs = _ReferenceBlocks(build_reference(s), T, s.dt)
    chunk = noise.chunk
    eps = np.empty((N, chunk, D))
    faulty = any_faults(s)
    fgens = [np.random.default_rng(f) for f in fault_seeds(seeds)] if faulty else []
    DF = fault_row_dim(s)
    feps = np.empty((N, chunk, DF)) if faulty else np.zeros((1, 1, 1))
    per_step = envelope or est
    stepf = np.zeros((3, chunk + 1, N) if per_step else (3, 1, 1))
    stepok = np.zeros(stepf.shape, dtype=np.uint8)
    sbuf = np.zeros((len(channels), chunk) if sink is not None else (1, 1))
    env = np.full((T + 1, 3), np.nan) if envelope else None
    nees_t, nis_t = np.zeros(T + 1), np.zeros(T + 1)
    nees_n, nis_n = np.zeros(T + 1, dtype=np.int64), np.zeros(T + 1, dtype=np.int64)
    threads = numba.get_num_threads() if N >= PARALLEL_MIN_MEMBERS else 1
    bounds = np.linspace(0, N, threads + 1).astype(int)
    pool = ThreadPoolExecutor(threads) if threads > 1 else None
    for k0 in range(0, T + 1, chunk):
        size = min(chunk, T + 1 - k0)
        for i, gen in enumerate(noise.gens):
            gen.standard_normal(out=eps[i, :size])
        for i, gen in enumerate(fgens):
            gen.standard_normal(out=feps[i, :size])
        if per_step:
            stepok[:] = 0
        args = (k0, k0 + size, lp, cs, st, ac, refs.rows(k0, k0 + size), eps, feps,
                plant_faults(s, k0, k0 + size), traj, slot, stepf, stepok, sbuf)
        if pool is None:
            loop.run_chunk(0, N, *args)
        else:
            futures = [pool.submit(loop.run_chunk, int(a), int(b), *args)
                       for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
            for f in futures:
                f.result()
        if env is not None:
            _percentiles(env, k0, stepf[0, :size], stepok[0, :size].astype(bool))
        if est:
            ok = stepok.astype(bool)
            nees_t[k0:k0 + size], nees_n[k0:k0 + size] = _batch_sums(stepf[1, :size],
                                                                     ok[1, :size])
            hi = min(k0 + size, T)  # the NIS of step k0 + r sits in row r
            nis_t[k0 + 1:hi + 1], nis_n[k0 + 1:hi + 1] = _batch_sums(
                stepf[2, 1:hi - k0 + 1], ok[2, 1:hi - k0 + 1])
        if sink is not None:
            for kk in range(size):
                sink.add(sbuf[:, kk].tolist())
        if progress is not None:
            for k in range(k0 + (-k0) % 100, k0 + size, 100):
                progress(k)
    if pool is not None:
        pool.shutdown()
    if sink is not None:
        sink.close()
    for jj, first in dups:
        traj[:, :, jj] = traj[:, :, first]

    status = np.array([loop.STATUSES[c] for c in st.status], dtype=object)
    reasons = [f"{loop.REASONS[st.reason[m]]} at step {st.end[m]}" if st.status[m] else ""
               for m in range(N)]
    metrics = _metrics(ac, st, s, est)
    extras: dict[str, Any] = {}
    if est:
        dof = lp.sensors[lp.est.primary].dim if lp.est.primary >= 0 else 0
        with np.errstate(invalid="ignore", divide="ignore"):
            extras["consistency"] = {
                "nees_avg": np.where(nees_n > 0, nees_t / np.maximum(nees_n, 1), np.nan),
                "nis_avg": np.where(nis_n > 0, nis_t / np.maximum(nis_n, 1), np.nan),
                "runs": int(nees_n.max()), "nees_dof": 3, "nis_dof": int(dof),
                "nis_sensor": (SENSOR_KINDS[lp.est.primary] if lp.est.primary >= 0
                               else "none"),
                "nees_runs": nees_n, "nis_runs": nis_n}
    if env is not None:
        extras["envelope"] = env
        extras["t"] = np.arange(T + 1, dtype=np.float64) * np.float64(s.dt)
    trajectories = {name: traj[c] for c, name in enumerate(channels)}
    return Result(s, seeds, metrics, status, reasons, trajectories, kept, extras=extras,
                  end_step=st.end.copy())


def _metrics(ac: loop.Accumulators, st: loop.LoopState, s: Scenario,
             est: bool) -> dict[str, NDArray[Any]]:
    T = s.steps
    cnt = np.maximum(ac.n_recorded, 1)
    # Settling time: the first t_k after which every recorded error is within the band, i.e.
    # t of the last step above it (0 if none). None exists (NaN) if the error is above it at
    # the last step T, or if the member stopped early: it never settled over the whole run.
    last = ac.last_unsettled
    never = (last >= T) | (st.end >= 0)
    settle = np.where(never, np.nan, np.maximum(last, 0) * s.dt)
    inc = ac.V1_inc
    out: dict[str, NDArray[Any]] = {
        "final_position_error_m": ac.final.copy(),
        "rmse_position_error_m": np.sqrt(ac.sum_sq / cnt),
        "peak_position_error_m": ac.peak.copy(),
        "max_abs_v_cmd": ac.max_v.copy(),
        "max_abs_omega_cmd": ac.max_w.copy(),
        "max_abs_torque": ac.max_tau.copy(),
        "lyapunov_max_increase": np.where(np.isfinite(inc), inc, 0.0),
        "settling_time_s": settle,
        "v_s_min": ac.v_s_min.copy(),
        "v_s_max": ac.v_s_max.copy(),
        "steps_run": ac.n_recorded.copy(),
    }
    if est:
        ec = np.maximum(ac.e_count, 1)
        with np.errstate(invalid="ignore"):
            out.update({
                "rmse_estimation_position_m": np.sqrt(ac.e_sum_sq / ec),
                "max_estimation_position_error_m": ac.e_max.copy(),
                "rmse_estimation_heading_rad": np.sqrt(ac.e_sum_th / ec),
                "nees_mean": ac.e_sum_nees / ec,
                "nis_mean": np.where(ac.nis_count > 0,
                                     ac.nis_sum / np.maximum(ac.nis_count, 1), np.nan),
                "covariance_repairs": ac.repairs.copy(),
                "dropouts": ac.dropouts.copy(),
                "outliers_injected": ac.outliers.copy(),
                "gate_rejections": ac.rejected.copy(),
            })
    return out
