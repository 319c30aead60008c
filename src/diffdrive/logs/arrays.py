"""A log from a user's own arrays: times, inputs and readings, each sensor at its own times.

:func:`from_arrays` builds a version-2 :class:`~diffdrive.logs.format.Log` (docs/logs.md,
"Your robot's arrays"): the rows are the union of the inputs' times and every reading's, each
row's input the last one at or before it (held), each reading at its own row. The log then goes
to :func:`~diffdrive.logs.estimate.estimate_log`, :func:`~diffdrive.logs.fit.fit_noise`, or
:func:`diffdrive.logs.write` (CSV, Parquet).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numpy.typing import ArrayLike, NDArray

from diffdrive.logs.format import MODES, VERSION_TIMED, InputsKind, Log, LogError, accept

Array = NDArray[np.float64]

#: a reading: its values on the rows of ``t`` (T+1, m) NaN where not read, or (times, values)
Reading = ArrayLike | tuple[ArrayLike, ArrayLike]


def _rows(a: ArrayLike) -> Array:
    x = np.asarray(a, dtype=np.float64)
    return x[:, None] if x.ndim == 1 else x


def from_arrays(t: ArrayLike, inputs: ArrayLike, readings: Mapping[str, Reading] | None = None,
                *, mode: str = "kinematic", inputs_kind: InputsKind = "velocity",
                truth: ArrayLike | None = None, dt: float = float("nan"),
                source: str = "<arrays>") -> Log:
    """A version-2 log of the inputs (T, 2) at increasing times ``t`` (T,) [s], each held until
    the next, and ``readings``: sensor kind ("pose", "heading", "ranges", …, docs/logs.md's
    columns) → either an array on the rows of ``t`` (NaN where not read) or a pair
    (times, values) of the sensor's own times. The rows are every time that occurs; a reading
    before the first input's time is dropped (the filter starts there). ``truth`` (T, 3 or 5):
    on the rows of ``t``, only when no reading brings times of its own. ``inputs_kind``:
    "velocity" (the odometry's (v, ω) [m/s, rad/s], mode "kinematic") or "commands" (the mode's
    wheel rates or torques). ``dt``: the nominal step, if any. Raises
    :class:`~diffdrive.logs.format.LogError` (one line) on a bad array."""
    t_in = np.asarray(t, dtype=np.float64).reshape(-1)
    U = _rows(inputs)
    if U.shape != (t_in.size, 2):
        raise LogError(f"{source}: inputs: shape {U.shape}, expected ({t_in.size}, 2) (one "
                       "(left, right) or (v, ω) per time)")
    own = {k: (np.asarray(v[0], dtype=np.float64).reshape(-1), _rows(v[1]))
           for k, v in (readings or {}).items() if isinstance(v, tuple)}
    if mode not in MODES or inputs_kind not in ("commands", "velocity") or (
            inputs_kind == "velocity" and mode != "kinematic"):
        raise LogError(f"{source}: mode={mode!r}, inputs_kind={inputs_kind!r}: expected mode "
                       "kinematic or dynamic, and velocity inputs with mode kinematic")
    ok_t = t_in.size > 0 and bool(np.isfinite(t_in).all() and (np.diff(t_in) > 0).all())
    times = t_in
    if ok_t and own:
        times = np.unique(np.concatenate([t_in, *(tz[tz >= t_in[0]]
                                                  for tz, _ in own.values())]))
    if times.size > t_in.size and truth is not None:
        raise LogError(f"{source}: truth: on the rows of t, expected no reading with times of "
                       "its own (their rows have no truth)")
    # the input held at each row: the last one at or before it
    idx = np.searchsorted(t_in, times, side="right") - 1 if ok_t else np.arange(t_in.size)
    out: dict[str, Array] = {}
    for kind, val in (readings or {}).items():
        if kind in own:
            tz, z = own[kind]
            if z.shape[0] != tz.size:
                raise LogError(f"{source}: readings {kind!r}: {z.shape[0]} values for "
                               f"{tz.size} times, expected one per time")
            keep = tz >= t_in[0]
            a = np.full((times.size, z.shape[1]), np.nan)
            a[np.searchsorted(times, tz[keep])] = z[keep]
        else:
            a = _rows(val)  # type: ignore[arg-type]
            if a.shape[0] != times.size:
                raise LogError(f"{source}: readings {kind!r}: {a.shape[0]} rows, expected "
                               f"{times.size} (one per time of t)")
        out[kind] = a
    tr = None
    if truth is not None:
        tr = np.full((times.size, 5), np.nan)
        g = _rows(truth)
        tr[:, :g.shape[1]] = g
    log = Log(mode, float(dt), times, U[np.maximum(idx, 0)], out, tr, source,  # type: ignore[arg-type]
              VERSION_TIMED, inputs_kind)
    return accept(log)
