"""Online metrics for every member, and full trajectories for a kept sample.

Memory is O(N) for the metrics and O(steps · K) for the K kept trajectories, whatever N is.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]

# The trajectory.csv contract, in column order.
BASE_CHANNELS = (
    "t", "x", "y", "theta", "v", "omega", "x_ref", "y_ref", "theta_ref",
    "e_D", "e_L", "e_theta", "v_cmd", "omega_cmd", "v_s", "tau_R", "tau_L", "V1", "V2",
    "position_error",
)

# A member has settled once its position error stays below this for the rest of the run.
SETTLING_TOLERANCE_M = 0.05


class CsvSink:
    """Rows of one member appended to a CSV in blocks: memory stays flat for any length."""

    def __init__(self, path: Path, columns: tuple[str, ...], block: int = 2048) -> None:
        self.fh = Path(path).open("w", newline="")
        self.writer = csv.writer(self.fh)
        self.writer.writerow(columns)
        self.block = block
        self.rows: list[list[float]] = []

    def add(self, values: list[Any]) -> None:
        self.rows.append([float(v) for v in values])
        if len(self.rows) >= self.block:
            self.flush()

    def flush(self) -> None:
        self.writer.writerows([[repr(v) if math.isfinite(v) else "" for v in r]
                               for r in self.rows])
        self.rows.clear()

    def close(self) -> None:
        self.flush()
        self.fh.close()


class Recorder:
    """Accumulates per-member metrics online and keeps trajectories for members ``kept``."""

    def __init__(self, n: int, steps: int, dt: float, kept: NDArray[np.int64],
                 extra_channels: tuple[str, ...] = (), envelope: bool = False,
                 stream_to: Path | None = None, decimate: int = 1) -> None:
        self.n, self.steps, self.dt = n, steps, dt
        self.decimate = max(1, int(decimate))
        self.sink = CsvSink(stream_to, BASE_CHANNELS + tuple(extra_channels)) \
            if stream_to is not None and len(kept) > 0 else None
        # per-step 5/50/95 % quantiles of the position error over the members still running
        self.envelope = np.full((steps + 1, 3), np.nan) if envelope else None
        self.kept = kept
        self.channels = BASE_CHANNELS + tuple(extra_channels)
        rows = steps // self.decimate + 1 + (1 if steps % self.decimate else 0)
        self._traj = {c: np.zeros((rows, len(kept))) for c in self.channels}
        self.sum_sq = np.zeros(n)
        self.count = np.zeros(n, dtype=np.int64)
        self.peak_err = np.zeros(n)
        self.final_err = np.zeros(n)
        self.max_v = np.zeros(n)
        self.max_w = np.zeros(n)
        self.max_tau = np.zeros(n)
        self.v_s_min = np.zeros(n)
        self.v_s_max = np.zeros(n)
        self.V1_prev = np.full(n, np.nan)
        self.V1_max_inc = np.full(n, -np.inf)
        self.last_unsettled = np.full(n, -1, dtype=np.int64)

    def record(self, k: int, t: float, st: Any, ref: tuple[Any, Any, Any], err: Any,
               v_r: Array, w_r: Array, tau: Array, V1: Array, V2: Array, fb: Any) -> None:
        """Log step k (the state at t_k and the command computed from it)."""
        alive = st.alive
        pos_err = np.hypot(err.e_x, err.e_y)
        a = alive
        self.sum_sq += np.where(a, pos_err**2, 0.0)
        self.count += a
        self.peak_err = np.where(a, np.maximum(self.peak_err, pos_err), self.peak_err)
        self.final_err = np.where(a, pos_err, self.final_err)
        self.max_v = np.where(a, np.maximum(self.max_v, np.abs(v_r)), self.max_v)
        self.max_w = np.where(a, np.maximum(self.max_w, np.abs(w_r)), self.max_w)
        self.max_tau = np.where(a, np.maximum(self.max_tau, np.abs(tau).max(axis=1)),
                                self.max_tau)
        self.v_s_min = np.where(a, np.minimum(self.v_s_min, st.v_s), self.v_s_min)
        self.v_s_max = np.where(a, np.maximum(self.v_s_max, st.v_s), self.v_s_max)
        inc = V1 - self.V1_prev
        self.V1_max_inc = np.where(a & np.isfinite(inc), np.maximum(self.V1_max_inc, inc),
                                   self.V1_max_inc)
        self.V1_prev = np.where(a, V1, self.V1_prev)
        self.last_unsettled = np.where(a & (pos_err > SETTLING_TOLERANCE_M), k,
                                       self.last_unsettled)
        if self.envelope is not None and a.any():
            self.envelope[k] = np.percentile(pos_err[a], [5.0, 50.0, 95.0])
        fb.accumulate(k, st, a)
        if len(self.kept) == 0:
            return
        j = self.kept
        row = {
            "t": np.full(len(j), t), "x": st.pose[j, 0], "y": st.pose[j, 1],
            "theta": st.pose[j, 2], "v": st.V[j, 0], "omega": st.V[j, 1],
            "x_ref": np.full(len(j), ref[0]), "y_ref": np.full(len(j), ref[1]),
            "theta_ref": np.full(len(j), ref[2]), "e_D": err.e_D[j], "e_L": err.e_L[j],
            "e_theta": err.e_theta[j], "v_cmd": v_r[j], "omega_cmd": w_r[j], "v_s": st.v_s[j],
            "tau_R": tau[j, 0], "tau_L": tau[j, 1], "V1": V1[j], "V2": V2[j],
            "position_error": pos_err[j],
        }
        row.update({k2: v[j] for k2, v in fb.log().items()})
        if self.sink is not None:
            self.sink.add([row[c][0] for c in self.channels])
        if k % self.decimate == 0 or k == self.steps:
            r = k // self.decimate + (1 if k == self.steps and k % self.decimate else 0)
            for c in self.channels:
                self._traj[c][r] = row[c]

    def finish(self, st: Any) -> dict[str, Array]:
        """Per-member metrics, each (N,)."""
        if self.sink is not None:
            self.sink.close()
        cnt = np.maximum(self.count, 1)
        settle = np.where(self.last_unsettled < 0, 0.0, (self.last_unsettled + 1) * self.dt)
        settled = self.last_unsettled < self.steps
        return {
            "final_position_error_m": self.final_err,
            "rmse_position_error_m": np.sqrt(self.sum_sq / cnt),
            "peak_position_error_m": self.peak_err,
            "max_abs_v_cmd": self.max_v,
            "max_abs_omega_cmd": self.max_w,
            "max_abs_torque": self.max_tau,
            "lyapunov_max_increase": np.where(np.isfinite(self.V1_max_inc), self.V1_max_inc,
                                              0.0),
            "settling_time_s": np.where(settled, settle, np.nan),  # NaN: never settled
            "v_s_min": self.v_s_min,
            "v_s_max": self.v_s_max,
            "steps_run": self.count,
        }

    def trajectories(self) -> dict[str, Array]:
        """Channel → (steps + 1, K)."""
        return self._traj
