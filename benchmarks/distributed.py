"""Throughput of the chunked runner in one process and on 2 local Dask workers, the Dask
overhead per chunk, and the client's memory on a large Monte Carlo.

``python -m benchmarks.distributed [--runs 20000] [--chunk 2000] [--scale 1000000]``

All rows run ``paper-straight`` (true state, 1000 steps, metrics only) in the same run:

1. **1 process**: ``run_members`` in this process on one numba thread;
2. **2 local workers**: the same members on a ``LocalCluster`` of 2 worker processes with one
   thread each (after an untimed warm-up chunk on each worker), chunks of ``--chunk``;
3. **overhead per chunk**: 200 chunks of one member × 10 steps on 1 worker, against the same
   chunks in this process: (Dask − in-process) / 200;
4. **scale** (``--scale N``): ``diffdrive montecarlo paper-straight --runs N --workers 2`` in
   this process, its wall time and this (client) process's peak RSS, which includes writing
   runs.csv and the figures.

Ratios (2 workers / 1 process) are what to compare across machines; the machine is shared.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

SCENARIO = "paper-straight"
MB = 2.0**20


def _timed(fn: Any, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return sorted(times)[len(times) // 2]


def throughput(runs: int, chunk: int, repeats: int) -> dict[str, Any]:
    import distributed
    import numba

    from diffdrive.scenario import load_scenario
    from diffdrive.sim.noise import derive_seeds
    from diffdrive.studies.distributed import DaskExecutor, run_members

    scn = load_scenario(SCENARIO)
    seeds = derive_seeds(0, runs)
    steps = runs * (scn.steps + 1)
    run_members(scn, seeds[:chunk], chunk)  # warm-up
    every = numba.get_num_threads()
    one_all = _timed(lambda: run_members(scn, seeds, chunk), repeats)
    numba.set_num_threads(1)
    one = _timed(lambda: run_members(scn, seeds, chunk), repeats)
    tiny = load_scenario(SCENARIO, ["duration=0.1"])
    tiny_seeds = derive_seeds(1, 200)
    inproc_tiny = _timed(lambda: run_members(tiny, tiny_seeds, 1), repeats)
    out: dict[str, Any] = {"scenario": SCENARIO, "runs": runs, "steps": scn.steps + 1,
                           "chunk": chunk, "repeats": repeats}
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=":0") as lc, \
            distributed.Client(lc) as client:
        ex = DaskExecutor(client)
        run_members(scn, seeds[:4 * chunk], chunk, ex)  # warm-up: every worker loads the loop
        two = _timed(lambda: run_members(scn, seeds, chunk, ex), repeats)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                  dashboard_address=":0") as lc, \
            distributed.Client(lc) as client:
        ex = DaskExecutor(client)
        run_members(tiny, tiny_seeds[:8], 1, ex)
        dask_tiny = _timed(lambda: run_members(tiny, tiny_seeds, 1, ex), repeats)
    out.update({
        "one_process_s": one, "one_process_robot_steps_per_s": steps / one,
        "one_process_all_threads_s": one_all, "threads": every,
        "one_process_all_threads_robot_steps_per_s": steps / one_all,
        "two_workers_s": two, "two_workers_robot_steps_per_s": steps / two,
        "speedup_two_workers": one / two,
        "overhead_per_chunk_ms": (dask_tiny - inproc_tiny) / len(tiny_seeds) * 1e3,
        "inprocess_per_tiny_chunk_ms": inproc_tiny / len(tiny_seeds) * 1e3,
    })
    return out


def scale(runs: int, workers: int, chunk: int) -> dict[str, Any]:
    from diffdrive.cli import main

    out = Path(tempfile.mkdtemp()) / "mc"
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    t = time.perf_counter()
    rc = main(["montecarlo", SCENARIO, "--runs", str(runs), "--workers", str(workers),
               "--chunk", str(chunk), "--keep", "10", "--quiet", "--out", str(out)])
    wall = time.perf_counter() - t
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    rows = sum(1 for _ in (out / "runs.csv").open()) - 1 if rc == 0 else 0
    return {"runs": runs, "workers": workers, "chunk": chunk, "exit": rc, "wall_s": wall,
            "robot_steps_per_s": runs * 1001 / wall, "client_peak_rss_mb": rss / MB,
            "client_rss_before_mb": rss0 / MB, "runs_csv_rows": rows,
            "runs_csv_mb": (out / "runs.csv").stat().st_size / MB if rc == 0 else 0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.distributed")
    ap.add_argument("--runs", type=int, default=20000)
    ap.add_argument("--chunk", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--scale", type=int, default=0, help="also a Monte Carlo of this many runs")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    res: dict[str, Any] = {"command": " ".join(["python -m benchmarks.distributed",
                                                *(argv or sys.argv[1:])]),
                           "cpus": os.cpu_count()}
    res["throughput"] = t = throughput(a.runs, a.chunk, a.repeats)
    print(f"paper-straight, {t['runs']} runs x {t['steps']} steps, chunks of {t['chunk']}, "
          f"median of {t['repeats']}")
    print(f"  1 process (1 thread):      {t['one_process_robot_steps_per_s']:.3e} robot-steps/s "
          f"({t['one_process_s']:.2f} s)")
    print(f"  1 process ({t['threads']} threads):     "
          f"{t['one_process_all_threads_robot_steps_per_s']:.3e} robot-steps/s "
          f"({t['one_process_all_threads_s']:.2f} s)")
    print(f"  2 local Dask workers:      {t['two_workers_robot_steps_per_s']:.3e} robot-steps/s "
          f"({t['two_workers_s']:.2f} s), x{t['speedup_two_workers']:.2f}")
    print(f"  Dask overhead per chunk:   {t['overhead_per_chunk_ms']:.1f} ms "
          f"(a tiny chunk in process: {t['inprocess_per_tiny_chunk_ms']:.1f} ms)")
    if a.scale:
        res["scale"] = s = scale(a.scale, 2, max(a.chunk, 10000))
        print(f"  montecarlo --runs {s['runs']} --workers 2: exit {s['exit']}, "
              f"{s['wall_s']:.0f} s ({s['robot_steps_per_s']:.3e} robot-steps/s), client peak "
              f"RSS {s['client_peak_rss_mb']:.0f} MB, runs.csv {s['runs_csv_rows']} rows")
    if a.json:
        a.json.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
