"""Benchmark: FilterPy code on ``diffdrive.filterpy``, then the two-line move to a batch.

``python -m benchmarks.filterpy_dropin [--members 10000] [--steps 50] [--loop-members 200]
[--json PATH]``

The same tracking problem in four forms, all in this process and in the same run:

1. **FilterPy**: the user's code, one filter per target, a Python loop over targets;
2. **drop-in**: that code with ``from diffdrive.filterpy import ...`` (one changed line);
3. **batched**: ``from diffdrive.estimation import ...`` and ``batch=N`` (the second line),
   all N targets in one filter, measurements (N, m) per step;
4. the UKF as well, where the batched form also needs vectorised fx / hx.

Targets are independent, so a per-target loop costs the same per target-step at any N: the
loops (1, 2) run ``--loop-members`` targets (whole runs, timed) and report µs per
target-step; the batched filter runs all ``--members`` targets. Ratios are per target-step
against FilterPy, measured in the same run. Each time is the median of 3 repeats.
Before timing, the batched filter's estimates are checked against the drop-in's on the
first targets (they are the same filter).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

DT = 0.1
F_CV = np.array([[1.0, DT], [0.0, 1.0]])
H_CV = np.array([[1.0, 0.0]])
Q_CV = np.array([[DT**3 / 3, DT**2 / 2], [DT**2 / 2, DT]]) * 0.1


def measurements(members: int, steps: int, seed: int = 0) -> np.ndarray:
    """(steps, members, 1) noisy positions of targets moving at 1 m/s."""
    rng = np.random.default_rng(seed)
    t = np.arange(steps)[:, None, None] * DT
    return t + rng.normal(size=(steps, members, 1)) * 0.5


# ----------------------------------------------------------------------------- KF


def kf_loop(module: Any, zs: np.ndarray) -> np.ndarray:
    """FilterPy user code: one KalmanFilter per target. Returns (members, 2) final x."""
    steps, members, _ = zs.shape
    out = np.zeros((members, 2))
    for i in range(members):
        kf = module.KalmanFilter(dim_x=2, dim_z=1)
        kf.F, kf.H, kf.Q, kf.R = F_CV, H_CV, Q_CV, 0.25
        kf.P *= 10.0
        for k in range(steps):
            kf.predict()
            kf.update(zs[k, i])
        out[i] = kf.x.ravel()
    return out


def kf_batched(zs: np.ndarray) -> np.ndarray:
    """The same, batched: the two changed lines are the import and ``batch=``."""
    from diffdrive.estimation import KalmanFilter

    steps, members, _ = zs.shape
    kf = KalmanFilter(dim_x=2, dim_z=1, batch=members)
    kf.F, kf.H, kf.Q, kf.R = F_CV, H_CV, Q_CV, 0.25
    kf.P *= 10.0
    for k in range(steps):
        kf.predict()
        kf.update(zs[k])
    return np.asarray(kf.x).copy()


# ----------------------------------------------------------------------------- UKF


def fx_point(x: np.ndarray, dt: float) -> np.ndarray:
    return np.array([x[0] + dt * x[1], x[1]])


def hx_point(x: np.ndarray) -> np.ndarray:
    return np.array([math.sqrt(x[0] ** 2 + 4.0)])  # range to a point 2 m off the track


def fx_vec(s: np.ndarray, dt: float) -> np.ndarray:
    return np.stack([s[..., 0] + dt * s[..., 1], s[..., 1]], axis=-1)


def hx_vec(s: np.ndarray) -> np.ndarray:
    return np.sqrt(s[..., :1] ** 2 + 4.0)


def ukf_loop(module: Any, zs: np.ndarray) -> np.ndarray:
    steps, members, _ = zs.shape
    out = np.zeros((members, 2))
    for i in range(members):
        pts = module.MerweScaledSigmaPoints(2, alpha=0.5, beta=2.0, kappa=0.0)
        ukf = module.UnscentedKalmanFilter(2, 1, DT, hx_point, fx_point, pts)
        ukf.x = np.array([0.1, 1.0])
        ukf.Q, ukf.R = Q_CV, 0.25
        for k in range(steps):
            ukf.predict()
            ukf.update(np.sqrt(zs[k, i] ** 2 + 4.0))
        out[i] = ukf.x
    return out


def ukf_batched(zs: np.ndarray) -> np.ndarray:
    from diffdrive.estimation import MerweScaledSigmaPoints, UnscentedKalmanFilter

    steps, members, _ = zs.shape
    pts = MerweScaledSigmaPoints(2, alpha=0.5, beta=2.0, kappa=0.0)
    ukf = UnscentedKalmanFilter(2, 1, DT, hx_vec, fx_vec, pts, batch=members)
    ukf.x = np.array([0.1, 1.0])
    ukf.Q, ukf.R = Q_CV, 0.25
    for k in range(steps):
        ukf.predict()
        ukf.update(np.sqrt(zs[k] ** 2 + 4.0))
    return np.asarray(ukf.x).copy()


# ----------------------------------------------------------------------------- timing


def median_time(fn: Callable[[], Any], repeats: int = 3) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def run(members: int, steps: int, loop_members: int) -> dict[str, Any]:
    import filterpy.kalman as fpk

    import diffdrive.filterpy as ddk

    zs = measurements(members, steps)
    zl = zs[:, :loop_members]
    rows: dict[str, Any] = {"members": members, "steps": steps, "loop_members": loop_members}
    for name, loop, batched in (("KF", kf_loop, kf_batched), ("UKF", ukf_loop, ukf_batched)):
        check = min(loop_members, 20)
        a, b = loop(ddk, zs[:, :check]), batched(zs)[:check]
        c = loop(fpk, zs[:, :check])
        err_batch = float(np.max(np.abs(a - b)))
        err_fp = float(np.max(np.abs(a - c)))
        t_fp = median_time(lambda loop=loop: loop(fpk, zl)) / (loop_members * steps)
        t_drop = median_time(lambda loop=loop: loop(ddk, zl)) / (loop_members * steps)
        t_batch = median_time(lambda batched=batched: batched(zs)) / (members * steps)
        rows[name] = {
            "filterpy_us": t_fp * 1e6,
            "dropin_us": t_drop * 1e6,
            "batched_us": t_batch * 1e6,
            "dropin_x_filterpy": t_fp / t_drop,
            "batched_x_filterpy": t_fp / t_batch,
            "batched_x_dropin": t_drop / t_batch,
            "max_diff_batched_vs_dropin": err_batch,
            "max_diff_dropin_vs_filterpy": err_fp,
        }
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--members", type=int, default=10_000)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--loop-members", type=int, default=200)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    res = run(args.members, args.steps, args.loop_members)
    print(f"{args.members} targets x {args.steps} steps (loops timed on {args.loop_members} "
          "targets); µs per target-step, median of 3")
    print(f"{'':5} {'FilterPy':>10} {'drop-in':>10} {'batched':>10} {'batched x FilterPy':>20} "
          f"{'batched x drop-in':>18} {'|batched - drop-in|':>20}")
    for name in ("KF", "UKF"):
        r = res[name]
        print(f"{name:5} {r['filterpy_us']:10.2f} {r['dropin_us']:10.2f} {r['batched_us']:10.3f} "
              f"{r['batched_x_filterpy']:20.0f} {r['batched_x_dropin']:18.0f} "
              f"{r['max_diff_batched_vs_dropin']:20.1e}")
    if args.json is not None:
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
