"""The vector env against a Python loop over single envs, env-steps per second.

``python -m benchmarks.gym_env [--envs 10000] [--steps 100] [--repeats 3] [--single-steps 3]
[--scenario paper-straight] [--json PATH] [--profile]``

Both sides run the same scenario (default ``paper-straight``: no estimation), the same
velocity actions (a fixed (N, 2) array: no policy cost on either side) and the same seeds
(env i has ``derive_seeds(0, N)[i]``), in this one process, one thread:

1. **vector**: ``DiffDriveVectorEnv(N)``, ``repeats`` × ``steps`` env-steps after 3 untimed
   ones, each timed, interleaved call by call with those of item 4; the median per call;
2. **single loop**: N ``DiffDriveTrackingEnv(record=False)``, a Python ``for`` over them per
   env-step, ``single-steps`` env-steps after one untimed one;
3. the check that both computed the same thing: the vector env's observations after the
   single loop's number of steps equal the single envs' (1e-12), printed;
4. the floor: ``Batch.python_step`` alone with the same commands (what the env adds on top);
5. for scale, the compiled loop (``simulate``, ``keep=0``, the whole scenario, setup
   included) on the same N: the same stages without a Python call per step.

``--profile`` adds a cProfile of the vector env's steps (where the time of one env-step goes).
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import platform
import pstats
import statistics
import time
from pathlib import Path
from typing import Any

import numba
import numpy as np

from diffdrive.envs import DiffDriveTrackingEnv, DiffDriveVectorEnv
from diffdrive.sim.engine import simulate
from diffdrive.sim.noise import derive_seeds

ACTION = (0.8, 0.1)  # v_r [m/s], ω_r [rad/s] for every env and step
TARGET = 1e6  # env-steps/s the issue asks of the vector env at N = 10 000


def _actions(n: int) -> np.ndarray:
    return np.tile(np.asarray(ACTION, dtype=np.float64), (n, 1))


class _Floor:
    """``Batch.python_step`` alone with the same commands: the floor under the vector env."""

    def __init__(self, n: int, scenario: str) -> None:
        from diffdrive.scenario import load_scenario
        from diffdrive.sim.engine import Batch

        self.b = Batch(load_scenario(scenario, []), derive_seeds(0, n), keep=0)
        self.a = _actions(n)
        self.size, self.k0, self.kk = self.b.load_chunk(0), 0, 0

    def step(self) -> None:
        self.b.python_step(self.kk, self.a)
        self.kk += 1
        if self.kk == self.size:  # the next chunk's noise and reference, as the env does
            self.b.close_chunk()
            self.k0 += self.size
            self.size, self.kk = self.b.load_chunk(self.k0), 0


def _timed(fn: Any) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def vector_rate(n: int, steps: int, repeats: int, scenario: str,
                profile: bool) -> tuple[dict[str, Any], dict[str, Any]]:
    """The vector env and the python_step floor, one call of each in turn (the machine is
    shared: interleaving keeps both under the same load); the median time per call over
    ``repeats`` × ``steps`` calls (robust to another process's bursts), and the mean."""
    env = DiffDriveVectorEnv(n, scenario)
    t0 = time.perf_counter()
    env.reset(seed=0)
    reset_s = time.perf_counter() - t0
    floor = _Floor(n, scenario)
    a = _actions(n)
    for _ in range(3):
        env.step(a)
        floor.step()
    tv, tf = [], []
    for _ in range(repeats * steps):
        tv.append(_timed(lambda: env.step(a)))
        tf.append(_timed(floor.step))
    wv, wf = statistics.median(tv), statistics.median(tf)
    vec: dict[str, Any] = {"envs": n, "calls": len(tv), "median_s": wv,
                           "mean_s": statistics.fmean(tv), "env_steps_per_s": n / wv,
                           "us_per_env_step_call": 1e6 * wv, "reset_s": reset_s}
    flo = {"envs": n, "calls": len(tf), "median_s": wf, "mean_s": statistics.fmean(tf),
           "env_steps_per_s": n / wf, "us_per_python_step": 1e6 * wf}
    if profile:  # separate steps: the profiler's own cost stays out of the timing
        prof = cProfile.Profile()
        prof.enable()
        for _ in range(steps):
            env.step(a)
        prof.disable()
        buf = io.StringIO()
        pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(14)
        vec["profile"] = buf.getvalue()
    return vec, flo


def single_rate(n: int, steps: int, scenario: str) -> tuple[dict[str, Any], np.ndarray]:
    seeds = derive_seeds(0, n)
    t0 = time.perf_counter()
    envs = [DiffDriveTrackingEnv(scenario, record=False) for _ in range(n)]
    for env, s in zip(envs, seeds, strict=True):
        env.reset(seed=s)
    reset_s = time.perf_counter() - t0
    a = np.asarray(ACTION, dtype=np.float64)
    obs = np.zeros((n, 13))
    for env in envs:
        env.step(a)
    t0 = time.perf_counter()
    for _ in range(steps):
        for i, env in enumerate(envs):
            obs[i] = env.step(a)[0]
    wall = time.perf_counter() - t0
    return ({"envs": n, "steps": steps, "seconds": wall, "env_steps_per_s": n * steps / wall,
             "us_per_single_step": 1e6 * wall / (n * steps), "reset_s": reset_s}, obs)


def check_same(n: int, steps: int, scenario: str, single_obs: np.ndarray) -> float:
    """The largest difference between the vector env's observations after 1 + steps
    env-steps and the single envs' (the same seeds and actions)."""
    env = DiffDriveVectorEnv(n, scenario)
    env.reset(seed=0)
    a = _actions(n)
    for _ in range(1 + steps):
        obs = env.step(a)[0]
    return float(np.max(np.abs(obs - single_obs)))


def compiled_rate(n: int, scenario: str) -> dict[str, Any]:
    from diffdrive.scenario import load_scenario

    scn = load_scenario(scenario, [])
    seeds = derive_seeds(0, n)
    simulate(scn, seeds=seeds[:64], keep=0)  # warm
    t0 = time.perf_counter()
    simulate(scn, seeds=seeds, keep=0)
    wall = time.perf_counter() - t0
    return {"envs": n, "steps": scn.steps, "seconds": wall,
            "robot_steps_per_s": n * (scn.steps + 1) / wall}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.gym_env", description=__doc__)
    ap.add_argument("--envs", type=int, default=10000)
    ap.add_argument("--steps", type=int, default=100, help="timed env-steps, vector env")
    ap.add_argument("--repeats", type=int, default=3, help="calls = repeats × steps")
    ap.add_argument("--single-steps", type=int, default=3, help="timed env-steps, single loop")
    ap.add_argument("--scenario", default="paper-straight")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--profile", action="store_true")
    a = ap.parse_args(argv)
    from diffdrive.scenario import load_scenario

    T = load_scenario(a.scenario, []).steps
    if a.repeats * a.steps + 3 > T:  # the floor's Batch runs one episode, without resets
        raise SystemExit(f"--repeats × --steps: {a.repeats * a.steps} + 3 warm-up steps; "
                         f"expected at most the scenario's {T} steps")
    numba.set_num_threads(1)  # python_step runs its stages on one thread; so does the rest
    n = a.envs
    vec, floor = vector_rate(n, a.steps, a.repeats, a.scenario, a.profile)
    single, obs = single_rate(n, a.single_steps, a.scenario)
    diff = check_same(n, a.single_steps, a.scenario, obs)
    comp = compiled_rate(n, a.scenario)
    ratio = vec["env_steps_per_s"] / single["env_steps_per_s"]
    print(f"machine: {platform.processor() or platform.machine()}, numba threads 1, "
          f"scenario {a.scenario}, velocity actions {ACTION}")
    print(f"vector env   N = {n}: {vec['env_steps_per_s']:.3g} env-steps/s "
          f"({vec['us_per_env_step_call']:.0f} µs per step() of {n} envs; reset "
          f"{vec['reset_s']:.2f} s)")
    print(f"single loop  N = {n}: {single['env_steps_per_s']:.3g} env-steps/s "
          f"({single['us_per_single_step']:.1f} µs per env.step; {n} resets "
          f"{single['reset_s']:.1f} s)")
    print(f"vector / single: {ratio:.0f}x; same observations: max |diff| = {diff:.1e}")
    print(f"Batch.python_step alone N = {n}: {floor['env_steps_per_s']:.3g} env-steps/s "
          f"({floor['us_per_python_step']:.0f} µs per call): the env adds "
          f"{vec['us_per_env_step_call'] - floor['us_per_python_step']:.0f} µs per step()")
    print(f"compiled loop (simulate, keep=0) N = {n}: {comp['robot_steps_per_s']:.3g} "
          f"robot-steps/s")
    ok = vec["env_steps_per_s"] >= TARGET
    print(f"{'PASS' if ok else 'FAIL'}: vector env ≥ {TARGET:.0e} env-steps/s at N = {n}")
    if a.profile:
        print(vec["profile"])
    if a.json is not None:
        a.json.write_text(json.dumps({"vector": vec, "single": single, "max_abs_diff": diff,
                                      "compiled": comp, "python_step": floor, "ratio": ratio,
                                      "target_met": ok},
                                     indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
