"""The trajectory channels, and the CSV sink that streams a long run's rows to disk.

The metrics themselves accumulate inside the compiled loop (:mod:`diffdrive.sim.loop`):
memory is O(N) for them and O(steps · K) for the K kept trajectories, whatever N is.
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

# The estimators' channels, after the base ones, when estimation is on.
ESTIMATION_CHANNELS = ("x_hat", "y_hat", "theta_hat", "v_hat", "omega_hat", "P_xx", "P_yy",
                       "P_thth", "P_xy", "P_xtheta", "P_ytheta", "P_vv", "P_ww", "nees")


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
