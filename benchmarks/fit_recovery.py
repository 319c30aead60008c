"""Recovery of known noise by `fit` on simulated pset-trial-5 logs (issue 14's "done when").

Ten logs are recorded with the preset's noise (motor 5 % of 130 rpm, slip 5 %, heading 0.1°,
ranges 3 % of the range); each is fitted alone from guesses 10× too large. Reports each
parameter's median relative error, how many 95 % intervals cover the truth, and the NEES of
the fitted filter on ten fresh logs against its 95 % band.

    python benchmarks/fit_recovery.py [--logs 10] [--params a,b,...]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from diffdrive.analysis.stats import chi2_band
from diffdrive.logs.estimate import estimate_log
from diffdrive.logs.fit import fit_noise, fitted_overrides
from diffdrive.logs.offline import scenario_noise
from diffdrive.logs.record import record_log
from diffdrive.scenario import load_scenario

PARAMS = "robot.wheel_rate_noise_std,robot.slip_std,sensors.ranges.sigma_rel,sensors.heading.sigma"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--logs", type=int, default=10)
    ap.add_argument("--params", default=PARAMS)
    ap.add_argument("--scale", type=float, default=10.0)
    a = ap.parse_args()
    names = a.params.split(",")
    s = load_scenario("pset-trial-5")
    truth = scenario_noise(s)
    start = {n: truth[n] * a.scale for n in names}
    t0 = time.perf_counter()
    fits = [fit_noise(record_log(s, 1000 + i), s, names, start) for i in range(a.logs)]
    el = time.perf_counter() - t0
    out: dict[str, object] = {"logs": a.logs, "seconds": round(el, 1), "params": {}}
    for j, n in enumerate(names):
        v = np.array([f.value[j] for f in fits])
        cover = sum(f.lower[j] <= truth[n] <= f.upper[j] for f in fits)
        out["params"][n] = {"truth": truth[n], "median": float(np.median(v)),  # type: ignore[index]
                            "median_rel_error": float(np.median(v) / truth[n] - 1),
                            "intervals_covering": int(cover)}
    print(json.dumps(out, indent=2), flush=True)
    # the fitted filter (the median fit) on fresh logs: NEES against its band
    med = fits[0]
    med.value = np.array([np.median([f.value[j] for f in fits]) for j in range(len(names))])
    fitted = load_scenario("pset-trial-5", [f"{k}={json.dumps(v)}"
                                            for k, v in fitted_overrides(med).items()])
    nees = [estimate_log(record_log(s, 5000 + i), fitted).nees[1:] for i in range(10)]
    allv = np.concatenate(nees)  # a log whose robot left the arena is shorter
    out["fresh_nees_mean"] = float(np.mean(allv))
    out["fresh_nees_band_95"] = chi2_band(3, allv.size)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
