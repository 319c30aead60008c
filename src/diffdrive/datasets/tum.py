"""TUM-format trajectory files (``timestamp tx ty tz qx qy qz qw``) of planar poses.

The format of the TUM RGB-D benchmark (Sturm et al., IROS 2012), read by evo
(``evo.tools.file_interface.read_tum_trajectory_file``) and most SLAM evaluation tools: one
pose per line, single spaces, no trailing delimiter (evo rejects one), ``#`` comments.
A planar pose (x, y, θ) is written with z = 0 and the quaternion of a rotation θ about z.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

__all__ = ["write_tum"]


def write_tum(path: str | Path, t: ArrayLike, x: ArrayLike, y: ArrayLike, theta: ArrayLike
              ) -> Path:
    """Write poses (t [s], x [m], y [m], θ [rad]), each (n,), to ``path`` in TUM format.

    Times are written with 9 decimals (Unix seconds as float64 resolve about 0.2 µs), the
    rest with 10 significant digits. Non-finite values raise ValueError: evo would read
    ``nan`` and every statistic would be NaN, so rows without a pose (e.g. outside a ground
    truth's span) must be dropped by the caller. Returns the path.
    """
    cols = [np.asarray(a, dtype=np.float64) for a in (t, x, y, theta)]
    n = cols[0].shape
    if any(c.ndim != 1 or c.shape != n for c in cols):
        raise ValueError(f"write_tum: t, x, y, theta must be 1-D of one length; got shapes "
                         f"{[c.shape for c in cols]}")
    tt, xx, yy, th = cols
    if not all(np.all(np.isfinite(c)) for c in cols):
        raise ValueError("write_tum: non-finite values; drop those rows first")
    half = 0.5 * th
    zero = np.zeros_like(tt)
    table = np.column_stack([xx, yy, zero, zero, zero, np.sin(half), np.cos(half)])
    path = Path(path)
    with path.open("w", encoding="ascii", newline="\n") as f:
        f.write("# timestamp tx ty tz qx qy qz qw\n")
        for ti, row in zip(tt, table, strict=True):
            f.write(f"{ti:.9f} " + " ".join(f"{v:.10g}" for v in row) + "\n")
    return path
