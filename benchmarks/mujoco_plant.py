"""Benchmark of the MuJoCo plant, with the model plant as the baseline in the same run.

``python -m benchmarks.mujoco_plant [--steps 100] [--sizes 1,256,1000] [--json PATH]``

Rows, µs per robot and control step (dt = 0.01 s; the presets' physics step, 5 steps of 2 ms on
xu2020), for each N and for one thread and all threads:

1. ``plant``: ``MujocoPlant.step`` alone (xu2020, constant torques), the rollout and the
   state read-back;
2. ``loop-mujoco``: ``paper-straight`` with ``robot.plant = "mujoco"``, the whole closed loop
   (Python path: the stage kernels, the plant through the component protocol);
3. ``loop-model``: the same scenario on the model plant (compiled loop), the baseline.

Times are medians of 3 repeats after a warm-up on a shared machine, wall clock and CPU time
(all threads; on a loaded machine the steadier of the two).

``python -m benchmarks.mujoco_plant --variants [NAMES] [--n 1000] [--threads 2]`` instead
times the closed loop (``paper-straight``, N members) of each variant once, as the runs of
2 s less those of 1 s over N × 100 steps (so without the start-up), wall clock and CPU time
of all threads; run it a few times, alternating with another tree, on a shared machine.
Variants: ``shipped``; ``model`` (the model plant's compiled loop, the baseline);
``timestep-1ms`` (1 ms physics steps, the contacts as shipped); ``before-contacts`` (1 ms and
solimp d0 = 0.99, the settings before the 2 ms step); ``clock-on`` (MuJoCo's profiler clock
left on during the rollouts); ``wheels-touch`` (the wheels' spheres colliding with each
other as well as with the ground). A variant a tree does not have is skipped.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numba
import numpy as np

from diffdrive.models.params import get_preset
from diffdrive.plants import mjcf
from diffdrive.plants import mujoco as pm
from diffdrive.plants.mjcf import MujocoOptions
from diffdrive.plants.mujoco import MujocoPlant
from diffdrive.scenario.loader import load_scenario
from diffdrive.sim.engine import simulate


def _median(f: Any, repeats: int = 3) -> tuple[float, float]:
    """Medians of the wall-clock and the CPU time (all threads) of f()."""
    f()  # warm-up (thread pools, numba caches)
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        f()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return statistics.median(wall), statistics.median(cpu)


def plant_row(n: int, threads: int, steps: int) -> tuple[float, float]:
    plant = MujocoPlant(get_preset("xu2020"), mjcf.PRESETS["xu2020"], 0.01, n, threads=threads)
    cmd = np.zeros((n, 4))
    cmd[:, 2], cmd[:, 3] = 1.0, 0.5
    eps = np.zeros((n, 15))
    faults = np.array([0.0, 0.0, 1.0, 1.0])

    def run() -> None:
        plant.reset(np.zeros((n, 3)), np.zeros((n, 2)))
        for k in range(steps):
            plant.step(k, cmd, faults, eps)

    t, c = _median(run)
    plant.close()
    return 1e6 * t / (n * steps), 1e6 * c / (n * steps)


def loop_row(plant: str, n: int, threads: int, steps: int) -> tuple[float, float]:
    over = [f"duration={steps * 0.01}", f"robot.plant={plant}"]
    if plant == "mujoco":
        over.append(f"robot.mujoco.threads={threads}")
    s = load_scenario("paper-straight", over)
    numba.set_num_threads(threads)
    t, c = _median(lambda: simulate(s, seeds=list(range(n)), keep=1))
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    return 1e6 * t / (n * steps), 1e6 * c / (n * steps)


# ----------------------------------------------------------------------------- variants
@contextmanager
def _nothing() -> Iterator[None]:
    yield


@contextmanager
def _clock_on() -> Iterator[None]:
    hooks = pm.HOOKS
    find = hooks._find
    hooks._find = lambda mj: None  # type: ignore[method-assign]
    try:
        yield
    finally:
        hooks._find = find  # type: ignore[method-assign]


@contextmanager
def _wheels_touch() -> Iterator[None]:
    build = mjcf.build_mjcf

    def touching(*a: Any, **k: Any) -> str:
        return build(*a, **k).replace(' contype="0" conaffinity="1"', "")

    pm.build_mjcf = touching  # type: ignore[assignment]
    try:
        yield
    finally:
        pm.build_mjcf = build


BEFORE_SOLIMP = "robot.mujoco.solimp=[0.99, 0.999, 0.001, 0.5, 2.0]"
# name -> (plant, overrides, patch, whether this tree has it)
VARIANTS: dict[str, tuple[str, list[str], Callable[[], Any], bool]] = {
    "shipped": ("mujoco", [], _nothing, True),
    "model": ("model", [], _nothing, True),
    "timestep-1ms": ("mujoco", ["robot.mujoco.timestep=0.001"], _nothing, True),
    "before-contacts": ("mujoco", ["robot.mujoco.timestep=0.001", BEFORE_SOLIMP], _nothing,
                        True),
    "clock-on": ("mujoco", [], _clock_on, hasattr(pm, "HOOKS")),
    "wheels-touch": ("mujoco", [], _wheels_touch, 'conaffinity="1"' in mjcf.build_mjcf(
        get_preset("xu2020"), MujocoOptions())),
}


def variant_row(name: str, n: int, threads: int) -> tuple[float, float]:
    """(wall, CPU) µs per robot and control step of the closed loop, runs of 2 s less 1 s."""
    plant, over, patch, _ = VARIANTS[name]
    numba.set_num_threads(threads)
    times = {}
    with patch():
        for seconds in (0.1, 1.0, 2.0):  # 0.1: the warm-up
            extra = [f"robot.mujoco.threads={threads}"] if plant == "mujoco" else []
            s = load_scenario("paper-straight", [f"duration={seconds}", f"robot.plant={plant}",
                                                 *extra, *over])
            t, c = time.perf_counter(), time.process_time()
            simulate(s, seeds=list(range(n)), keep=1)
            times[seconds] = (time.perf_counter() - t, time.process_time() - c)
    numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
    per = n * 100
    return tuple(1e6 * (times[2.0][j] - times[1.0][j]) / per for j in (0, 1))  # type: ignore[return-value]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--sizes", default="1,256,1000")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--variants", nargs="?", const=",".join(VARIANTS), default=None)
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    if a.variants is not None:
        print(f"{'variant':<16} {'N':>5} {'threads':>7} {'wall µs':>8} {'CPU µs':>8}")
        for name in a.variants.split(","):
            if not VARIANTS[name][3]:
                print(f"{name:<16} (not in this tree)")
                continue
            wall, cpu = variant_row(name, a.n, a.threads)
            print(f"{name:<16} {a.n:>5} {a.threads:>7} {wall:>8.2f} {cpu:>8.2f}", flush=True)
        return
    sizes = [int(x) for x in a.sizes.split(",")]
    cores = os.cpu_count() or 1
    rows = []
    print(f"{'row':<12} {'N':>5} {'threads':>7} {'µs/robot-step':>14} {'CPU µs':>8}")
    for n in sizes:
        for th in sorted({1, cores}):
            for kind in ("plant", "loop-mujoco", "loop-model"):
                if kind == "plant":
                    us, cpu = plant_row(n, th, a.steps)
                else:
                    us, cpu = loop_row(kind.split("-")[1], n, th, a.steps)
                rows.append({"row": kind, "N": n, "threads": th, "us_per_robot_step": us,
                             "cpu_us_per_robot_step": cpu, "steps": a.steps})
                print(f"{kind:<12} {n:>5} {th:>7} {us:>14.2f} {cpu:>8.2f}", flush=True)
    if a.json is not None:
        a.json.write_text(json.dumps({"cores": cores, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
