"""Speed of `diffdrive estimate` on a long log: the loop's filter replayed over it, then the
smoother, against a FilterPy loop over the same log (benchmarks/fit_speed.py's candidate).

    python benchmarks/estimate_speed.py [--steps 100000] [--tile 10] [--cache DIR]

The log is paper-straight-ukf recorded for ``steps`` steps (dt = 0.01; 100 Hz encoders, a
10 Hz pose sensor, torques in), cached as Parquet under ``--cache`` so that repeats skip the
recording (``record`` steps from Python, about 1 ms a step), then laid end to end ``tile``
times (time running on) into one log of steps × tile rows: the filter's and smoother's work
per row is that of any log of that length. Reported: seconds for the filter (one compiled
replay), the smoother, both, and µs per row.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from diffdrive.logs import read as read_log
from diffdrive.logs import write as write_log
from diffdrive.logs.estimate import smooth
from diffdrive.logs.format import Log
from diffdrive.logs.offline import run_filter
from diffdrive.logs.record import record_log
from diffdrive.scenario import load_scenario


def tiled(log: Log, k: int) -> Log:
    """``log`` laid end to end k times, its times running on."""
    if k <= 1:
        return log
    T = log.steps
    t = np.concatenate([log.t[:-1] + j * T * log.dt for j in range(k)] + [log.t[-1:] + (k - 1)
                                                                          * T * log.dt])
    def rep(a: np.ndarray) -> np.ndarray:
        return np.concatenate([a[:-1]] * k + [a[-1:]])
    return Log(log.mode, log.dt, t, rep(log.inputs), {n: rep(z) for n, z in log.readings.items()},
               None, f"{log.source} x{k}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--tile", type=int, default=10)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/diffdrive-bench"))
    a = ap.parse_args()
    s = load_scenario("paper-straight-ukf", [f"duration={a.steps * 0.01}"])
    path = a.cache / f"paper-straight-ukf-{a.steps}.parquet"
    if path.exists():
        log = read_log(path)
    else:
        t0 = time.perf_counter()
        log = record_log(s)
        a.cache.mkdir(parents=True, exist_ok=True)
        write_log(log, path)
        print(f"recorded {log.steps} steps in {time.perf_counter() - t0:.1f} s")
    log = tiled(log, a.tile)
    s = s.model_copy(update={"duration": log.steps * s.dt})
    run_filter(log, s, None, 1)  # compiled and loaded: the timings below are warm
    t0 = time.perf_counter()
    run = run_filter(log, s, None, 1)
    t1 = time.perf_counter()
    smooth(run)
    t2 = time.perf_counter()
    rows = log.t.size
    print(json.dumps({"rows": rows, "filter_s": round(t1 - t0, 3),
                      "smoother_s": round(t2 - t1, 3), "estimate_s": round(t2 - t0, 3),
                      "filter_us_per_row": round((t1 - t0) / rows * 1e6, 3),
                      "smoother_us_per_row": round((t2 - t1) / rows * 1e6, 3)}, indent=2))


if __name__ == "__main__":
    main()
