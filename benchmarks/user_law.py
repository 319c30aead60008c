"""Users' kinematic laws against the built-in ones, like for like (docs/api.md, Components).

``python -m benchmarks.user_law [--members 4000]``: paper-straight (true state, 1000 steps),
one numba thread, CPU time per robot-step, best of 3, the same seeds for every law: the
built-in bioinspired and backstepping laws, the compiled sliding-mode example (a function
pointer in the compiled loop) and its plain-Python form (the step-by-step loop).
"""

from __future__ import annotations

import argparse
import time

import numba

from diffdrive.scenario import load_scenario
from diffdrive.sim.engine import simulate
from diffdrive.sim.noise import derive_seeds

LAWS = ("bioinspired", "backstepping", "sliding_mode",
        "diffdrive.examples.sliding_mode:sliding_mode_py")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--members", type=int, default=4000)
    n = ap.parse_args().members
    numba.set_num_threads(1)
    seeds = derive_seeds(0, n)
    base = None
    for law in LAWS:
        s = load_scenario("paper-straight", [f"controller.kinematic={law}"])
        simulate(s, seeds=seeds[:64], keep=0)  # compile and warm up
        best = float("inf")
        for _ in range(3):
            t0 = time.process_time()
            r = simulate(s, seeds=seeds, keep=0)
            best = min(best, time.process_time() - t0)
        us = best / (n * (s.steps + 1)) * 1e6
        base = base or us
        print(f"{law:50s} {r.engine:9s} {us:.3f} µs/robot-step  {us / base:.2f}× bioinspired")


if __name__ == "__main__":
    main()
