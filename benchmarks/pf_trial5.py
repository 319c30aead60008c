"""The problem set's particle-filter study workload, timed: pset-trial-5, 50 runs × 2000
particles, the study's options (tempering, the heading proposal), on the loop's compiled stage
(``studies.pset_bound.run_pf``).

    python -m benchmarks.pf_trial5

Best of three after a compiling call; prints the seconds and the engine the runs took. The
real-robots issue's 11.5 s for this workload was measured on the Python PF component, since
removed, so no same-run baseline exists; ``benchmarks.particle_filter`` has the same-run
FilterPy-style comparison per particle-step.
"""

from __future__ import annotations

import numpy as np

import diffdrive.studies.pset_bound as pb
from diffdrive.scenario import load_scenario
from diffdrive.sim.engine import simulate
from diffdrive.sim.noise import derive_seeds


def main() -> int:
    s = load_scenario("pset-trial-5")
    seeds = derive_seeds(5, 50)
    tr = simulate(s, seeds, keep=50).trajectories
    truth = np.stack([tr["x"], tr["y"], tr["theta"]], -1)
    pb.run_pf(s, seeds[:2], truth[:, :2], 200, **pb.PF_OPTIONS)  # compiles on a cold cache
    best = min(pb.run_pf(s, seeds, truth, 2000, **pb.PF_OPTIONS)["seconds"] for _ in range(3))
    pf = load_scenario("pset-trial-5", ["estimation.pose_filter=pf", "estimation.particles=2000"])
    engine = simulate(pf, seeds[:1], keep=0).engine
    print(f"pset-trial-5, 50 runs × 2000 particles, the study's options: {best:.2f} s "
          f"(engine {engine})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
