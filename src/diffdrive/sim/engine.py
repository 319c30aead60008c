"""``simulate``: the one driver of the closed loop.

Setup (:mod:`diffdrive.sim.build`) → the compiled step loop over chunks of steps
(:mod:`diffdrive.sim.loop`), fed per chunk with the reference, the members' random numbers and
the plant-fault timeline → the metrics, trajectories and per-step batch statistics, gathered
into a :class:`Result`. A single run is N = 1; Monte Carlo and comparisons use the same call.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numba
import numpy as np
from numpy.typing import NDArray

from diffdrive.components import USER_ERRORS, ComponentError, error_line
from diffdrive.estimation.detect import CATEGORIES
from diffdrive.scenario.schema import Scenario
from diffdrive.sensors.kernels import RANGES, SENSOR_KINDS
from diffdrive.sim import loop
from diffdrive.sim.build import (
    build_reference,
    kidnaps,
    plant_faults,
    robot_params,
    robot_vector,
)
from diffdrive.sim.noise import NoiseStream, fault_seeds
from diffdrive.sim.plan import Plan, make_plan
from diffdrive.sim.plug import build_plug, measurement_models
from diffdrive.sim.recorder import BASE_CHANNELS, ESTIMATION_CHANNELS, CsvSink

if TYPE_CHECKING:
    import pandas as pd

Array = NDArray[np.float64]

# Batches at least this large spread their members over numba.get_num_threads() threads
# (with the particle filter, whose member-step costs thousands of the others', from 2).
PARALLEL_MIN_MEMBERS = 64
PF_PARALLEL_MIN_MEMBERS = 2
# Estimator health (docs/step.md, Metrics): a run whose time-averaged NEES exceeds this many
# times its 3 degrees of freedom, or whose filters rejected more than this fraction of the
# readings offered to them, is flagged ``estimator_inconsistent`` and warned about.
NEES_BOUND_PER_DOF = 10.0
GATED_BOUND = 0.5
# The reference is evaluated in blocks of this many steps (no (steps,) arrays of it).
REFERENCE_BLOCK = 1024

__all__ = ["Batch", "Result", "initial_conditions", "kept_members", "robot_params", "simulate"]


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
        engine: which loop ran: "compiled", or "python" (the step-by-step loop that runs
            users' Python components through the same stage kernels).
        engine_reason: why the run is not on the compiled loop ("" if it is).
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
    engine_reason: str = ""

    @property
    def n(self) -> int:
        return len(self.seeds)

    def member_metrics(self, i: int) -> dict[str, Any]:
        """The metrics of member i as a JSON-ready dict (the ``metrics.json`` contract)."""
        out: dict[str, Any] = {"status": str(self.status[i])}
        for k, v in self.metrics.items():
            val = v[i]
            if k in CATEGORIES:
                out[k] = CATEGORIES[k][int(val)]
            elif np.issubdtype(v.dtype, np.integer):
                out[k] = int(val)
            else:  # a value that does not exist (never settled) is None, never NaN
                out[k] = float(val) if np.isfinite(val) else None
        if self.reasons[i]:
            out["stop_reason"] = self.reasons[i]
        out["engine"] = self.engine
        if self.engine_reason:
            out["engine_reason"] = self.engine_reason
        warnings = self.warnings(i)
        if warnings:
            out["warnings"] = warnings
        return out

    def warnings(self, i: int) -> list[str]:
        """What is wrong with member i's run although it completed: an inconsistent estimator
        (the bounds NEES_BOUND_PER_DOF and GATED_BOUND, docs/step.md)."""
        m = self.metrics
        if "estimator_inconsistent" not in m or not m["estimator_inconsistent"][i]:
            return []
        nees = float(m["nees_mean"][i])
        rej, upd = int(m["gate_rejections"][i]), int(m["filter_updates"][i])
        why = []
        if not nees <= NEES_BOUND_PER_DOF * 3:
            why.append(f"mean NEES {nees:.4g} > {NEES_BOUND_PER_DOF * 3:g} (10 x its 3 dof)")
        if rej > GATED_BOUND * max(upd, 1):
            why.append(f"{rej} of {upd} readings rejected by the gate (> {GATED_BOUND:.0%})")
        return ["estimator inconsistent: " + ", ".join(why)]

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


def initial_conditions(plan: Plan, initial_poses: Array | None,
                       initial: Array) -> tuple[Array, Array, Array]:
    """True initial poses (N, 3), their nominal values (N, 3) and velocities (N, 2).

    The true pose is the nominal one plus ``robot.initial_pose_std`` times the member's first
    three initial normals (``initial``: (N, 8)).
    """
    n = plan.n
    nominal = plan.pose.copy()
    if initial_poses is not None:
        nominal = np.asarray(initial_poses, float).reshape(n, 3).copy()
    pose0 = nominal + initial[:, :3] * plan.pose_std
    return pose0, nominal, plan.V0.copy()


def kept_members(n: int, keep: Sequence[int] | int | None) -> NDArray[np.int64]:
    """Indices of the members whose trajectories are kept (see :func:`simulate`)."""
    if keep is None:
        return np.arange(min(n, 64))
    if isinstance(keep, int):
        return np.arange(min(n, keep))
    return np.asarray(keep, dtype=np.int64)


def on_threads(pool: ThreadPoolExecutor | None, bounds: NDArray[np.int64], fn: Any,
               *args: Any) -> None:
    """``fn(i0, i1, *args)`` on each range of members [bounds[j], bounds[j+1]) on the pool's
    threads (the kernels release the GIL), or on all members here without a pool."""
    if pool is None:
        fn(0, int(bounds[-1]), *args)
        return
    for f in [pool.submit(fn, int(a), int(b), *args)
              for a, b in zip(bounds[:-1], bounds[1:], strict=True)]:
        f.result()


def user_call(what: str, call: str, k: int, dt: float, fn: Callable[..., Any],
              *args: Any) -> Any:
    """``fn(*args)``, a user's object's method at step ``k``; its error (``SystemExit``
    included) is one line naming the component, the call and the error."""
    try:
        return fn(*args)
    except USER_ERRORS as exc:
        raise ComponentError(f"{what}: {call} at step {k} (t = {k * dt:g} s) failed "
                             f"({error_line(exc)}); the protocol is in docs/api.md") from None


class _ReferenceBlocks:
    """The reference in blocks of REFERENCE_BLOCK steps, handed out per chunk as (7, rows).
    ``label`` names a user's reference (its errors are then one line), None a built-in."""

    def __init__(self, ref: Any, steps: int, dt: float, label: str | None = None) -> None:
        self.ref, self.steps, self.dt, self.label = ref, steps, dt, label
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
                if self.label is None:
                    self.values = _sampled(self.ref, t)
                else:
                    self.values = user_call(f"the reference {self.label!r}",
                                            f"the call on t = {t[0]:g} … {t[-1]:g} s", start,
                                            self.dt, _sampled, self.ref, t)
                self.start = start
            take = min(b, start + self.values.shape[1]) - k
            out[:, k - a:k - a + take] = self.values[:, k - start:k - start + take]
            k += take
        return out


def _codes(update: Callable[..., Any], n: int, *args: Any) -> NDArray[np.int64]:
    """An estimator's update and its (n,) return codes."""
    rc = np.asarray(update(*args), dtype=np.int64)
    if rc.shape != (n,):
        raise ValueError(f"returned shape {rc.shape}, expected ({n},)")
    return rc


def _estimate(f: Any, n: int, dim: int) -> tuple[Array, Array]:
    """An estimator's x (n, dim) and P (n, dim, dim)."""
    xs, Ps = np.asarray(f.x, dtype=np.float64), np.asarray(f.P, dtype=np.float64)
    if xs.shape != (n, dim) or Ps.shape != (n, dim, dim):
        raise ValueError(f"x has shape {xs.shape} and P {Ps.shape}, expected ({n}, {dim}) and "
                         f"({n}, {dim}, {dim})")
    return xs, Ps


def _sampled(ref: Any, t: Array) -> Array:
    """(7, len(t)) of a reference's seven signals (each broadcast to t's shape)."""
    return np.stack([np.broadcast_to(np.asarray(v, float), t.shape) for v in ref(t)])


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
             stream_to: Path | None = None, decimate: int = 1,
             components: dict[str, Any] | None = None,
             values: Mapping[str, Sequence[Any]] | None = None,
             scenarios: Sequence[Scenario] | None = None) -> Result:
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
        components: users' components given as objects, slot → object (see
            :mod:`diffdrive.components`), beside those the scenario names.
        values: parameters per member: scenario key → one value per seed. Member i runs the
            scenario with ``values[key][i]`` and gives the same bits as a run of that
            scenario alone (:mod:`diffdrive.sim.plan`).
        scenarios: or each member's own scenario, variants of ``scenario`` that differ in
            numbers only (a sweep's points).
    Returns:
        a :class:`Result`; ``Result.engine`` names the loop that ran and
        ``Result.engine_reason`` why it was not the compiled one.
    """
    b = Batch(scenario, seeds, initial_poses, keep, envelope, stream_to, decimate, components,
              values, scenarios)
    k0 = 0
    while k0 <= b.T:
        size = b.load_chunk(k0)
        if b.plug.engine == "compiled":
            b.compiled_chunk()
        else:
            for kk in range(size):
                b.python_step(kk)
        b.close_chunk(progress)
        k0 += size
    return b.result()


class Batch:
    """One batch run: its setup, its state, and the two ways to advance it: a chunk of steps
    on the compiled loop, or one step from Python through the same stage kernels (for users'
    Python components, and for environments that set the command themselves)."""

    def __init__(self, scenario: Scenario, seeds: Sequence[int] | None = None,
                 initial_poses: Array | None = None,
                 keep: Sequence[int] | int | None = None, envelope: bool = False,
                 stream_to: Path | None = None, decimate: int = 1,
                 components: dict[str, Any] | None = None,
                 values: Mapping[str, Sequence[Any]] | None = None,
                 scenarios: Sequence[Scenario] | None = None) -> None:
        s = self.s = scenario
        self.seeds = seeds = [s.seed] if seeds is None else [int(x) for x in seeds]
        N = self.N = len(seeds)
        T = self.T = s.steps
        est = self.est = bool(s.estimation.enabled)

        kept = self.kept = kept_members(N, keep)
        slot = self.slot = np.full(N, -1, dtype=np.int64)
        self.dups: list[tuple[int, int]] = []
        for jj, member in enumerate(kept.tolist()):
            if not -N <= member < N:
                raise IndexError(f"kept member {member} is out of range for {N} members")
            member %= N
            if slot[member] < 0:
                slot[member] = jj
            else:
                self.dups.append((jj, int(slot[member])))
        self.channels = BASE_CHANNELS + (ESTIMATION_CHANNELS if est else ())
        dec = max(1, int(decimate))
        rows = T // dec + 1 + (1 if T % dec else 0)
        self.traj = np.zeros((len(self.channels), rows, len(kept)))
        self.sink = CsvSink(stream_to, self.channels) if stream_to is not None and len(
            kept) > 0 else None

        p = self.p = robot_params(s)
        self.plug = build_plug(s, p, seeds, components)
        plan = self.plan = make_plan(
            s, seeds, values, envelope=envelope, decimate=dec,
            stream=int(kept[0]) % N if self.sink is not None else -1,
            user_law=self.plug.kin is not None,
            user_torque=self.plug.tq is not None and self.plug.tq.compiled, scenarios=scenarios)
        lp, cs = self.lp, self.cs = plan.lp, plan.cs
        self.MP = plan.MP
        D = self.D = plan.noise_dim
        noise = self.noise = NoiseStream(seeds, D, T + 1)
        pose0, nominal, V0 = initial_conditions(plan, initial_poses, noise.initial)
        self.st = plan.state(pose0, nominal + noise.initial[:, 3:6] * plan.error_std)
        self.pfs = plan.particles(self.st)
        self.pw = loop.new_pf_scratch(lp, self.pfs, cs.beams)
        self.ac = loop.new_accumulators(N)
        self.dx = plan.detector()
        self.ad = plan.adaptive_noise()
        self.robot = robot_vector(p)
        pl = self.plug
        kin, tq = pl.pointers()
        self.laws = (kin, tq, pl.ks, pl.kp, pl.ts, pl.tp, plan.robots)
        if pl.plant is not None:
            self._call("plant", "reset()", 0, pl.plant.reset, self.st.pose.copy(),
                       self.st.V.copy())
        if pl.pose_est is not None:
            self._call("pose_estimator", "reset()", 0, pl.pose_est.reset, self.st.xh.copy(),
                       self.st.P.copy())
        if pl.vel_est is not None:
            self._call("velocity_estimator", "reset()", 0, pl.vel_est.reset,
                       self.st.Vh.copy(), self.st.PV.copy())
        self.models = measurement_models(lp, cs) if (
            pl.pose_est is not None or pl.vel_est is not None) else []

        ref = pl.reference if pl.reference is not None else build_reference(s, seeds)
        label = pl.names.get("reference") or (s.reference.function
                                              if s.reference.kind == "custom" else None)
        self.refs = _ReferenceBlocks(ref, T, s.dt, label)
        chunk = self.chunk = noise.chunk
        self.kidnaps = kidnaps(s)  # step → jump: a chunk boundary each (load_chunk)
        self.kidnapped: set[int] = set()
        self.eps = np.empty((N, chunk, D))
        faulty = plan.fault_dim > 0
        self.fgens = [np.random.default_rng(f) for f in fault_seeds(seeds)] if faulty else []
        self.feps = np.empty((N, chunk, plan.fault_dim)) if faulty else np.zeros((1, 1, 1))
        self.per_step = envelope or est
        self.stepf = np.zeros((3, chunk + 1, N) if self.per_step else (3, 1, 1))
        self.stepok = np.zeros(self.stepf.shape, dtype=np.uint8)
        self.sbuf = np.zeros((len(self.channels), chunk) if self.sink is not None else (1, 1))
        self.env = np.full((T + 1, 3), np.nan) if envelope else None
        self.nees_t, self.nis_t = np.zeros(T + 1), np.zeros(T + 1)
        self.nees_n = np.zeros(T + 1, dtype=np.int64)
        self.nis_n = np.zeros(T + 1, dtype=np.int64)
        # a particle filter's member is heavy enough to spread small batches over threads
        parallel = N >= (PF_PARALLEL_MIN_MEMBERS if self.pfs.pp.on else PARALLEL_MIN_MEMBERS)
        threads = min(numba.get_num_threads(), N) if parallel else 1
        self.bounds = np.linspace(0, N, threads + 1).astype(int)
        self.pool = ThreadPoolExecutor(threads) if threads > 1 else None
        # the step-by-step loop's rows (docs/api.md, Components)
        self.E = np.zeros((N, 5))
        self.CMD = np.zeros((N, 6))
        self.PS = np.zeros((N, 9))
        self.Zm = np.zeros((N, loop.N_SENSORS, loop.READING_WIDTH))
        self.code = np.zeros((N, loop.N_SENSORS), dtype=np.int64)
        self.VO = np.zeros((N, 3))
        self.PO = np.zeros((N, 2))
        self.U = np.zeros((N, 2))
        self.rho = np.zeros((N, max(cs.beams.size, 1)))
        self.ws = loop.new_scratch()  # one member's scratch, reused by every stage call
        self.nobook = loop.new_book(0, 0, 0)
        self.k0 = 0
        self.size = 0

    def load_chunk(self, k0: int) -> int:
        """Draw the random numbers and the reference of steps k0 … (a chunk, which ends
        before the next kidnap's step); its size. A kidnap at step k0 first moves the living
        members' true poses (:meth:`kidnap`)."""
        self.k0 = k0
        size = min(self.chunk, self.T + 1 - k0)
        for k in self.kidnaps:
            if k0 < k < k0 + size:
                size = k - k0
        self.size = size
        if k0 in self.kidnaps and k0 not in self.kidnapped:
            self.kidnap(*self.kidnaps[k0])
            self.kidnapped.add(k0)
        for i, gen in enumerate(self.noise.gens):
            gen.standard_normal(out=self.eps[i, :size])
        for i, gen in enumerate(self.fgens):
            gen.standard_normal(out=self.feps[i, :size])
        if self.per_step:
            self.stepok[:] = 0
        self.ref = self.refs.rows(k0, k0 + size)
        self.pf = plant_faults(self.s, k0, k0 + size)
        return size

    def kidnap(self, dx: float, dy: float, dth: float) -> None:
        """The kidnapped robot (``robot.faults.kidnap``, docs/step.md): the living members'
        true poses moved by (dx, dy) and turned by dth, before the step's command, their
        estimates told nothing; a plant of its own state (MuJoCo's) moves it the same way."""
        alive = self.st.alive
        self.st.pose[alive] += (dx, dy, dth)
        plant = self.plug.plant
        if plant is not None:
            plant.kidnap(dx, dy, dth, alive.copy())

    def compiled_chunk(self) -> None:
        """The loaded chunk on the compiled loop, member ranges on threads."""
        args = (self.k0, self.k0 + self.size, self.lp, self.MP, self.cs, self.st, self.ac,
                self.ref,
                self.eps, self.feps, self.pf, self.traj, self.slot, self.stepf, self.stepok,
                self.sbuf, *self.laws)
        if self.dx.on or self.ad.on:
            on_threads(self.pool, self.bounds, loop.run_chunk_online, *args, self.dx, self.ad)
        else:
            on_threads(self.pool, self.bounds, loop.run_chunk, *args, self.pfs)

    def _call(self, slot: str, call: str, k: int, fn: Callable[..., Any], *args: Any) -> Any:
        """A user's object's method, its error one line naming it (:func:`user_call`)."""
        name = self.plug.names.get(slot, slot)
        return user_call(f"the {slot.replace('_', ' ')} {name!r}", call, k, self.lp.dt, fn,
                         *args)

    def errors(self, kk: int) -> Array:
        """(N, 5) (e_D, e_L, e_θ, v, ω) of row kk of the loaded chunk, from the feedback state."""
        loop.stage_errors(0, self.N, kk, self.lp, self.MP, self.st, self.ref, self.E)
        return self.E

    def python_step(self, kk: int, command: Array | None = None) -> None:
        """Step k0 + kk from Python: the stages of run_chunk, with the user's Python
        components in their slots. ``command`` (N, 2): (v_r, ω_r) set by the caller (an
        environment's policy) instead of the kinematic law, or (N, 4) with the torques."""
        lp, MP, st, ac, pl, N = self.lp, self.MP, self.st, self.ac, self.plug, self.N
        k = self.k0 + kk
        t = k * lp.dt
        E, CMD = self.errors(kk), self.CMD
        given = command is not None or pl.kin_python
        if command is not None:
            c = np.asarray(command, dtype=np.float64)
            CMD[:, :2] = c[:, :2]
            CMD[:, 2:4] = 0.0
        elif pl.kin_python:
            assert pl.kin is not None
            ref = np.ascontiguousarray(np.broadcast_to(self.ref[3:7, kk], (N, 4)))
            CMD[:, :4] = pl.kin.call(k, t, N, t, E[:, :3].copy(), ref, E[:, 3:5].copy(),
                                     pl.ks, pl.kp, lp.dt)
        torques_given = command is not None and np.shape(command)[1] == 4
        torque_here = lp.control.torque and not pl.tq_python and not torques_given
        loop.stage_command(0, N, k, kk, lp, MP, st, self.ref, *self.laws[:6], self.plan.robots,
                           E, CMD,
                           given, torque_here)
        if lp.control.torque and not torque_here:
            if torques_given:
                CMD[:, 4:6] = np.asarray(command, dtype=np.float64)[:, 2:4]
            else:
                assert pl.tq is not None
                CMD[:, 4:6] = pl.tq.call(k, t, N, t, CMD[:, :4].copy(), E[:, 3:5].copy(),
                                         pl.ts, pl.tp, self.robot, lp.dt)
            loop.stage_torque_limits(0, N, self.plan.robots, CMD)
        loop.stage_record(0, N, k, kk, lp, MP, st, ac, self.ref, CMD, self.traj, self.slot,
                          self.stepf, self.stepok, self.sbuf, self.ws)
        if k == self.T:
            return
        step = k + 1
        if pl.plant is not None:
            self._call("plant", "step()", k, self._plant_step, k, kk, CMD)
        else:
            loop.stage_model_plant(0, N, kk, lp, MP, st, self.eps, self.pf, CMD, self.PS)
        loop.stage_accept(0, N, step, lp, MP, self.cs, st, E, self.PS)
        if not self.est:
            return
        sr = lp.sensors[RANGES]
        rho, given = self.rho, False
        if pl.plant is not None and hasattr(pl.plant, "ranges") and sr.enabled \
                and step % sr.period == 0:  # the plant's own ray cast (MuJoCo's mj_multiRay)
            rho = np.ascontiguousarray(self._call("plant", "ranges()", step, pl.plant.ranges,
                                                  self.cs.beams, lp.rng.max_range),
                                       dtype=np.float64)
            given = True
        loop.stage_measure(0, N, step, kk, lp, MP, self.cs, st, ac, self.eps, self.feps, self.Zm,
                           self.code, rho, given, self.ws)
        if pl.vel_est is not None and not lp.plant.kinematic:
            self._user_filter("velocity_estimator", pl.vel_est, step, range(0, 3),
                              CMD[:, 4:6].copy(), None, st.Vh, st.PV, self.VO)
        else:
            loop.stage_velocity(0, N, lp, MP, st, ac, self.Zm, self.code, CMD, self.PS,
                                self.VO, self.ws, self.nobook, self.dx, self.ad)
        if pl.pose_est is not None:
            loop.stage_pose_input(0, N, lp, MP, st, self.PS, self.VO, self.U)
            if lp.est.wheel_input:
                e = lp.est
                Qu = np.tile(np.diag([e.qw0, e.qw1, e.qw2, e.qw3]), (N, 1, 1))
            else:
                Qu = st.PV.copy()
            self._user_filter("pose_estimator", pl.pose_est, step, range(3, 6),
                              self.U.copy(), Qu, st.xh, st.P, self.PO)
            self.PO[:, 1] = np.nan
        else:
            loop.stage_pose(0, N, step, lp, MP, self.cs, st, ac, self.Zm, self.code, self.PS,
                            self.VO, self.PO, self.ws, self.nobook, self.pfs, self.pw, self.dx,
                            self.ad)
        loop.stage_end(0, N, step, kk, st, ac, self.VO, self.PO, self.stepf, self.stepok)

    def _plant_step(self, k: int, kk: int, CMD: Array) -> None:
        """A user's plant's step into the plant rows (a wrong result fails as its call)."""
        out = self.plug.plant.step(k, CMD[:, [0, 1, 4, 5]], self.pf[kk], self.eps[:, kk])
        self.PS[:, 0:3], self.PS[:, 3:5], self.PS[:, 5:7] = out.pose, out.V, out.Vg
        self.PS[:, 7:9] = out.u

    def _user_filter(self, slot: str, f: Any, step: int, kinds: range, u: Array,
                     Qu: Array | None, x: Array, P: Array, out: Array) -> None:
        """A user's estimator through one step: predict, an update per sensor with readings,
        then its estimate into the loop's state (living members). out[:, 0]: −1 a non-finite
        estimate, 1 some update repaired its covariance, else 0. An error of the estimator's
        (or a result of the wrong shape) is one line naming it and the call."""
        alive = self.st.alive.copy()
        if Qu is None:
            out[:, 1:3] = x  # V̂ before the step (the pose filter's midpoint input)
            self._call(slot, "predict()", step, f.predict, step, u, self.lp.dt)
        else:
            self._call(slot, "predict()", step, f.predict, step, u, Qu, self.lp.dt)
        repaired = np.zeros(self.N, dtype=bool)
        for kind in kinds:
            have = (self.code[:, kind] == loop.READING) & alive
            if not have.any():
                continue
            m = self.lp.sensors[kind].dim
            rc = self._call(slot, f"update() of the {SENSOR_KINDS[kind]} readings", step,
                            _codes, f.update, self.N, step, self.Zm[:, kind, :m].copy(), have,
                            self.models[kind])
            self.ac.updates[have] += 1
            self.ac.rejected[have & (rc == 3)] += 1
            repaired |= have & (rc == 1)
        xs, Ps = self._call(slot, "reading its x and P", step, _estimate, f, self.N,
                            x.shape[1])
        x[alive] = xs[alive]
        P[alive] = Ps[alive]
        finite = np.isfinite(xs).all(axis=1) & np.isfinite(Ps).all(axis=(1, 2))
        out[:, 0] = np.where(finite, repaired.astype(np.float64), -1.0)

    def close_chunk(self, progress: Callable[[int], None] | None = None) -> None:
        """The loaded chunk's per-step statistics, stream rows and progress."""
        k0, size = self.k0, self.size
        if self.env is not None:
            _percentiles(self.env, k0, self.stepf[0, :size],
                         self.stepok[0, :size].astype(bool))
        if self.est:
            ok = self.stepok.astype(bool)
            self.nees_t[k0:k0 + size], self.nees_n[k0:k0 + size] = _batch_sums(
                self.stepf[1, :size], ok[1, :size])
            hi = min(k0 + size, self.T)  # the NIS of step k0 + r sits in row r
            self.nis_t[k0 + 1:hi + 1], self.nis_n[k0 + 1:hi + 1] = _batch_sums(
                self.stepf[2, 1:hi - k0 + 1], ok[2, 1:hi - k0 + 1])
        if self.sink is not None:
            for kk in range(size):
                self.sink.add(self.sbuf[:, kk].tolist())
        if progress is not None:
            for k in range(k0 + (-k0) % 100, k0 + size, 100):
                progress(k)

    def result(self) -> Result:
        """The run's :class:`Result` (closes the stream and the threads)."""
        s, st, lp, N, T = self.s, self.st, self.lp, self.N, self.T
        if self.pool is not None:
            self.pool.shutdown()
        if self.sink is not None:
            self.sink.close()
        traj = self.traj
        for jj, first in self.dups:
            traj[:, :, jj] = traj[:, :, first]
        status = np.array([loop.STATUSES[c] for c in st.status], dtype=object)
        reasons = [f"{loop.REASONS[st.reason[m]]} at step {st.end[m]}" if st.status[m] else ""
                   for m in range(N)]
        metrics = _metrics(self.ac, st, s, self.est, self.dx if self.dx.on else None)

        if hasattr(self.plug.plant, "metrics"):  # a plant's own per-member metrics, (N,) each
            metrics.update(self.plug.plant.metrics())
        extras: dict[str, Any] = {}
        if self.ad.on:  # what the adaptive R learnt: σ over the prior σ per sensor component
            ratio = np.sqrt(self.ad.s)
            metrics.update(adapted_metrics(lp, ratio,
                                           s.estimation.pose_filter in ("ukf", "ekf")))
            extras["adaptive"] = {"sigma_ratio": ratio, "components": list(loop.AD_COMPONENTS)}
        if self.est:
            dof = lp.sensors[lp.est.primary].dim if lp.est.primary >= 0 else 0
            nees_t, nees_n, nis_t, nis_n = self.nees_t, self.nees_n, self.nis_t, self.nis_n
            with np.errstate(invalid="ignore", divide="ignore"):
                extras["consistency"] = {
                    "nees_avg": np.where(nees_n > 0, nees_t / np.maximum(nees_n, 1), np.nan),
                    "nis_avg": np.where(nis_n > 0, nis_t / np.maximum(nis_n, 1), np.nan),
                    "runs": int(nees_n.max()), "nees_dof": 3, "nis_dof": int(dof),
                    "nis_sensor": (SENSOR_KINDS[lp.est.primary] if lp.est.primary >= 0
                                   else "none"),
                    "nees_runs": nees_n, "nis_runs": nis_n}
        if self.dx.on:  # the detector's statistics at the end, (N, DET_SLOTS, 2)
            g = self.dx.G[:, :loop.DET_Q]
            extras["detect"] = {"cusum": g.reshape(N, -1, 2).copy(),
                                "components": detect_components()}
        if self.pfs.pp.on:  # the particle filter's counts per member
            c = self.pfs.counts
            extras["pf"] = {"particles": int(self.pfs.X.shape[1]), "resamples": c[:, 0].copy(),
                            "collapses": c[:, 1].copy(), "zero_weights": c[:, 2].copy(),
                            "injections": c[:, 3].copy()}
            metrics["pf_injections"] = c[:, 3].copy()  # augmented MCL's random particles
        if self.env is not None:
            extras["envelope"] = self.env
            extras["t"] = np.arange(T + 1, dtype=np.float64) * np.float64(s.dt)
        trajectories = {name: traj[c] for c, name in enumerate(self.channels)}
        return Result(s, self.seeds, metrics, status, reasons, trajectories, self.kept,
                      extras=extras, end_step=st.end.copy(), engine=self.plug.engine,
                      engine_reason=self.plug.reason)


def adapted_slots(lp: loop.LoopParams, pose_level: bool) -> list[int]:
    """The adaptive R's slots (loop.AD_COMPONENTS) of the sensors the built-in filters read:
    enabled, the wheel sensors in dynamic mode only, the pose-level ones with ``pose_level``
    (the built-in pose filter)."""
    out: list[int] = []
    for kind in range(loop.N_SENSORS):
        if not lp.sensors[kind].enabled or (kind <= loop.GYRO and lp.plant.kinematic) or (
                kind > loop.GYRO and not pose_level):
            continue
        out += list(range(loop.AD_AT[kind], loop.AD_AT[kind + 1]))
    return out


def adapted_metrics(lp: loop.LoopParams, ratio: Array, pose_level: bool) -> dict[str, Array]:
    """The adaptive R's metrics from its σ ratios (N, AD_SLOTS) (√ of the scales):
    ``adapted_sigma_ratio_<sensor>[_<component>]`` (N,) of each slot of :func:`adapted_slots`."""
    return {f"adapted_sigma_ratio_{loop.AD_COMPONENTS[j].replace('.', '_')}": ratio[:, j].copy()
            for j in adapted_slots(lp, pose_level)}


def detect_components() -> list[str]:
    """Names of the detector's statistics, the second axis of
    ``Result.extras["detect"]["cusum"]``: ``encoders[0]`` … ``ranges[15]``, a sensor's
    component by index."""
    return [f"{SENSOR_KINDS[kind]}[{a}]" for kind in range(loop.LANDMARKS)
            for a in range(loop.DET_AT[kind + 1] - loop.DET_AT[kind])]


def _metrics(ac: loop.Accumulators, st: loop.LoopState, s: Scenario, est: bool,
             dx: loop.Detector | None = None) -> dict[str, NDArray[Any]]:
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
                "gate_recoveries": ac.recoveries.copy(),
                "filter_updates": ac.updates.copy(),
            })
        if dx is not None:
            ev = dx.ev
            first = ev[:, loop.DX_FIRST]
            out.update({
                "fault_detection_time_s": np.where(first > 0, first * s.dt, np.nan),
                "fault_class": ev[:, loop.DX_CLASS].copy(),
                "fault_sensor": ev[:, loop.DX_SENSOR].copy(),
                "fault_alarms": ev[:, loop.DX_ALARMS].copy(),
                "fault_switches": ev[:, loop.DX_SWITCHES].copy(),
            })
        nees = out["nees_mean"]
        gated = ac.rejected / np.maximum(ac.updates, 1)
        out["estimator_inconsistent"] = ((nees > NEES_BOUND_PER_DOF * 3)
                                         | (gated > GATED_BOUND)).astype(np.int64)
    return out
