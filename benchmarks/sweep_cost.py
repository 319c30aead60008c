"""A sweep costs what a Monte Carlo of the same runs costs: 16 × 16 grid points × 10 seeds of
paper-straight-ukf against a 2560-run ``montecarlo`` of the same scenario, in one process, warm.

    python benchmarks/sweep_cost.py [--side 16] [--runs 10] [--repeats 3]

Grid points that differ in numbers only run as the members of batches of up to a chunk's runs
(docs/architecture.md, "One plan per run"), so both sides are the same work; the ratio is
the sweep's overhead (building 256 scenarios and plans, splitting the runs back by point).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import diffdrive as dd
from diffdrive.studies.montecarlo import run_montecarlo
from diffdrive.studies.sweep import parse_grid, run_sweep

SCENARIO = "paper-straight-ukf"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--side", type=int, default=16)
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    axes = [parse_grid(f"controller.C2=1:8:{a.side}"), parse_grid(f"controller.C3=1:8:{a.side}")]
    n = a.side * a.side * a.runs
    scn = dd.load(SCENARIO)
    run_sweep(SCENARIO, axes[:1], [], 2)  # compiled and loaded: the timings below are warm
    run_montecarlo(scn, 64)
    sweep_s, mc_s = [], []
    for _ in range(a.repeats):
        t0 = time.perf_counter()
        run_sweep(SCENARIO, axes, [], a.runs)
        sweep_s.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        run_montecarlo(scn, n, keep=0)
        mc_s.append(time.perf_counter() - t0)
    s, m = statistics.median(sweep_s), statistics.median(mc_s)
    print(json.dumps({"scenario": SCENARIO, "points": a.side ** 2, "runs_per_point": a.runs,
                      "sweep_s": round(s, 3), "montecarlo_s": round(m, 3),
                      "ratio": round(s / m, 3)}, indent=2))


if __name__ == "__main__":
    main()
