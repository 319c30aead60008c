"""`diffdrive import mrclam`: one robot of a UTIAS MRCLAM dataset as a diffdrive log and scenario.

The dataset: K. Y. K. Leung, Y. Halpern, T. D. Barfoot and H. H. T. Liu, "The UTIAS
Multi-Robot Cooperative Localization and Mapping Dataset", IJRR 30(8):969–974, 2011.

A thin adapter over the documented Python path (docs/logs.md, "Your robot's arrays"): the files
are read by :func:`~diffdrive.datasets.mrclam.read_mrclam`, the log is
:func:`diffdrive.logs.from_arrays` of

* the odometry's (v, ω) at its own times, as velocity inputs (each held to the next row);
* the landmark readings (landmark subject, range, bearing) at their own times, in the landmark
  sensor's slots (a reading time that is no odometry time gets a row of its own, the input held
  from the odometry row before it);
* the Vicon pose interpolated to every row's time (:meth:`MrclamRobotLog.truth_at`, the angle
  on the circle) as truth columns, for scoring only;

and the scenario (:func:`scenario_text`) is the robot with velocity inputs, its first Vicon pose
as the start, the landmark sensor with the dataset's map inline, the σ's a fit starts from, an
EKF with the soft gate (each reading weighted by its inlier probability), and a ``[fit]`` table
naming what a fit of this model learns.

What the files hold that a log cannot take is skipped and counted (:attr:`MrclamImport.skipped`,
one line), or refused with one line (:class:`~diffdrive.datasets.mrclam.MrclamError`):

* counted: readings of other robots' barcodes, of barcodes in no table, with a non-finite
  barcode, range or bearing, with a bearing outside [−π, π] (by the reader); readings before the
  first or after the last odometry row kept; odometry rows at a time already seen (the later
  row is kept: the earlier one's input would be held over 0 s); odometry rows outside the Vicon
  series' span (their rows would have no truth; ``truth=False`` keeps them, without truth);
* refused: a folder without the dataset's files (one line naming every missing file), a time
  running backwards or not finite, non-finite odometry or Vicon values (by the reader); a gap in
  the odometry longer than ``max_gap`` (the input held over it would be a guess: import the
  parts either side with ``start``/``end``, or raise ``max_gap``).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from diffdrive.datasets.mrclam import MrclamError, MrclamRobotLog, read_mrclam
from diffdrive.logs.arrays import LANDMARKS, from_arrays
from diffdrive.logs.format import Log

__all__ = ["DEFAULT_MAX_GAP", "FIT_PARAMS", "RECOVERY_AFTER", "SKIP_WORDS", "START_NOISE",
           "MrclamImport", "check_folder", "import_mrclam", "import_summary", "scenario_text",
           "write_import"]

Array = NDArray[np.float64]

#: the longest odometry gap imported [s]; the published sets have gaps up to about 1 s
DEFAULT_MAX_GAP = 5.0
#: the noise a fit starts from (a start, not a result): the odometry's white-noise densities
#: σ_v [m/√s], σ_ω [rad/√s] (robot.velocity_noise.form = "continuous": the pose's variance
#: grows with the time driven, whatever the rows' spacing), the range's σ_range [m] and its part
#: growing with the range σ_range_rel, and σ_bearing [rad] (docs/logs.md: the real camera's
#: σ_r ≈ hypot(0.05, 0.04 ρ), its bearings' 0.006–0.009 rad)
START_NOISE = {"robot.velocity_noise.sigma_v": 0.02, "robot.velocity_noise.sigma_omega": 0.03,
               "sensors.landmarks.sigma_range": 0.05, "sensors.landmarks.sigma_range_rel": 0.03,
               "sensors.landmarks.sigma_bearing": 0.02}
#: pose-level readings rejected in a row before the filter's P is inflated (a gate lock-out's
#: way out, estimation.recovery_after)
RECOVERY_AFTER = 10
#: the share of misreads of the readings' contaminated normal (estimation.outlier_prob): the
#: soft gate's outliers, and every reading's likelihood in a fit (docs/logs.md, "Outliers in a
#: fit"; the soft gate makes the likelihood continuous in the σ's, the hard one jumps where a
#: reading crosses it)
OUTLIER_PROB = 0.02
#: what a fit of the imported model learns (the scenario's [fit] params)
FIT_PARAMS = tuple(START_NOISE)
#: the model's nominal step [s] (the odometry's median interval is 10 ms); the log's own
#: intervals are what the filter predicts over
NOMINAL_DT = 0.01
_FILES = ("Barcodes.dat", "Landmark_Groundtruth.dat", "Robot{r}_Odometry.dat",
          "Robot{r}_Measurement.dat", "Robot{r}_Groundtruth.dat")


@dataclass
class MrclamImport:
    """One robot imported: the log (version 2, velocity inputs, landmark readings, truth unless
    ``truth=False``), the scenario's TOML text, the reader's record, and the skip counts.

    skipped: name → count, in the order of :data:`SKIP_WORDS`.
    """

    log: Log
    scenario: str
    record: MrclamRobotLog
    odometry_rows: int
    skipped: dict[str, int] = field(default_factory=dict)

    def skip_line(self) -> str:
        """The skips in one line, those that occurred, e.g. ``skipped: 407 readings of other
        robots' barcodes, 1 of barcodes in no table`` (``skipped: none``)."""
        done = [f"{n} {SKIP_WORDS[k]}" for k, n in self.skipped.items() if n]
        return "skipped: " + (", ".join(done) if done else "none")

    def summary_line(self) -> str:
        """What was imported in one line."""
        rec, log = self.record, self.log
        lm = log.readings[LANDMARKS]
        n_read = int(np.isfinite(lm[:, 1::3]).sum())
        span = f"t0+{log.t[0] - rec.t0:.3f} s to t0+{log.t[-1] - rec.t0:.3f} s"
        return (f"robot {rec.robot} of {rec.folder.name}, {span}: {log.t.size} rows "
                f"({self.odometry_rows} odometry, {n_read} landmark readings), truth "
                f"{'Vicon, interpolated' if log.truth is not None else 'none'}")


#: what each skip count counts, as the skip line says it
SKIP_WORDS = {
    "robot": "readings of other robots' barcodes",
    "unknown": "of barcodes in no table",
    "nonfinite": "with a non-finite barcode, range or bearing",
    "bearing": "with a bearing outside [−π, π]",
    "outside_odometry": "outside the odometry's time span",
    "odometry_repeated": "odometry rows at a time already seen (the later kept)",
    "odometry_no_truth": "odometry rows outside the Vicon span (no truth to score them; "
                         "--no-truth keeps them)",
}


def check_folder(folder: str | Path, robot: int) -> None:
    """MrclamError (one line naming every missing file) unless ``folder`` holds the files of
    robot ``robot`` of an MRCLAM dataset."""
    folder = Path(folder)
    if not folder.is_dir():
        raise MrclamError(f"{folder}: not a directory; expected an MRCLAM dataset folder "
                          f"({', '.join(f.format(r='N') for f in _FILES)})")
    missing = [f.format(r=robot) for f in _FILES if not (folder / f.format(r=robot)).is_file()]
    if missing:
        have = sorted(int(m.group(1)) for p in folder.glob("Robot*_Odometry.dat")
                      if (m := re.fullmatch(r"Robot(\d+)_Odometry\.dat", p.name)))
        robots = f" (robots here: {', '.join(map(str, have))})" if have else ""
        raise MrclamError(f"{folder}: not an MRCLAM dataset folder for robot {robot}: "
                          f"missing {', '.join(missing)}{robots}")


def _odometry(rec: MrclamRobotLog, max_gap: float, truth: bool
              ) -> tuple[Array, Array, dict[str, int]]:
    """The odometry rows the log takes: (t (n,), (v, ω) (n, 2), counts); MrclamError for a gap
    longer than ``max_gap``."""
    t, vw = rec.t_odometry, np.column_stack([rec.v, rec.omega])
    later = np.r_[t[1:] != t[:-1], True]  # the last row of each time
    counts = {"odometry_repeated": int((~later).sum())}
    t, vw = t[later], vw[later]
    cut = 0
    if truth:
        inside = (t >= rec.t_truth[0]) & (t <= rec.t_truth[-1])
        cut = int((~inside).sum())
        t, vw = t[inside], vw[inside]
    counts["odometry_no_truth"] = cut
    name = f"Robot{rec.robot}_Odometry.dat"
    if t.size < 2:
        raise MrclamError(f"{rec.folder / name}: {t.size} odometry row(s) in the window"
                          f"{' and the Vicon span' if truth else ''}, expected at least 2")
    gaps = np.diff(t)
    k = int(np.argmax(gaps))
    if gaps[k] > max_gap:
        a, b = t[k] - rec.t0, t[k + 1] - rec.t0
        raise MrclamError(
            f"{rec.folder / name}: {gaps[k]:.3f} s without odometry from t0+{a:.3f} s to "
            f"t0+{b:.3f} s, expected gaps of at most --max-gap {max_gap:g} s (the input held "
            f"over it would be a guess): import the parts with --end {a:.3f} and --start "
            f"{b:.3f}, or pass --max-gap {math.ceil(gaps[k]):d}")
    return t, vw, counts


def import_mrclam(folder: str | Path, robot: int, start: float | None = None,
                  end: float | None = None, *, max_gap: float = DEFAULT_MAX_GAP,
                  truth: bool = True) -> MrclamImport:
    """Robot ``robot`` of the MRCLAM dataset in ``folder``, ``start`` … ``end`` seconds from
    its first odometry row, as a log and a scenario (the module's docstring says what is
    skipped and what is refused). ``truth=False``: no truth columns, every odometry row kept.
    Raises MrclamError (one line)."""
    check_folder(folder, robot)
    if not max_gap > 0:
        raise MrclamError(f"--max-gap {max_gap!r}: expected a positive number of seconds")
    rec = read_mrclam(folder, robot, start, end)
    t, vw, counts = _odometry(rec, max_gap, truth)
    inside = (rec.t_meas >= t[0]) & (rec.t_meas <= t[-1])
    z = np.column_stack([rec.landmark_id.astype(np.float64), rec.range, rec.bearing])
    log = from_arrays(t, vw, {LANDMARKS: (rec.t_meas[inside], z[inside])}, mode="kinematic",
                      inputs_kind="velocity", truth=rec.truth_at if truth else None,
                      source=str(Path(folder) / f"Robot{robot}_*.dat"))
    skipped = {**rec.skipped, "outside_odometry": int((~inside).sum()), **counts}
    x0 = rec.truth_at(t[:1])[0]
    if not np.all(np.isfinite(x0)):
        raise MrclamError(f"{rec.folder / f'Robot{robot}_Groundtruth.dat'}: no Vicon pose at "
                          f"the first odometry row (t0+{t[0] - rec.t0:.3f} s) to start from; "
                          "expected a --start inside the Vicon series")
    return MrclamImport(log, scenario_text(rec, log, x0), rec, int(t.size), skipped)


def _num(v: float) -> str:
    return repr(float(v))


def scenario_text(rec: MrclamRobotLog, log: Log, x0: Array,
                  noise: dict[str, float] | None = None) -> str:
    """The scenario of an imported robot, as TOML with comments: the robot with velocity
    inputs (kinematic) starting at ``x0`` (3,), the first Vicon pose; the landmark sensor with
    the dataset's map inline; ``noise`` (START_NOISE's keys, default START_NOISE); the EKF
    with the soft gate of the contaminated normal (OUTLIER_PROB) and its lock-out recovery
    (RECOVERY_AFTER); ``[fit] params`` = FIT_PARAMS."""
    n = {**START_NOISE, **(noise or {})}
    span = float(log.t[-1] - log.t[0])
    duration = max(NOMINAL_DT, math.ceil(span / NOMINAL_DT - 1e-9) * NOMINAL_DT)
    ds = re.search(r"Dataset(\d+)", rec.folder.name)
    name = f"mrclam{ds.group(1) if ds else ''}-robot{rec.robot}"
    window = (f"t0+{log.t[0] - rec.t0:.3f} s to t0+{log.t[-1] - rec.t0:.3f} s, "
              f"t0 = {rec.t0!r} (Unix s)")
    description = (f"UTIAS {rec.folder.name}, robot {rec.robot}: odometry (v, omega), "
                   "landmark range and bearing, Vicon truth")
    lm = ",\n".join(f"    [{s}, {_num(v[0])}, {_num(v[1])}]"
                    for s, v in sorted(rec.landmarks.items()))
    return f"""\
# Written by `diffdrive import mrclam`: robot {rec.robot} of {rec.folder.name}, {window}.
# Dataset: Leung, Halpern, Barfoot and Liu, "The UTIAS Multi-Robot Cooperative Localization
# and Mapping Dataset", IJRR 30(8):969-974, 2011. Cite it where results on it are reported.
name = "{name}"
description = "{description}"
dt = {_num(NOMINAL_DT)}  # nominal; the filter predicts over each row's own interval
duration = {round(duration, 6)!r}

[robot]
mode = "kinematic"
inputs = "velocity"  # the odometry's (v, omega), held from each row to the next
initial_pose = [{_num(x0[0])}, {_num(x0[1])}, {_num(x0[2])}]  # the first Vicon pose [m, m, rad]
initial_pose_std = [0.0, 0.0, 0.0]

[robot.velocity_noise]  # white-noise densities of the held (v, omega); alpha1-4: speed-proportional
form = "continuous"  # the pose's variance grows with the time driven, not with the rows
sigma_v = {_num(n["robot.velocity_noise.sigma_v"])}  # [m/sqrt(s)]
sigma_omega = {_num(n["robot.velocity_noise.sigma_omega"])}  # [rad/sqrt(s)]

[controller]
dynamic = "none"  # a log has no controller; kinematic mode needs this

[sensors.encoders]
enabled = false

[sensors.pose]
enabled = false

[sensors.landmarks]  # the camera's range and bearing to the landmarks (subjects 6-20)
enabled = true
sigma_range = {_num(n["sensors.landmarks.sigma_range"])}  # [m]
# the range's sigma is hypot(sigma_range, sigma_range_rel * range)
sigma_range_rel = {_num(n["sensors.landmarks.sigma_range_rel"])}
sigma_bearing = {_num(n["sensors.landmarks.sigma_bearing"])}  # [rad]
# the map: [subject, x, y] [m], from Landmark_Groundtruth.dat (its sigmas are about 0.1 mm)
map = [
{lm},
]

[estimation]
enabled = true
pose_filter = "ekf"
# readings are inliers N(0, S) or, at rate outlier_prob, misreads N(0, 10^2 S) (a
# contaminated normal): each update is weighted by its reading's inlier probability, and a fit
# scores every reading by the mixture (continuous in the sigmas)
outlier_prob = {OUTLIER_PROB!r}
soft_gate = true
recovery_after = {RECOVERY_AFTER}  # inlier probability < 1/2 that many times in a row: P inflated
initial_variance_floor = 0.0001  # P0 = 1e-4 I about the first Vicon pose
process_pose_std = [0.0, 0.0, 0.0]  # the motion noise is the velocity inputs' alone

[fit]  # what `diffdrive fit` learns when --params is not given
params = [{", ".join(f'"{p}"' for p in FIT_PARAMS)}]
# the camera's errors persist over seconds: the fitted reading sigmas are scaled by the
# square root of their innovations' integrated autocorrelation time
correlated_readings = true
"""


def write_import(imp: MrclamImport, folder: Path) -> None:
    """``folder``/log.parquet and ``folder``/scenario.toml (``folder`` exists, e.g. the CLI's
    temporary results folder)."""
    from diffdrive.logs.parquet import write_parquet

    write_parquet(imp.log, folder / "log.parquet")
    (folder / "scenario.toml").write_text(imp.scenario, encoding="utf-8")


def import_summary(imp: MrclamImport) -> dict[str, Any]:
    """What ``--json`` prints: the window, rows, readings, skips."""
    rec, log = imp.record, imp.log
    return {"dataset": str(rec.folder), "robot": rec.robot, "t0": rec.t0,
            "start_s": float(log.t[0] - rec.t0), "end_s": float(log.t[-1] - rec.t0),
            "rows": int(log.t.size),
            "landmark_readings": int(np.isfinite(log.readings[LANDMARKS][:, 1::3]).sum()),
            "truth": log.truth is not None, "skipped": dict(imp.skipped)}
