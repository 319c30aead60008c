"""CPU time per robot-step of the like-for-like loop, for before/after comparisons of two trees.

    PYTHONPATH=<tree>/src python benchmarks/loop_cpu.py [SCENARIO] [N]

``paper-straight-ukf`` with the pose sensor at 100 Hz (benchmarks/README.md, row 2), N robots
(default 10 000) on one thread, metrics only; after a warm-up call (which compiles on a cold
cache), three timed calls, CPU time (``time.process_time``: less moved by a shared machine
than wall time) and wall time per robot-step. Run it for the base tree and the new one,
alternated, in one session; compare the ratios.
"""

from __future__ import annotations

import sys
import time

import numba

from diffdrive.scenario import load_scenario
from diffdrive.sim.engine import simulate
from diffdrive.sim.noise import derive_seeds


def main(argv: list[str]) -> int:
    numba.set_num_threads(1)
    name = argv[0] if argv else "paper-straight-ukf"
    n = int(argv[1]) if len(argv) > 1 else 10_000
    extra = ["sensors.pose.rate_hz=100"] if name == "paper-straight-ukf" else []
    s = load_scenario(name, extra)
    seeds = derive_seeds(0, n)
    simulate(s, seeds=seeds[:256], keep=0)
    cpu, wall = [], []
    for _ in range(3):
        c0, w0 = time.process_time(), time.perf_counter()
        simulate(s, seeds=seeds, keep=0)
        cpu.append((time.process_time() - c0) / (n * s.steps) * 1e6)
        wall.append((time.perf_counter() - w0) / (n * s.steps) * 1e6)
    print(f"{name} N={n}: cpu µs/robot-step {sorted(cpu)}, wall {sorted(wall)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
