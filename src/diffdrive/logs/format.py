"""The log format (versions 1 and 2): a CSV file a robot's recorder, `diffdrive record`, or a
ROS 2 bag's conversion writes, and `diffdrive estimate` / `fit` read. Layout (docs/logs.md):

    # diffdrive-log 1 mode=kinematic dt=0.1
    t,u_left,u_right,heading.theta,ranges.0,ranges.1,truth.x,truth.y,truth.theta
    s,rad/s,rad/s,rad,m,m,m,m,rad
    0.0,0.0,5.0,,,,0.01,-0.02,0.003
    ...

Row k is time t_k. The inputs of row k are held over [t_k, t_k+1) (the last row's may be
blank); a sensor's columns hold its reading at t_k, blank where it was not sampled (or was
lost); the truth columns, when present, the true state at t_k. Version 1 has one step dt
(t_k = k·dt); version 2 (``# diffdrive-log 2 mode=kinematic inputs=velocity``) has a time per
row, at any intervals, and optionally the odometry's (v, ω) as the inputs.
"""

from __future__ import annotations

import csv
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from diffdrive.sensors.kernels import SENSOR_KINDS

Array = NDArray[np.float64]
VERSION = 1  #: the version of a log of one step dt (what `record` writes)
VERSION_TIMED = 2  #: a time per row, irregular; velocity inputs
VERSIONS = (VERSION, VERSION_TIMED)
MAGIC = "# diffdrive-log"
MODES = ("kinematic", "dynamic")
InputsKind = Literal["commands", "velocity"]

#: input columns and units per mode (kinematic: the commanded wheel rates after the limit;
#: dynamic: the commanded torques), and of velocity inputs (version 2: the odometry's v, ω)
INPUTS: dict[str, tuple[tuple[str, str], ...]] = {
    "kinematic": (("u_left", "rad/s"), ("u_right", "rad/s")),
    "dynamic": (("tau_right", "N m"), ("tau_left", "N m")),
    "velocity": (("v", "m/s"), ("omega", "rad/s")),
}
#: each sensor's columns and units, in SENSOR_KINDS order (ranges: one column per beam)
SENSOR_COLUMNS: dict[str, tuple[tuple[str, str], ...]] = {
    "encoders": (("v", "m/s"), ("omega", "rad/s")),
    "wheel_rates": (("left", "rad/s"), ("right", "rad/s")),
    "gyro": (("omega", "rad/s"),),
    "pose": (("x", "m"), ("y", "m"), ("theta", "rad")),
    "heading": (("theta", "rad"),),
}
#: a landmark slot's columns: ``landmarks.id0, landmarks.range0, landmarks.bearing0, …``
LANDMARK_COLUMNS = (("id", "-"), ("range", "m"), ("bearing", "rad"))
TRUTH_COLUMNS = (("x", "m"), ("y", "m"), ("theta", "rad"), ("v", "m/s"), ("omega", "rad/s"))
#: the largest magnitude of a physical reading [m, m/s, rad/s]: no wheeled robot reads a range
#: of 1000 km or a speed of 1000 km/s, and a value past it would overflow the filter's squares
READING_LIMIT = 1e6
#: the slack on an angle's [−π, π] [rad]: float32 and quaternion round trips land a few ulps out
ANGLE_SLACK = 1e-6
#: the components of each sensor that are angles
ANGLE_COMPONENTS = {"pose": (2,), "heading": (0,)}


class LogError(ValueError):
    """A log that cannot be read: one line naming the file, the column and what was
    expected (exit 2 from the CLI)."""


class LogWarning(UserWarning):
    """Readings of a log that were skipped (read as not sampled): one line naming the file, the
    column, how many and what was expected (the CLI prints it as a warning line)."""


@dataclass
class Log:
    """One recorded run.

    t (T+1,) [s]; inputs (T+1, 2) in the mode's units (NaN where blank); readings: sensor
    kind → (T+1, m) with NaN where not sampled; truth (T+1, 5) (x, y, θ, v, ω) or None.
    version 1: t_k = k·dt; version 2: t at any increasing times (dt the nominal step, or NaN),
    and ``inputs_kind`` "velocity": the inputs are the odometry's (v, ω) [m/s, rad/s].
    """

    mode: Literal["kinematic", "dynamic"]
    dt: float
    t: Array
    inputs: Array
    readings: dict[str, Array] = field(default_factory=dict)
    truth: Array | None = None
    source: str = "<memory>"
    version: int = VERSION
    inputs_kind: InputsKind = "commands"
    #: column → readings skipped when the log was read (:func:`screen_readings`)
    skipped: dict[str, int] = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return int(self.t.size - 1)

    @property
    def input_columns(self) -> tuple[tuple[str, str], ...]:
        """The inputs' (name, unit)s: the mode's commands, or (v, ω)."""
        return INPUTS["velocity" if self.inputs_kind == "velocity" else self.mode]

    def columns(self) -> list[tuple[str, str, Array]]:
        """(name, unit, values) of every column, in file order."""
        cols: list[tuple[str, str, Array]] = [("t", "s", self.t)]
        for j, (n, u) in enumerate(self.input_columns):
            cols.append((n, u, self.inputs[:, j]))
        for kind in SENSOR_KINDS:
            if kind not in self.readings:
                continue
            z = self.readings[kind]
            for j, (n, u) in enumerate(sensor_columns(kind, z.shape[1])):
                cols.append((f"{kind}.{n}", u, z[:, j]))
        if self.truth is not None:
            for j, (n, u) in enumerate(TRUTH_COLUMNS):
                cols.append((f"truth.{n}", u, self.truth[:, j]))
        return cols


def sensor_columns(kind: str, width: int) -> tuple[tuple[str, str], ...]:
    """The (name, unit) of a sensor's ``width`` columns: its fixed ones, a beam's range each
    (``ranges.0`` …), or the landmark slots' (id, range, bearing) triples (``landmarks.id0`` …)."""
    if kind == "ranges":
        return tuple((str(b), "m") for b in range(width))
    if kind == "landmarks":
        return tuple((f"{n}{s}", u) for s in range(width // 3) for n, u in LANDMARK_COLUMNS)
    return SENSOR_COLUMNS[kind]


def _cell(v: float) -> str:
    return repr(float(v)) if math.isfinite(v) else ""


def write_csv(log: Log, path: str | Path) -> Path:
    """Write ``log`` to ``path`` (version-1 CSV, floats at full precision so they round-trip
    exactly)."""
    validate(log)
    path = Path(path)
    cols = log.columns()
    with path.open("w", newline="") as fh:
        fh.write(header_line(log) + "\n")
        w = csv.writer(fh)
        w.writerow([c[0] for c in cols])
        w.writerow([c[1] for c in cols])
        data = np.column_stack([c[2] for c in cols])
        for row in data:
            w.writerow([_cell(v) for v in row])
    return path


def header_line(log: Log) -> str:
    """The CSV's line 1: ``# diffdrive-log 1 mode=… dt=…``, or version 2's
    ``# diffdrive-log 2 mode=… [dt=…] [inputs=velocity]`` (dt, the nominal step, if known)."""
    if log.version == VERSION:
        return f"{MAGIC} {VERSION} mode={log.mode} dt={log.dt!r}"
    line = f"{MAGIC} {VERSION_TIMED} mode={log.mode}"
    if math.isfinite(log.dt):
        line += f" dt={log.dt!r}"
    return line + (" inputs=velocity" if log.inputs_kind == "velocity" else "")


def _expected_unit(name: str) -> str | None:
    """The unit a column must carry; None for an unknown column."""
    if name == "t":
        return "s"
    for mode in INPUTS.values():
        for n, u in mode:
            if n == name:
                return u
    kind, _, comp = name.partition(".")
    if kind == "truth":
        return dict(TRUTH_COLUMNS).get(comp)
    if kind == "ranges":
        return "m" if comp.isdigit() else None
    if kind == "landmarks":
        base = comp.rstrip("0123456789")
        return dict(LANDMARK_COLUMNS).get(base) if base != comp else None
    return dict(SENSOR_COLUMNS.get(kind, ())).get(comp)


@dataclass(frozen=True)
class Header:
    """A log's header as a file states it (text, unchecked), and where each item is, for the
    error messages: ``at`` maps version / mode / dt / units → e.g. "line 1" or "key 'x'"."""

    version: str | None
    mode: str | None
    dt: str | None
    at: dict[str, str]
    inputs: str | None = None


@dataclass(frozen=True)
class Checked:
    """A header's checked values."""

    version: int
    mode: str
    dt: float  #: NaN: a version-2 log without a nominal step
    inputs_kind: InputsKind


def check_header(src: str, head: Header) -> Checked:
    """The header's version, mode, dt and inputs checked (every format)."""
    if head.version not in [str(v) for v in VERSIONS]:
        raise LogError(f"{src}: {head.at['version']}: log version "
                       f"{head.version if head.version is not None else '(none)'!r}, "
                       f"expected {VERSION} or {VERSION_TIMED}")
    version = int(head.version)
    mode = head.mode or ""
    if mode not in MODES:
        raise LogError(f"{src}: {head.at['mode']}: mode={mode!r}, expected kinematic or dynamic")
    at_in = head.at.get("inputs", head.at["mode"])
    if head.inputs is not None and version == VERSION:
        raise LogError(f"{src}: {at_in}: inputs={head.inputs!r} in a version-1 log, expected "
                       f"version {VERSION_TIMED} for velocity inputs")
    if head.inputs not in (None, "commands", "velocity"):
        raise LogError(f"{src}: {at_in}: inputs={head.inputs!r}, expected velocity (or none: "
                       "the mode's wheel rates or torques)")
    kind: InputsKind = "velocity" if head.inputs == "velocity" else "commands"
    if kind == "velocity" and mode != "kinematic":
        raise LogError(f"{src}: {at_in}: inputs=velocity with mode={mode}, expected "
                       "mode=kinematic (velocity inputs have no torque dynamics)")
    if head.dt is None and version == VERSION_TIMED:
        return Checked(version, mode, math.nan, kind)
    try:
        dt = float(head.dt or "")
    except ValueError:
        raise LogError(f"{src}: {head.at['dt']}: dt={head.dt!r}, expected a number of "
                       "seconds") from None
    return Checked(version, mode, dt, kind)


def build_log(src: str, head: Header, names: list[str], units: list[str],
              data: list[Array]) -> Log:
    """The checks every log format shares (the header, each column's name and unit, the
    columns a mode needs, the beams, then :func:`validate`), and the :class:`Log`.

    names, units: one per column; data: one (T+1,) float64 array per column, NaN where blank.
    """
    hd = check_header(src, head)
    mode = hd.mode
    if len(units) != len(names):
        raise LogError(f"{src}: {head.at['units']}: {len(units)} units for {len(names)} "
                       "columns")
    for n, u in zip(names, units, strict=True):
        exp = _expected_unit(n)
        if exp is None:
            raise LogError(f"{src}: column {n!r}: unknown column (docs/logs.md lists them)")
        if u.strip() != exp:
            raise LogError(f"{src}: column {n!r}: unit {u!r}, expected {exp!r}")
    col = dict(zip(names, data, strict=True))
    if len(col) < len(names):
        n = next(n for i, n in enumerate(names) if n in names[:i])
        raise LogError(f"{src}: column {n!r}: repeated, expected each column once")

    def need(n: str) -> Array:
        if n not in col:
            raise LogError(f"{src}: column {n!r}: missing (expected for mode={mode}"
                           f"{' inputs=velocity' if hd.inputs_kind == 'velocity' else ''})")
        return col[n]

    t = need("t")
    inputs = np.column_stack([need(n) for n, _ in
                              INPUTS["velocity" if hd.inputs_kind == "velocity" else mode]])
    readings: dict[str, Array] = {}
    for kind in SENSOR_KINDS:
        if kind == "ranges":
            beams = sorted(int(n.split(".")[1]) for n in col if n.startswith("ranges."))
            if beams:
                if beams != list(range(len(beams))):
                    raise LogError(f"{src}: column 'ranges.*': beams {beams}, expected "
                                   f"0 … {len(beams) - 1}")
                readings[kind] = np.column_stack([col[f"ranges.{b}"] for b in beams])
            continue
        if kind == "landmarks":
            slots = sorted(int(n.removeprefix("landmarks.id")) for n in col
                           if n.startswith("landmarks.id") and n[12:].isdigit())
            if slots:
                if slots != list(range(len(slots))):
                    raise LogError(f"{src}: column 'landmarks.id*': slots {slots}, expected "
                                   f"0 … {len(slots) - 1}")
                readings[kind] = np.column_stack(
                    [need(f"landmarks.{n}{s}") for s in slots for n, _ in LANDMARK_COLUMNS])
            continue
        comps = [f"{kind}.{n}" for n, _ in SENSOR_COLUMNS[kind]]
        if any(c in col for c in comps):
            readings[kind] = np.column_stack([need(c) for c in comps])
    truth = None
    if any(n.startswith("truth.") for n in col):
        truth = np.column_stack([need(f"truth.{n}") for n, _ in TRUTH_COLUMNS])
    log = Log(mode, hd.dt, t, inputs, readings, truth, src,  # type: ignore[arg-type]
              hd.version, hd.inputs_kind)
    return accept(log)


def accept(log: Log) -> Log:
    """A log as every reader gives it: :func:`validate` (a one-line :class:`LogError`), then
    :func:`screen_readings` (the readings that are not physical skipped and counted)."""
    validate(log)
    screen_readings(log)
    return log


def screen_readings(log: Log) -> dict[str, int]:
    """Skip the readings that are not physical, by the policy of docs/logs.md ("Readings"):
    a reading must be finite, of magnitude at most :data:`READING_LIMIT`, a range ≥ 0, an
    angle (pose θ, heading) within [−π, π] (± :data:`ANGLE_SLACK`). A reading that fails is
    set to NaN (not sampled: the filter does not use it), counted in ``log.skipped`` (column →
    count) and reported by one :class:`LogWarning` per column, naming the file, the column,
    the count, the first bad value and what was expected. Returns ``log.skipped``."""
    for kind in list(log.readings):
        z = log.readings[kind]
        for j, (n, u) in enumerate(sensor_columns(kind, z.shape[1])):
            col = z[:, j]
            if kind == "landmarks" and n.startswith("id"):
                continue  # an id not in the map is the filter's to skip and count
            with np.errstate(invalid="ignore"):
                if kind == "ranges" or (kind == "landmarks" and n.startswith("range")):
                    ok, want = (col >= 0) & (col <= READING_LIMIT), \
                        f"a range 0 … {READING_LIMIT:g} m"
                elif j in ANGLE_COMPONENTS.get(kind, ()) or (kind == "landmarks"
                                                             and n.startswith("bearing")):
                    ok, want = np.abs(col) <= math.pi + ANGLE_SLACK, "an angle within [−π, π] rad"
                else:
                    ok, want = np.abs(col) <= READING_LIMIT, \
                        f"a finite reading of magnitude ≤ {READING_LIMIT:g} {u}"
            bad = ~ok & ~np.isnan(col)
            count = int(bad.sum())
            if not count:
                continue
            if z is log.readings[kind]:  # never the caller's own array (from_arrays)
                z = log.readings[kind] = z.copy()
            first = int(np.flatnonzero(bad)[0])
            value = float(z[first, j])
            z[bad, j] = np.nan
            name = f"{kind}.{n}"
            log.skipped[name] = log.skipped.get(name, 0) + count
            warnings.warn(LogWarning(
                f"{log.source}: column {name!r}: {count} reading{'s' if count > 1 else ''} "
                f"skipped (first on row {first}: {value!r}; expected {want}); a skipped "
                "reading is read as not sampled (docs/logs.md, Readings)"), stacklevel=2)
    return log.skipped


def read_csv(path: str | Path) -> Log:
    """Read and validate a version-1 CSV log; :class:`LogError` names what is wrong."""
    path = Path(path)
    src = str(path)
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        why = exc.strerror if isinstance(exc, OSError) else "not a text file"
        raise LogError(f"{src}: cannot read the log ({why})") from None
    if not lines or not lines[0].startswith(MAGIC):
        raise LogError(f"{src}: line 1: expected the header '{MAGIC} {VERSION} mode=… dt=…' "
                       f"or '{MAGIC} {VERSION_TIMED} mode=…'")
    head = lines[0][len(MAGIC):].split()
    meta = dict(kv.split("=", 1) for kv in head[1:] if "=" in kv)
    at = {"version": "line 1", "mode": "line 1", "dt": "line 1", "units": "line 3",
          "inputs": "line 1"}
    header = Header(head[0] if head else None, meta.get("mode"), meta.get("dt"), at,
                    meta.get("inputs"))
    check_header(src, header)  # a bad header before anything else in the file
    if len(lines) < 4:
        raise LogError(f"{src}: expected a column line, a unit line and at least one row")
    names = next(csv.reader([lines[1]]))
    units = next(csv.reader([lines[2]]))
    data = np.full((len(lines) - 3, len(names)), np.nan)
    for r, row in enumerate(csv.reader(lines[3:])):
        if len(row) != len(names):
            raise LogError(f"{src}: line {r + 4}: {len(row)} cells, expected {len(names)}")
        for c, cell in enumerate(row):
            if cell.strip():
                try:
                    data[r, c] = float(cell)
                except ValueError:
                    raise LogError(f"{src}: line {r + 4}, column {names[c]!r}: {cell!r} is "
                                   "not a number") from None
    return build_log(src, header, names, units, [data[:, j] for j in range(len(names))])


def validate(log: Log) -> None:
    """Check a log's shapes and time column; :class:`LogError` with one line otherwise."""
    src, T1 = log.source, log.t.size
    if T1 < 2:
        raise LogError(f"{src}: column 't': {T1} rows, expected at least 2")
    if not np.isfinite(log.t).all():
        k = int(np.flatnonzero(~np.isfinite(log.t))[0])
        raise LogError(f"{src}: column 't', row {k}: blank or non-finite time")
    d = np.diff(log.t)
    # version 2: rows at one time (readings beyond one row's slots) are 0 s apart
    back = (d < 0) if log.version == VERSION_TIMED else (d <= 0)
    if back.any():
        k = int(np.flatnonzero(back)[0]) + 1
        raise LogError(f"{src}: column 't', row {k}: {float(log.t[k])!r} after "
                       f"{float(log.t[k - 1])!r}, expected increasing time"
                       + (" (equal times allowed)" if log.version == VERSION_TIMED else ""))
    if log.version not in VERSIONS:
        raise LogError(f"{src}: log version {log.version!r}, expected {VERSION} or "
                       f"{VERSION_TIMED}")
    if log.version == VERSION_TIMED:
        if math.isfinite(log.dt) and not log.dt > 0:
            raise LogError(f"{src}: dt={log.dt!r}, expected a positive nominal step (or none)")
    elif not (log.dt > 0 and np.allclose(d, log.dt, rtol=1e-6, atol=1e-9)):
        k = int(np.flatnonzero(~np.isclose(d, log.dt, rtol=1e-6, atol=1e-9))[0]) + 1
        raise LogError(f"{src}: column 't', row {k}: step {float(d[k - 1])!r} s, expected the "
                       f"header's dt={log.dt!r} (a version-1 log has one step; version 2 "
                       "takes any increasing times)")
    names = [n for n, _ in log.input_columns]
    if log.inputs.shape != (T1, 2):
        raise LogError(f"{src}: columns {names}: {log.inputs.shape} inputs, expected "
                       f"({T1}, 2)")
    bad = ~np.isfinite(log.inputs[:-1])
    if bad.any():
        k, j = (int(a) for a in np.argwhere(bad)[0])
        cell = float(log.inputs[k, j])
        raise LogError(f"{src}: column {names[j]!r}, row {k}: "
                       f"{'blank or NaN' if math.isnan(cell) else repr(cell)}, expected a "
                       "finite number on "
                       "every row but the last (the input held to the next row)")
    for kind, z in log.readings.items():
        if kind not in SENSOR_KINDS or z.ndim != 2 or z.shape[0] != T1:
            raise LogError(f"{src}: sensor {kind!r}: expected (rows, components) readings")
    if log.truth is not None and (log.truth.shape != (T1, 5) or
                                  not np.isfinite(log.truth[:, :3]).all()):
        raise LogError(f"{src}: columns 'truth.*': expected a pose on every row")
