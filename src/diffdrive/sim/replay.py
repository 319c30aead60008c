"""Replay: the loop's own estimation stages on recorded readings.

:func:`replay` runs the velocity KF and the pose filter of :mod:`diffdrive.sim.loop` (the
stages ``_velocity_filter`` and ``_pose_filter``, compiled, with their gates, repairs and
angle handling) over a log's inputs and readings instead of simulated ones, for N members that
differ only in their numbers (a plan's per-member values: the candidate noise settings of a
fit). A run and the replay of its recorded log therefore give the same estimates, bit for bit.
Every used reading adds its share of the innovation log-likelihood; with ``keep`` the
estimates, covariances, innovations and what the smoothers need are stored per row.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numba
import numpy as np
from numpy.typing import NDArray

from diffdrive.sensors.kernels import LANDMARKS, RANGES, SENSOR_KINDS
from diffdrive.sim import loop
from diffdrive.sim.engine import on_threads
from diffdrive.sim.plan import Plan

Array = NDArray[np.float64]

# rows of a log per compiled call (the readings of a chunk are laid out for the loop)
REPLAY_CHUNK = 4096
# members at least this many spread over numba.get_num_threads() threads
PARALLEL_MIN_MEMBERS = 8


@dataclass
class ReplayRun:
    """What :func:`replay` produced over T + 1 rows for N members (R = N with ``keep``).

    loglik (N,): the innovation log-likelihood of the used readings (−inf where the filter
    broke down); alive (N,); x (R, T+1, 3), P (R, T+1, 3, 3) the pose posteriors (row 0 the
    start); V (R, T+1, 2), PV (R, T+1, 2, 2) the velocity KF's; u (R, T+1, 2), Q (R, T+1, 3, 3)
    the pose filter's input and additive process noise of the predict that led to each row;
    nis[kind] (R, T+1) NaN where not updated, y[kind], sd[kind] (R, T+1, m) the innovations and
    √diag S by component (a landmark slot s at components 2s, 2s + 1); rejected, updates (N,)
    the gate's counts; unknown (N,) landmark readings of ids not in the map, skipped;
    recoveries (N,) the gate lock-outs' covariance inflations (estimation.recovery_after);
    sigma_ratio (N, AD_SLOTS) with estimation.adaptive the learnt σ over the prior σ of each
    sensor component at the end (loop.AD_COMPONENTS), else None.
    """

    loglik: Array
    alive: NDArray[np.bool_]
    x: Array
    P: Array
    V: Array
    PV: Array
    u: Array
    Q: Array
    nis: dict[str, Array] = field(default_factory=dict)
    y: dict[str, Array] = field(default_factory=dict)
    sd: dict[str, Array] = field(default_factory=dict)
    rejected: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    updates: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    unknown: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    recoveries: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    sigma_ratio: Array | None = None


def readings_block(plan: Plan, readings: dict[str, Array], a: int,
                   b: int) -> tuple[Array, NDArray[np.int64]]:
    """Rows a … b − 1 of ``readings`` (kind → (T+1, m), NaN where nothing was read) as the
    loop lays out a step's readings: Z (b − a, N_SENSORS, READING_WIDTH), code
    (b − a, N_SENSORS) READING or NOT_DUE. A range beam that is NaN, or at max_range (or at its
    float32 value, as a bag stores it), is saturated: the filter drops it, as it drops the
    loop's own. The landmarks' (T+1, 3 S) slots (id, range, bearing) with a NaN are empty; a
    row's others are packed, in slot order, after their count."""
    n = b - a
    # only a READING slot is read: the rest may hold anything (no zero fill of the whole block)
    Z = np.empty((n, loop.N_SENSORS, loop.READING_WIDTH))
    code = np.zeros((n, loop.N_SENSORS), dtype=np.int64)
    rp = plan.lp.rng
    for j, kind in enumerate(SENSOR_KINDS):
        z = readings.get(kind)
        if z is None:
            continue
        rows = np.asarray(z[a:b], dtype=np.float64)
        m = rows.shape[1]
        if j == LANDMARKS:
            slots = rows.reshape(n, m // 3, 3)
            full: NDArray[np.bool_] = np.asarray(np.isfinite(slots).all(axis=2))
            count = full.sum(axis=1)
            Z[:, j, 0] = count
            if (full[:, 1:] <= full[:, :-1]).all():  # the full slots lead, as logs write them
                Z[:, j, 1:1 + m] = rows
            else:  # pack the full slots first, in order
                order = np.argsort(~full, axis=1, kind="stable")
                Z[:, j, 1:1 + m] = np.take_along_axis(slots, order[:, :, None],
                                                      axis=1).reshape(n, m)
            code[count > 0, j] = loop.READING
            continue
        if j == RANGES:
            top = min(rp.max_range, float(np.float32(rp.max_range)))
            sat = ~np.isfinite(rows) | (rows >= top)
            ok = np.asarray(~sat.all(axis=1), dtype=bool)
            rows = np.where(sat, rp.max_range, rows)
        else:
            ok = np.asarray(np.isfinite(rows).all(axis=1), dtype=bool)
        Z[:, j, :m] = rows
        code[ok, j] = loop.READING
    return Z, code


def replay(plan: Plan, inputs: Array, readings: dict[str, Array], *, keep: bool = True,
           dt: Array | None = None) -> ReplayRun:
    """The loop's filters over a log: ``inputs`` (T, 2) held from row k to k + 1 (the wheel
    rates in kinematic mode, the torques (τ_R, τ_L) in dynamic mode, (v, ω) with
    robot.inputs = "velocity"), ``readings`` kind → (T+1, m). Row k to k + 1 spans ``dt[k]``
    seconds (T,), by default the model's dt throughout; an interval equal to the model's dt
    runs the plan's own numbers, any other those rebuilt for it (``loop.at_dt``). Members start
    at the plan's nominal pose with its P0. ``plan`` must be made with ``replay=True``."""
    if not plan.lp.replay:
        raise ValueError("replay needs a plan made with replay=True")
    N, T = plan.n, int(inputs.shape[0])
    DT = (np.full(T, plan.lp.dt) if dt is None
          else np.ascontiguousarray(dt, dtype=np.float64).reshape(T))
    R = N if keep else 0
    lp, cs, MP = plan.lp, plan.cs, plan.MP
    st = plan.state(plan.pose, plan.pose)  # a log starts at the nominal pose
    ac = loop.new_accumulators(N)
    pfs = plan.particles(st)
    ad = plan.adaptive_noise()
    Rk = max(R, 1)
    rows = T + 1 if keep else 1
    x = np.full((Rk, rows, 3), np.nan)
    P = np.full((Rk, rows, 3, 3), np.nan)
    V = np.full((Rk, rows, 2), np.nan)
    PV = np.full((Rk, rows, 2, 2), np.nan)
    u = np.zeros((Rk, rows, 2))
    Q = np.zeros((Rk, rows, 3, 3))
    kinds = [k for k in SENSOR_KINDS if k in readings]
    # what the book keeps per reading: its components (a landmark slot's range and bearing)
    width = {k: int(readings[k].shape[1]) * (2 if k == "landmarks" else 3) // 3
             for k in kinds}
    nis = {k: np.full((Rk, rows), np.nan) for k in kinds} if keep else {}
    ys = {k: np.full((Rk, rows, width[k]), np.nan) for k in kinds} if keep else {}
    sds = {k: np.full((Rk, rows, width[k]), np.nan) for k in kinds} if keep else {}
    if keep:
        x[:, 0], P[:, 0], V[:, 0], PV[:, 0] = st.xh, st.P, st.Vh, st.PV
    U = np.ascontiguousarray(inputs, dtype=np.float64)
    parallel = N >= (2 if pfs.pp.on else PARALLEL_MIN_MEMBERS)
    threads = min(numba.get_num_threads(), N) if parallel else 1
    bounds = np.linspace(0, N, threads + 1).astype(np.int64)
    pool = ThreadPoolExecutor(threads) if threads > 1 else None
    try:
        for k0 in range(0, T, REPLAY_CHUNK):
            k1 = min(k0 + REPLAY_CHUNK, T)
            Zr, Cr = readings_block(plan, readings, k0, k1 + 1)
            out = loop.new_replay(R, k1 - k0 + 1)
            bk = loop.new_book(R, k1 - k0 + 1, loop.SCRATCH_DIM)
            args = (k0, k1, lp, MP, plan.rp, plan.RP, cs, st, ac, U[k0:k1], DT[k0:k1], Zr, Cr,
                    keep, out, bk, pfs, ad if ad.on else None)
            on_threads(pool, bounds, loop.replay_chunk, *args)
            if keep:
                sl = slice(k0 + 1, k1 + 1)
                x[:, sl], P[:, sl], V[:, sl], PV[:, sl] = out.x[:, 1:], out.P[:, 1:], \
                    out.V[:, 1:], out.PV[:, 1:]
                u[:, sl], Q[:, sl] = out.u[:, 1:], out.Q[:, 1:]
                for k in kinds:
                    j = SENSOR_KINDS.index(k)
                    nis[k][:, sl] = bk.nis[:, 1:, j]
                    ys[k][:, sl] = bk.y[:, 1:, j, :width[k]]
                    sds[k][:, sl] = bk.sd[:, 1:, j, :width[k]]
    finally:
        if pool is not None:
            pool.shutdown()
    loglik = np.where(st.alive, ac.loglik, -np.inf)
    return ReplayRun(loglik, st.alive.copy(), x, P, V, PV, u, Q, nis, ys, sds,
                     ac.rejected.copy(), ac.updates.copy(), ac.unknown.copy(),
                     ac.recoveries.copy(), np.sqrt(ad.s) if ad.on else None)
