"""Recovery of known noise by `fit` on simulated pset-trial-5 logs (issue 14's "done when").

Ten logs are recorded with known noise; each is fitted alone from guesses 10× too large
(`diffdrive.logs.recovery.recovery_study`). Reports each parameter's median relative error,
how many 95 % intervals cover the truth, and the fitted filter's ensemble-average NEES per
step on ten fresh logs against its 95 % band.

    python benchmarks/fit_recovery.py [--logs 10] [--params a,b,...] [--set key=value ...]
        [--intervals profile|curvature] [--method newton|lbfgs]

With no --set, the preset's own noise (motor 5 % of 130 rpm, slip 5 %, heading 0.1°, ranges
3 %); ``--identifiable`` records with the noise of tests/logs/test_recovery.py instead.
"""

from __future__ import annotations

import argparse
import json
import time

from diffdrive.logs.recovery import IDENTIFIABLE_PSET, recovery_study
from diffdrive.scenario import load_scenario

PARAMS = "robot.wheel_rate_noise_std,robot.slip_std,sensors.ranges.sigma_rel,sensors.heading.sigma"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--logs", type=int, default=10)
    ap.add_argument("--params", default=PARAMS)
    ap.add_argument("--scale", type=float, default=10.0)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--identifiable", action="store_true")
    ap.add_argument("--intervals", default="profile")
    ap.add_argument("--method", default="newton")
    a = ap.parse_args()
    over = (list(IDENTIFIABLE_PSET) if a.identifiable else []) + a.overrides
    s = load_scenario("pset-trial-5", over)
    t0 = time.perf_counter()
    r = recovery_study(s, a.params.split(","), logs=a.logs, scale=a.scale,
                       intervals=a.intervals, method=a.method)
    out = {"overrides": over, "intervals": a.intervals, "method": a.method,
           "seconds": round(time.perf_counter() - t0, 1), **r.summary()}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
