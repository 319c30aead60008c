"""Reader of one robot of a UTIAS MRCLAM dataset folder into plain numpy arrays.

The dataset: K. Y. K. Leung, Y. Halpern, T. D. Barfoot and H. H. T. Liu, "The UTIAS
Multi-Robot Cooperative Localization and Mapping Dataset", International Journal of Robotics
Research 30(8):969–974, 2011. Cite it where results on it are reported.

A dataset folder (``MRCLAM_DatasetN``) holds, whitespace-separated with ``#`` header lines:

=============================  ==============================================================
``RobotN_Odometry.dat``        time [s], forward velocity v [m/s], angular velocity ω [rad/s]
``RobotN_Measurement.dat``     time [s], barcode #, range [m], bearing [rad]
``RobotN_Groundtruth.dat``     time [s], x [m], y [m], θ [rad] (Vicon)
``Barcodes.dat``               subject #, barcode #
``Landmark_Groundtruth.dat``   subject #, x [m], y [m], σx [m], σy [m]
=============================  ==============================================================

Measurements name barcodes; :func:`read_mrclam` maps them to subjects through
``Barcodes.dat`` and keeps only the landmarks' (the subjects of ``Landmark_Groundtruth.dat``).
Readings of the other robots, of barcodes in no table, with non-finite values or with a
bearing outside [−π, π] are dropped and counted.

Only numpy: this module does not import the rest of diffdrive, so that it can be read (and
used) on its own.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["MrclamError", "MrclamRobotLog", "read_mrclam", "wrap_angle"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

# (file-name pattern, column names) of the five files; the column names go into messages.
_ODOMETRY = ("Robot{r}_Odometry.dat", ("time", "v", "omega"))
_MEASUREMENT = ("Robot{r}_Measurement.dat", ("time", "barcode", "range", "bearing"))
_TRUTH = ("Robot{r}_Groundtruth.dat", ("time", "x", "y", "theta"))
_BARCODES = ("Barcodes.dat", ("subject", "barcode"))
_LANDMARKS = ("Landmark_Groundtruth.dat", ("subject", "x", "y", "sigma_x", "sigma_y"))


class MrclamError(ValueError):
    """A folder, file or robot that is not (part of) an MRCLAM dataset as published."""


def wrap_angle(a: ArrayLike) -> FloatArray:
    """Angles wrapped to (−π, π]; values already in it are returned unchanged (bit for bit).

    Leaving in-range values alone is what lets :meth:`MrclamRobotLog.truth_at` return a Vicon
    sample exactly at its own time (a modulo would perturb the last bit).
    """
    a = np.asarray(a, dtype=np.float64)
    out = np.array(a, dtype=np.float64, copy=True)
    bad = ~((out > -math.pi) & (out <= math.pi)) & np.isfinite(out)
    if np.any(bad):
        w = np.mod(out[bad] + math.pi, 2.0 * math.pi) - math.pi  # [−π, π)
        w[w <= -math.pi] = math.pi
        out[bad] = w
    return out


@dataclass(frozen=True, eq=False)
class MrclamRobotLog:
    """One robot's logs of one MRCLAM dataset, as arrays. Times are the files' Unix seconds.

    Attributes
    ----------
    folder, robot : the dataset folder and the robot number (1–5 in the published sets).
    t0 : time of the robot's first odometry row in the file [s]; ``start``/``end`` are
        measured from it (so it is not moved by a window).
    start, end : the window applied, seconds from ``t0`` (None: open).
    t_odometry, v, omega : (n,) odometry rows [s, m/s, rad/s], time non-decreasing.
    t_meas, landmark_id, range, bearing : (m,) the kept landmark readings; ``landmark_id`` is
        the landmark's subject number (6–20 in the published sets), not its barcode.
    landmarks : subject → (x, y, σx, σy) [m], the whole map.
    t_truth : (k,) Vicon times [s], strictly increasing.
    truth : (k, 3) Vicon poses (x [m], y [m], θ [rad]).
    skipped_robot : readings of a barcode that is a robot's (subjects in Barcodes.dat that are
        not landmarks).
    skipped_unknown : readings of a barcode in no table (or of a subject that is neither).
    skipped_nonfinite : readings whose barcode, range or bearing is not finite.
    skipped_bearing : readings whose bearing is outside [−π, π].

    A reading is counted under the first of nonfinite, unknown, robot, bearing that applies;
    the counts cover the window only.
    """

    folder: Path
    robot: int
    t0: float
    start: float | None
    end: float | None
    t_odometry: FloatArray
    v: FloatArray
    omega: FloatArray
    t_meas: FloatArray
    landmark_id: IntArray
    range: FloatArray
    bearing: FloatArray
    landmarks: dict[int, tuple[float, float, float, float]]
    t_truth: FloatArray
    truth: FloatArray
    skipped_robot: int
    skipped_unknown: int
    skipped_nonfinite: int
    skipped_bearing: int

    @property
    def skipped(self) -> dict[str, int]:
        """The four skip counts by name."""
        return {"robot": self.skipped_robot, "unknown": self.skipped_unknown,
                "nonfinite": self.skipped_nonfinite, "bearing": self.skipped_bearing}

    def landmark_xy(self, ids: ArrayLike) -> FloatArray:
        """(len(ids), 2) map positions of the given landmark subjects."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        return np.array([self.landmarks[int(i)][:2] for i in ids], dtype=np.float64
                        ).reshape(-1, 2)

    def truth_at(self, times: ArrayLike) -> FloatArray:
        """(len(times), 3) Vicon pose linearly interpolated to ``times`` (Unix seconds).

        x, y linearly; θ linearly on the unwrapped angle (each step between samples taken the
        short way round, as ``np.unwrap`` does), then wrapped to (−π, π]. At a sample's own
        time the sample is returned exactly. Times outside [t_truth[0], t_truth[-1]] give NaN
        rows rather than a held pose: Vicon tracking can end before the odometry does (robot
        1 of dataset 6 by about 128 s), and a held pose would score a filter against a robot
        that has since moved. Gaps in the Vicon series (up to about 2 s) are bridged
        linearly.
        """
        tq = np.asarray(times, dtype=np.float64).reshape(-1)
        t, p = self.t_truth, self.truth
        k = t.size
        out = np.full((tq.size, 3), np.nan)
        inside = (tq >= t[0]) & (tq <= t[-1])
        j = np.searchsorted(t, tq, side="right") - 1  # t[j] <= tq
        exact = inside & (t[np.clip(j, 0, k - 1)] == tq)
        out[exact] = p[j[exact]]
        between = inside & ~exact
        if np.any(between):
            i = np.clip(j[between], 0, k - 2)
            w = (tq[between] - t[i]) / (t[i + 1] - t[i])
            a, b = p[i], p[i + 1]
            xy = a[:, :2] + w[:, None] * (b[:, :2] - a[:, :2])
            dth = wrap_angle(b[:, 2] - a[:, 2])
            out[between, :2] = xy
            out[between, 2] = wrap_angle(a[:, 2] + w * dth)
        return out


def _data_lines(path: Path) -> list[int]:
    """1-based line numbers of the data (non-comment, non-blank) lines, for messages."""
    with path.open(encoding="utf-8", errors="replace") as f:
        return [n for n, line in enumerate(f, 1)
                if line.split("#", 1)[0].strip()]


def _load(folder: Path, spec: tuple[str, tuple[str, ...]], robot: int | None = None
          ) -> FloatArray:
    """(rows, len(columns)) float64 table of one file, or MrclamError naming the file."""
    pattern, columns = spec
    name = pattern.format(r=robot)
    path = folder / name
    expect = f"{len(columns)} columns ({', '.join(columns)})"
    if not path.is_file():
        raise MrclamError(f"{path}: file not found; an MRCLAM dataset folder holds {name} "
                          f"with {expect}")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data": checked below
            a = np.loadtxt(path, comments="#", dtype=np.float64, ndmin=2)
    except ValueError as e:  # ragged rows or text that is not a number
        raise MrclamError(f"{path}: {e}; expected {expect} on every data line") from None
    except (OSError, UnicodeDecodeError) as e:
        raise MrclamError(f"{path}: cannot be read ({e})") from None
    if a.size == 0:
        raise MrclamError(f"{path}: no data lines; expected rows of {expect}")
    if a.shape[1] != len(columns):
        raise MrclamError(f"{path}: {a.shape[1]} columns found, expected {expect}")
    return a


def _check_time(folder: Path, spec: tuple[str, tuple[str, ...]], robot: int,
                t: FloatArray, strict: bool) -> None:
    """Finite, and non-decreasing (strictly increasing if ``strict``): the published files
    are, so a violation means a damaged or foreign file, reported by file and line."""
    path = folder / spec[0].format(r=robot)
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        line = _data_lines(path)[bad[0]]
        raise MrclamError(f"{path}: line {line}: time {t[bad[0]]!r} is not finite")
    d = np.diff(t)
    back = np.flatnonzero(d <= 0 if strict else d < 0)
    if back.size:
        r = int(back[0]) + 1
        line = _data_lines(path)[r]
        word = "not after" if strict else "before"
        raise MrclamError(
            f"{path}: line {line}: time {t[r]:.3f} is {word} the previous row's "
            f"{t[r - 1]:.3f}; the time column must be "
            f"{'strictly increasing' if strict else 'non-decreasing'}")


def _check_finite(folder: Path, spec: tuple[str, tuple[str, ...]], robot: int | None,
                  a: FloatArray) -> None:
    path = folder / spec[0].format(r=robot)
    bad = np.flatnonzero(~np.all(np.isfinite(a), axis=1))
    if bad.size:
        line = _data_lines(path)[bad[0]]
        raise MrclamError(f"{path}: line {line}: non-finite value in {a[bad[0]].tolist()}")


def _ids(folder: Path, spec: tuple[str, tuple[str, ...]], col: FloatArray, what: str
         ) -> IntArray:
    """Integer ids of a column, unique, or MrclamError."""
    path = folder / spec[0]
    ok = np.isfinite(col)
    ids = np.where(ok, col, 0).astype(np.int64)
    bad = np.flatnonzero(~ok | (ids != col) | (ids < 0))
    if bad.size:
        raise MrclamError(f"{path}: line {_data_lines(path)[bad[0]]}: {what} {col[bad[0]]!r} "
                          "is not a non-negative integer")
    u, first, counts = np.unique(ids, return_index=True, return_counts=True)
    if np.any(counts > 1):
        dup = int(u[counts > 1][0])
        raise MrclamError(f"{path}: {what} {dup} appears {int(counts[u == dup][0])} times; "
                          "expected once")
    return ids


def read_mrclam(folder: str | Path, robot: int, start: float | None = None,
                end: float | None = None) -> MrclamRobotLog:
    """Read robot ``robot`` of the MRCLAM dataset in ``folder``.

    ``start``/``end`` (seconds from the robot's first odometry row, ``t0``) keep the odometry
    rows and readings with t0 + start <= t <= t0 + end, and the Vicon samples in that window
    plus the one just before and the one just after it, so that :meth:`truth_at` covers every
    kept odometry time the Vicon series covers.

    Raises MrclamError (a ValueError) for a folder that is not an MRCLAM dataset: a missing
    file (a robot number with no files among them), a file with the wrong column count or
    non-numeric text, no data rows, a time that is not finite or runs backwards (strictly
    increasing for Vicon, non-decreasing for odometry and readings, as published), non-finite
    odometry or Vicon values, repeated subject or barcode numbers, or an empty window.
    """
    folder = Path(folder)
    if isinstance(robot, bool) or not isinstance(robot, (int, np.integer)) or robot < 1:
        raise MrclamError(f"robot {robot!r}: expected a robot number (an integer >= 1)")
    robot = int(robot)
    if not folder.is_dir():
        raise MrclamError(f"{folder}: not a directory; expected an MRCLAM dataset folder "
                          "(RobotN_Odometry.dat, RobotN_Measurement.dat, "
                          "RobotN_Groundtruth.dat, Barcodes.dat, Landmark_Groundtruth.dat)")
    if start is not None and end is not None and end < start:
        raise MrclamError(f"window start={start} s, end={end} s: end is before start")

    bc = _load(folder, _BARCODES)
    lm = _load(folder, _LANDMARKS)
    odo = _load(folder, _ODOMETRY, robot)
    meas = _load(folder, _MEASUREMENT, robot)
    gt = _load(folder, _TRUTH, robot)

    subjects = _ids(folder, _BARCODES, bc[:, 0], "subject")
    barcodes = _ids(folder, _BARCODES, bc[:, 1], "barcode")
    lm_ids = _ids(folder, _LANDMARKS, lm[:, 0], "subject")
    _check_finite(folder, _LANDMARKS, None, lm)
    landmarks = {int(s): (float(r[1]), float(r[2]), float(r[3]), float(r[4]))
                 for s, r in zip(lm_ids, lm, strict=True)}

    _check_time(folder, _ODOMETRY, robot, odo[:, 0], strict=False)
    _check_finite(folder, _ODOMETRY, robot, odo)
    _check_time(folder, _MEASUREMENT, robot, meas[:, 0], strict=False)
    _check_time(folder, _TRUTH, robot, gt[:, 0], strict=True)
    _check_finite(folder, _TRUTH, robot, gt)

    t0 = float(odo[0, 0])
    lo = -math.inf if start is None else t0 + float(start)
    hi = math.inf if end is None else t0 + float(end)

    odo = odo[(odo[:, 0] >= lo) & (odo[:, 0] <= hi)]
    if odo.shape[0] == 0:
        raise MrclamError(f"{folder / _ODOMETRY[0].format(r=robot)}: no odometry rows in the "
                          f"window start={start} s, end={end} s after t0={t0:.3f}")
    meas = meas[(meas[:, 0] >= lo) & (meas[:, 0] <= hi)]
    i0 = max(int(np.searchsorted(gt[:, 0], lo, side="left")) - 1, 0)
    i1 = int(np.searchsorted(gt[:, 0], hi, side="right")) + 1
    gt = gt[i0:i1]

    # Barcodes → subjects; a subject that is not a landmark is a robot (1–5 as published).
    finite = np.all(np.isfinite(meas[:, 1:]), axis=1)
    code = np.where(finite, meas[:, 1], -1.0)
    lut = dict(zip(barcodes.tolist(), subjects.tolist(), strict=True))
    subj = np.array([lut.get(int(c), -1) if c == int(c) else -1 for c in code],
                    dtype=np.int64)
    robots = set(subjects.tolist()) - set(landmarks)
    is_lm = np.isin(subj, list(landmarks))
    is_robot = np.isin(subj, list(robots))
    bearing_ok = np.abs(np.where(finite, meas[:, 3], 0.0)) <= math.pi
    nonfinite = ~finite
    unknown = finite & ~is_lm & ~is_robot
    other = finite & is_robot
    out_of_range = finite & is_lm & ~bearing_ok
    keep = finite & is_lm & bearing_ok

    return MrclamRobotLog(
        folder=folder, robot=robot, t0=t0, start=start, end=end,
        t_odometry=np.ascontiguousarray(odo[:, 0]), v=np.ascontiguousarray(odo[:, 1]),
        omega=np.ascontiguousarray(odo[:, 2]),
        t_meas=np.ascontiguousarray(meas[keep, 0]), landmark_id=subj[keep],
        range=np.ascontiguousarray(meas[keep, 2]),
        bearing=np.ascontiguousarray(meas[keep, 3]),
        landmarks=landmarks,
        t_truth=np.ascontiguousarray(gt[:, 0]), truth=np.ascontiguousarray(gt[:, 1:4]),
        skipped_robot=int(other.sum()), skipped_unknown=int(unknown.sum()),
        skipped_nonfinite=int(nonfinite.sum()), skipped_bearing=int(out_of_range.sum()),
    )
