"""The log format (versions 1 and 2) as a Parquet file (the ``parquet`` extra: pyarrow): the CSV's
columns, names and values, one float64 column each, null where the CSV has a blank cell; the
CSV's header in the schema's key-value metadata (docs/logs.md)::

    diffdrive.format = "diffdrive-log"     diffdrive.version = "1"
    diffdrive.mode = "kinematic"           diffdrive.dt = "0.1"
    diffdrive.unit.t = "s"                 diffdrive.unit.u_left = "rad/s"   (one per column)

and for version 2 ``diffdrive.version = "2"``, ``diffdrive.dt`` optional (the nominal step) and
``diffdrive.inputs = "velocity"`` for the odometry's (v, ω) as the inputs.

Reading checks exactly what the CSV reader checks (:func:`~diffdrive.logs.format.build_log`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from diffdrive._extras import require
from diffdrive.logs.format import (
    VERSION,
    Header,
    Log,
    LogError,
    build_log,
    check_header,
    validate,
)

FORMAT_KEY, FORMAT_NAME = "diffdrive.format", "diffdrive-log"
VERSION_KEY, MODE_KEY, DT_KEY, UNIT_KEY = ("diffdrive.version", "diffdrive.mode",
                                           "diffdrive.dt", "diffdrive.unit.")
INPUTS_KEY = "diffdrive.inputs"


def _arrow() -> tuple[Any, Any]:
    pa = require("pyarrow", "parquet")
    return pa, require("pyarrow.parquet", "parquet")


def write_parquet(log: Log, path: str | Path) -> Path:
    """Write ``log`` to ``path`` as a Parquet log of its version (float64 values as they are, so
    the round trip is exact; a non-finite value is null, as it is a blank CSV cell)."""
    pa, pq = _arrow()
    validate(log)
    path = Path(path)
    cols = log.columns()
    meta = {FORMAT_KEY: FORMAT_NAME, VERSION_KEY: str(log.version), MODE_KEY: log.mode}
    if log.version == VERSION or np.isfinite(log.dt):
        meta[DT_KEY] = repr(float(log.dt))
    if log.inputs_kind == "velocity":
        meta[INPUTS_KEY] = "velocity"
    meta |= {UNIT_KEY + n: u for n, u, _ in cols}
    arrays = [pa.array(np.asarray(v, dtype=np.float64), type=pa.float64(),
                       mask=~np.isfinite(v)) for _, _, v in cols]
    table = pa.Table.from_arrays(arrays, names=[n for n, _, _ in cols])
    pq.write_table(table.replace_schema_metadata(meta), path)
    return path


def read_parquet(path: str | Path) -> Log:
    """Read and validate a version-1 or -2 Parquet log; :class:`LogError` names what is wrong."""
    pa, pq = _arrow()
    path = Path(path)
    src = str(path)
    try:
        path.open("rb").close()  # pyarrow's own OSError has no strerror
    except OSError as exc:
        raise LogError(f"{src}: cannot read the log ({exc.strerror})") from None
    try:
        table = pq.read_table(path)
    except (pa.ArrowException, OSError, ValueError) as exc:  # not Parquet, or a damaged file
        raise LogError(f"{src}: not a Parquet file ({str(exc).splitlines()[0]}); expected a "
                       "version-1 Parquet log (docs/logs.md)") from None
    meta = {k.decode(errors="replace"): v.decode(errors="replace")
            for k, v in (table.schema.metadata or {}).items()}
    if meta.get(FORMAT_KEY) != FORMAT_NAME:
        raise LogError(f"{src}: key {FORMAT_KEY!r} = {meta.get(FORMAT_KEY)!r} in the schema "
                       f"metadata, expected {FORMAT_NAME!r}")
    head = Header(meta.get(VERSION_KEY), meta.get(MODE_KEY), meta.get(DT_KEY),
                  {"version": f"key {VERSION_KEY!r}", "mode": f"key {MODE_KEY!r}",
                   "dt": f"key {DT_KEY!r}", "units": f"keys '{UNIT_KEY}*'",
                   "inputs": f"key {INPUTS_KEY!r}"}, meta.get(INPUTS_KEY))
    check_header(src, head)  # a bad header before the columns
    names = [str(n) for n in table.column_names]
    units = []
    for n in names:
        if UNIT_KEY + n not in meta:
            raise LogError(f"{src}: column {n!r}: key {UNIT_KEY + n!r} missing in the schema "
                           "metadata, expected its unit")
        units.append(meta[UNIT_KEY + n])
    data = []
    for n, col in zip(names, table.columns, strict=True):
        if not (pa.types.is_floating(col.type) or pa.types.is_integer(col.type)):
            raise LogError(f"{src}: column {n!r}: type {col.type}, expected float64")
        # null → NaN: the blank cell of the CSV
        data.append(np.asarray(col.cast(pa.float64()).to_numpy(zero_copy_only=False),
                               dtype=np.float64))
    return build_log(src, head, names, units, data)
