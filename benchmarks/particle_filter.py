"""The batched particle filter against a FilterPy-style Python particle filter, same run.

    python -m benchmarks.particle_filter            # N = 50 filters × M = 2000, 100 steps
    python -m benchmarks.particle_filter --quick    # N = 4 × M = 500, 20 steps
    python -m benchmarks.particle_filter --json out.json --filters 10 --particles 1000

Both filter the problem set's trial 5 (``pset-trial-5``: the wheel-rate motion with motor
noise and slip, the heading and two range finders) on the same truths and readings, with
bootstrap SIR and systematic resampling at ESS < M/2:

* **ours**: :class:`diffdrive.estimation.particle.PoseParticleFilter`, all N filters in one
  (N, M, 3) array, its per-filter kernels compiled;
* **loop stage**: the same filter as the loop's compiled stage (``estimation.pose_filter =
  "pf"`` with ``proposal = 0``, ``tempering = 0``), run by ``simulate`` (the truth's own
  simulation included, a small share);
* **FilterPy-style**: what the FilterPy book's particle filter does, one filter after another
  in a Python loop, numpy over the particles, ``filterpy.monte_carlo.systematic_resample``,
  and the project's own sensor classes for h (so both evaluate the same ray casts).

Reported: µs per particle-step (one particle through one predict and the step's updates),
the median of the repeats, and the ratio. No tempering in either, so they do the same work.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np


def _setup(filters: int, steps: int) -> dict[str, Any]:
    from diffdrive.scenario import load_scenario
    from diffdrive.sim.engine import simulate
    from diffdrive.sim.noise import derive_seeds
    from diffdrive.studies import pset_bound as pb

    s = load_scenario("pset-trial-5", [f"duration={steps * 0.1}"])
    seeds = derive_seeds(s.seed, filters)
    res = simulate(s, seeds=seeds, keep=filters)
    tr = res.trajectories
    truth = np.stack([tr["x"], tr["y"], tr["theta"]], axis=-1)
    z = pb.readings(s, seeds, truth)
    x0, P0 = pb.initial_estimate(s, z["e0"])
    return {"s": s, "seeds": seeds, "truth": truth, "z": z, "x0": x0, "P0": P0,
            "u": pb.commanded_rates(s), "models": {"heading": pb.heading_model(s),
                                                    "ranges": pb.range_model(s)}}


def _final_error(d: dict[str, Any], x: Any) -> float:
    """Mean over the filters of the final estimate's distance to the truth [m]."""
    return float(np.mean(np.hypot(*(np.asarray(x)[:, :2] - d["truth"][-1, :, :2]).T)))


def run_ours(d: dict[str, Any], M: int) -> tuple[float, float]:
    from diffdrive.estimation.particle import PoseParticleFilter
    from diffdrive.sim.build import loop_params, robot_params

    s = d["s"]
    p = robot_params(s)
    e = loop_params(s, p, False, 1, 0)[0].est
    Qu = np.diag([e.qw0, e.qw1, e.qw2, e.qw3])
    N = len(d["seeds"])
    ok = np.ones(N, bool)
    t0 = time.perf_counter()
    pf = PoseParticleFilter(M, d["seeds"], True, p.l, p.r)
    pf.reset(d["x0"], np.broadcast_to(d["P0"], (N, 3, 3)))
    for k in range(s.steps):
        pf.predict(k, np.broadcast_to(d["u"][k], (N, 2)), Qu, s.dt)
        for name in ("heading", "ranges"):
            pf.update(k + 1, d["z"][name][k + 1], ok, d["models"][name])
        x = pf.x  # the estimate, as the loop reads it every step
    return time.perf_counter() - t0, _final_error(d, x)


def run_loop_stage(d: dict[str, Any], M: int) -> float:
    from diffdrive.sim.engine import simulate
    from diffdrive.sim.plan import with_values

    s = with_values(d["s"], {"estimation.pose_filter": "pf", "estimation.particles": M,
                             "estimation.params": {"proposal": 0.0, "tempering": 0.0}})
    t0 = time.perf_counter()
    simulate(s, d["seeds"], keep=0)
    return time.perf_counter() - t0


def run_filterpy_style(d: dict[str, Any], M: int) -> tuple[float, float]:
    from filterpy.monte_carlo import systematic_resample

    from diffdrive.angles import wrap_angle
    from diffdrive.models.kinematics import arc_step, wheels_to_body
    from diffdrive.sim.build import loop_params, robot_params

    s = d["s"]
    p = robot_params(s)
    e = loop_params(s, p, False, 1, 0)[0].est
    sd = np.sqrt([e.qw0, e.qw1, e.qw2, e.qw3])
    N = len(d["seeds"])
    models = d["models"]
    t0 = time.perf_counter()
    xs = np.empty((N, 3))
    for i in range(N):  # one filter at a time, as a FilterPy user writes it
        rng = np.random.default_rng(d["seeds"][i])
        X = rng.multivariate_normal(d["x0"][i], d["P0"], M)
        w = np.full(M, 1.0 / M)
        for k in range(s.steps):
            n = rng.standard_normal((M, 4)) * sd
            rates = (d["u"][k] + n[:, :2]) * (1.0 + n[:, 2:])
            V = wheels_to_body(rates, p)
            X = arc_step(X, V[:, 0], V[:, 1], s.dt)
            X[:, 2] = wrap_angle(X[:, 2])
            for name in ("heading", "ranges"):
                m = models[name]
                zk = d["z"][name][k + 1][i]
                Z = m.h(X)
                y = zk - Z
                if m.angular.any():
                    y[:, m.angular] = wrap_angle(y[:, m.angular])
                sig = m.sigma(Z)
                use = zk < m.max_range
                w = w * np.exp(np.sum(np.where(use, -0.5 * (y / sig) ** 2, 0.0), axis=1))
                w += 1.0e-300  # FilterPy's book: avoid round-off to zero
                w /= w.sum()
                if 1.0 / np.sum(w**2) < M / 2:
                    idx = systematic_resample(w)
                    X = X[idx]
                    w = np.full(M, 1.0 / M)
            xs[i] = np.average(X, weights=w, axis=0)
    return time.perf_counter() - t0, _final_error(d, xs)


def measure(filters: int, particles: int, steps: int, repeats: int) -> dict[str, Any]:
    d = _setup(filters, steps)
    run_ours(d, min(particles, 50))  # compile / load the kernels, untimed
    ours_r = [run_ours(d, particles) for _ in range(repeats)]
    run_loop_stage(d, min(particles, 50))  # compile / load the loop, untimed
    stage = [run_loop_stage(d, particles) for _ in range(repeats)]
    base_r = [run_filterpy_style(d, particles) for _ in range(max(1, repeats - 1))]
    ours, base = [r[0] for r in ours_r], [r[0] for r in base_r]
    ps = filters * particles * steps
    us_ours = 1e6 * statistics.median(ours) / ps
    us_base = 1e6 * statistics.median(base) / ps
    us_stage = 1e6 * statistics.median(stage) / ps
    return {"filters": filters, "particles": particles, "steps": steps,
            "us_per_particle_step": {"ours": us_ours, "loop_stage": us_stage,
                                     "filterpy_style": us_base},
            "speedup": us_base / us_ours,
            "seconds": {"ours": ours, "loop_stage": stage, "filterpy_style": base},
            # both solve the same problem: their final position errors [m], mean over filters
            "final_position_error_m": {"ours": ours_r[-1][1], "filterpy_style": base_r[-1][1]},
            "command": " ".join(["python -m benchmarks.particle_filter", *sys.argv[1:]])}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--filters", type=int)
    ap.add_argument("--particles", type=int)
    ap.add_argument("--steps", type=int)
    ap.add_argument("--repeats", type=int)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    q = a.quick
    r = measure(a.filters or (4 if q else 50), a.particles or (500 if q else 2000),
                a.steps or (20 if q else 100), a.repeats or (2 if q else 3))
    u = r["us_per_particle_step"]
    print(f"particle filter, {r['filters']} filters × {r['particles']} particles × "
          f"{r['steps']} steps (pset-trial-5)")
    print(f"  ours (batched, compiled)      {u['ours']:8.3f} µs / particle-step")
    print(f"  the loop's compiled stage     {u['loop_stage']:8.3f} µs / particle-step")
    print(f"  FilterPy-style Python loop    {u['filterpy_style']:8.3f} µs / particle-step")
    print(f"  ratio                         {r['speedup']:8.2f} x")
    if a.json is not None:
        a.json.write_text(json.dumps(r, indent=2))
    return 0 if math.isfinite(r["speedup"]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
