"""Speed of `diffdrive estimate` on a long log: the loop's filter replayed over it, then the
smoother, against a FilterPy loop over the same log (benchmarks/fit_speed.py's candidate).

    python benchmarks/estimate_speed.py [--steps 1000000] [--cache DIR]

The log is paper-straight-ukf recorded for ``steps`` steps (dt = 0.01; 100 Hz encoders, a
10 Hz pose sensor, torques in), cached as Parquet under ``--cache`` so that repeats skip the
recording. Reported: seconds for the filter (one compiled replay), the smoother, the whole
``estimate_log``, and µs per row.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from diffdrive.logs import read as read_log
from diffdrive.logs import write as write_log
from diffdrive.logs.estimate import smooth
from diffdrive.logs.offline import run_filter
from diffdrive.logs.record import record_log
from diffdrive.scenario import load_scenario


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=1_000_000)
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
