"""A log from a user's own arrays: times, inputs and readings, each sensor at its own times.

:func:`from_arrays` builds a version-2 :class:`~diffdrive.logs.format.Log` (docs/logs.md,
"Your robot's arrays"): the rows are the union of the inputs' times and every reading's, each
row's input the last one at or before it (held), each reading at its own row. Landmark
range-bearing readings, several at one time, are laid out in the rows' slots
(:func:`landmark_slots`). The log then goes to :func:`~diffdrive.logs.estimate.estimate_log`,
:func:`~diffdrive.logs.fit.fit_noise`, or :func:`diffdrive.logs.write` (CSV, Parquet).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np
from numpy.typing import ArrayLike, NDArray

from diffdrive.logs.format import (
    MODES,
    VERSION_TIMED,
    InputsKind,
    Log,
    LogError,
    accept,
    validate,
)
from diffdrive.sensors.kernels import LANDMARK_SLOTS

Array = NDArray[np.float64]

#: a reading: its values on the rows of ``t`` (T+1, m) NaN where not read, or (times, values)
Reading = ArrayLike | tuple[ArrayLike, ArrayLike]

#: the landmark sensor's kind; its readings as (times, values) are (id, range, bearing) each
LANDMARKS = "landmarks"


def _rows(a: ArrayLike) -> Array:
    x = np.asarray(a, dtype=np.float64)
    return x[:, None] if x.ndim == 1 else x


def landmark_slots(tz: ArrayLike, z: ArrayLike, slots: int = LANDMARK_SLOTS,
                   source: str = "<arrays>") -> tuple[Array, Array]:
    """Landmark readings, one per time of ``tz`` (m,) [s] with ``z`` (m, 3) its (landmark id,
    range [m], bearing [rad]), laid out in rows of ``slots`` slots: returns (row times (r,),
    rows (r, 3·slots)), slot s in columns 3s, 3s+1, 3s+2 (id, range, bearing), NaN in unused
    slots. The readings of one time fill one row's slots in their given order; more than
    ``slots`` at one time go on in further rows at the same time (an interval of 0 s). The
    rows are in time order; the readings need not be (a stable sort keeps the order of those
    at one time). Raises :class:`LogError` on a bad shape or a non-finite time."""
    t = np.asarray(tz, dtype=np.float64).reshape(-1)
    v = _rows(z)
    if v.shape != (t.size, 3):
        raise LogError(f"{source}: readings {LANDMARKS!r}: shape {v.shape} for {t.size} "
                       "times, expected (times, 3): (id, range, bearing) per reading")
    if not np.isfinite(t).all():
        k = int(np.flatnonzero(~np.isfinite(t))[0])
        raise LogError(f"{source}: readings {LANDMARKS!r}: reading {k}: time {float(t[k])!r}, "
                       "expected a finite time")
    order = np.argsort(t, kind="stable")
    t, v = t[order], v[order]
    new_time = np.r_[True, t[1:] != t[:-1]] if t.size else np.zeros(0, dtype=bool)
    first = np.flatnonzero(new_time)  # each time's first reading
    rank = np.arange(t.size) - np.repeat(first, np.diff(np.r_[first, t.size]))
    row = np.cumsum(new_time | (rank % slots == 0)) - 1  # a new row per time, per full row
    n = int(row[-1]) + 1 if t.size else 0
    times, out = np.empty(n), np.full((n, 3 * slots), np.nan)
    times[row] = t
    for j in range(3):
        out[row, 3 * (rank % slots) + j] = v[:, j]
    return times, out


def from_arrays(t: ArrayLike, inputs: ArrayLike, readings: Mapping[str, Reading] | None = None,
                *, mode: str = "kinematic", inputs_kind: InputsKind = "velocity",
                truth: ArrayLike | Callable[[Array], ArrayLike] | None = None,
                dt: float = float("nan"),
                source: str = "<arrays>") -> Log:
    """A version-2 log of the inputs (T, 2) at increasing times ``t`` (T,) [s], each held until
    the next, and ``readings``: sensor kind ("pose", "heading", "ranges", "landmarks", …,
    docs/logs.md's columns) → either an array on the rows of ``t`` (NaN where not read) or a
    pair (times, values) of the sensor's own times. The rows are every time that occurs; a
    reading before the first input's time is dropped (the filter starts there). Landmark
    readings as a pair are (times (m,), (m, 3) of (id, range, bearing)), several at one time
    allowed: :func:`landmark_slots` lays them out, more than LANDMARK_SLOTS at one time in
    further rows of that time. ``truth``: (T, 3 or 5) (x, y, θ[, v, ω]) on the rows of
    ``t``, only when no reading brings times of its own; or a function of the rows' times
    (rows,) → (rows, 3 or 5), e.g. a motion-capture series interpolated, evaluated at every
    row (for scoring only: no filter reads it). ``inputs_kind``: "velocity" (the odometry's (v, ω)
    [m/s, rad/s], mode "kinematic") or "commands" (the mode's wheel rates or torques). ``dt``:
    the nominal step, if any. Raises :class:`~diffdrive.logs.format.LogError` (one line) on a
    bad array."""
    t_in = np.asarray(t, dtype=np.float64).reshape(-1)
    U = _rows(inputs)
    if U.shape != (t_in.size, 2):
        raise LogError(f"{source}: inputs: shape {U.shape}, expected ({t_in.size}, 2) (one "
                       "(left, right) or (v, ω) per time)")
    if mode not in MODES or inputs_kind not in ("commands", "velocity") or (
            inputs_kind == "velocity" and mode != "kinematic"):
        raise LogError(f"{source}: mode={mode!r}, inputs_kind={inputs_kind!r}: expected mode "
                       "kinematic or dynamic, and velocity inputs with mode kinematic")
    if not (t_in.size > 0 and np.isfinite(t_in).all() and (np.diff(t_in) > 0).all()):
        validate(Log(mode, float(dt), t_in, U, {}, None, source,  # type: ignore[arg-type]
                     VERSION_TIMED, inputs_kind))  # the time column's own message
    own = {k: (np.asarray(v[0], dtype=np.float64).reshape(-1), _rows(v[1]))
           for k, v in (readings or {}).items() if isinstance(v, tuple)}
    for kind, (tz, z) in own.items():
        if kind != LANDMARKS and z.shape[0] != tz.size:
            raise LogError(f"{source}: readings {kind!r}: {z.shape[0]} values for "
                           f"{tz.size} times, expected one per time")
    lm_t = lm_z = None
    if LANDMARKS in own:
        tz, z = own[LANDMARKS]
        if z.shape[0] == tz.size:
            keep = tz >= t_in[0]
            tz, z = tz[keep], z[keep]
        lm_t, lm_z = landmark_slots(tz, z, source=source)
    base = np.unique(np.concatenate([t_in, *(tz[tz >= t_in[0]] for k, (tz, _) in own.items()
                                             if k != LANDMARKS),
                                     *(() if lm_t is None else (lm_t,))]))
    # rows per time: one, or as many as the landmark readings of that time fill
    per = np.ones(base.size, dtype=np.int64)
    lm_at = lm_rank = None
    if lm_t is not None:
        u, first, count = np.unique(lm_t, return_index=True, return_counts=True)
        per[np.searchsorted(base, u)] = count
        lm_at = np.searchsorted(base, lm_t)
        lm_rank = np.arange(lm_t.size) - np.repeat(first, count)
    times = np.repeat(base, per)
    first_row = np.cumsum(per) - per  # the first row of each base time
    if times.size > t_in.size and truth is not None and not callable(truth):
        raise LogError(f"{source}: truth: on the rows of t, expected no reading with times of "
                       "its own (their rows have no truth)")
    # the input held at each row: the last one at or before it
    idx = np.searchsorted(t_in, times, side="right") - 1
    out: dict[str, Array] = {}
    for kind, val in (readings or {}).items():
        if kind == LANDMARKS and lm_z is not None and lm_at is not None \
                and lm_rank is not None:
            a = np.full((times.size, lm_z.shape[1]), np.nan)
            a[first_row[lm_at] + lm_rank] = lm_z
        elif kind in own:
            tz, z = own[kind]
            keep = tz >= t_in[0]
            a = np.full((times.size, z.shape[1]), np.nan)
            a[first_row[np.searchsorted(base, tz[keep])]] = z[keep]
        else:
            a = _rows(val)  # type: ignore[arg-type]
            if a.shape[0] != times.size:
                raise LogError(f"{source}: readings {kind!r}: {a.shape[0]} rows, expected "
                               f"{times.size} (one per time of t)")
        out[kind] = a
    tr = None
    if truth is not None:
        tr = np.full((times.size, 5), np.nan)
        g = _rows(truth(times) if callable(truth) else truth)
        if g.ndim != 2 or g.shape[0] != times.size or g.shape[1] not in (3, 5):
            raise LogError(f"{source}: truth: shape {g.shape}, expected ({times.size}, 3) or "
                           f"({times.size}, 5): (x, y, θ[, v, ω]) per row")
        tr[:, :g.shape[1]] = g
    log = Log(mode, float(dt), times, U[np.maximum(idx, 0)], out, tr, source,  # type: ignore[arg-type]
              VERSION_TIMED, inputs_kind)
    return accept(log)
