"""Benchmark of the MuJoCo plant, with the model plant as the baseline in the same run.

``python -m benchmarks.mujoco_plant [--steps 100] [--sizes 1,256,1000] [--json PATH]``

Rows, µs per robot and control step (dt = 0.01 s, 10 physics steps of 1 ms each), for each N
and for one thread and all threads:

1. ``plant``: ``MujocoPlant.step`` alone (xu2020, constant torques), the rollout and the
   state read-back;
2. ``loop-mujoco``: ``paper-straight`` with ``robot.plant = "mujoco"``, the whole closed loop
   (Python path: the stage kernels, the plant through the component protocol);
3. ``loop-model``: the same scenario on the model plant (compiled loop), the baseline.

Times are medians of 3 repeats after a warm-up on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path
from typing import Any

import numba
import numpy as np

from diffdrive.models.params import get_preset
from diffdrive.plants.mjcf import MujocoOptions
from diffdrive.plants.mujoco import MujocoPlant
from diffdrive.scenario.loader import load_scenario
from diffdrive.sim.engine import simulate


def _median(f: Any, repeats: int = 3) -> float:
    f()  # warm-up (thread pools, numba caches)
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        f()
        out.append(time.perf_counter() - t)
    return statistics.median(out)


def plant_row(n: int, threads: int, steps: int) -> float:
    plant = MujocoPlant(get_preset("xu2020"), MujocoOptions(), 0.01, n, threads=threads)
    cmd = np.zeros((n, 4))
    cmd[:, 2], cmd[:, 3] = 1.0, 0.5
    eps = np.zeros((n, 15))
    faults = np.array([0.0, 0.0, 1.0, 1.0])

    def run() -> None:
        plant.reset(np.zeros((n, 3)), np.zeros((n, 2)))
        for k in range(steps):
            plant.step(k, cmd, faults, eps)

    t = _median(run)
    plant.close()
    return 1e6 * t / (n * steps)


def loop_row(plant: str, n: int, threads: int, steps: int) -> float:
    over = [f"duration={steps * 0.01}", f"robot.plant={plant}"]
    if plant == "mujoco":
        over.append(f"robot.mujoco.threads={threads}")
    s = load_scenario("paper-straight", over)
    numba.set_num_threads(threads)
    t = _median(lambda: simulate(s, seeds=list(range(n)), keep=1))
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    return 1e6 * t / (n * steps)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--sizes", default="1,256,1000")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    sizes = [int(x) for x in a.sizes.split(",")]
    cores = os.cpu_count() or 1
    rows = []
    print(f"{'row':<12} {'N':>5} {'threads':>7} {'µs/robot-step':>14}")
    for n in sizes:
        for th in sorted({1, cores}):
            for kind in ("plant", "loop-mujoco", "loop-model"):
                if kind == "plant":
                    us = plant_row(n, th, a.steps)
                else:
                    us = loop_row(kind.split("-")[1], n, th, a.steps)
                rows.append({"row": kind, "N": n, "threads": th, "us_per_robot_step": us,
                             "steps": a.steps})
                print(f"{kind:<12} {n:>5} {th:>7} {us:>14.2f}", flush=True)
    if a.json is not None:
        a.json.write_text(json.dumps({"cores": cores, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
