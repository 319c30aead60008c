"""Recorded logs: the versioned format (docs/logs.md) as CSV or Parquet, ROS 2 bags, the
recorder, the offline filter and smoother (:func:`estimate_log`) and the noise fit
(:func:`fit_noise`)."""

from pathlib import Path

from diffdrive.logs.arrays import from_arrays
from diffdrive.logs.format import Log, LogError, read_csv, validate, write_csv

__all__ = ["Log", "LogError", "from_arrays", "read", "read_csv", "validate", "write",
           "write_csv"]

PARQUET_SUFFIX = ".parquet"


def read(path: str | Path, mapping: str | None = None) -> Log:
    """Read a log (version 1 or 2): a Parquet file (``.parquet``,
    :mod:`diffdrive.logs.parquet`), a CSV file (any other file), or a ROS 2 bag folder (with
    its topic mapping, default the bag's diffdrive.toml; :mod:`diffdrive.logs.bag`). All
    three go through the same checks (:func:`~diffdrive.logs.format.build_log`,
    :func:`validate`)."""
    if Path(path).is_dir():
        from diffdrive.logs.bag import read_bag

        return read_bag(path, mapping)
    if mapping is not None:
        raise LogError(f"{path}: --mapping is for ROS 2 bag folders, expected a bag folder")
    if Path(path).suffix.lower() == PARQUET_SUFFIX:
        from diffdrive.logs.parquet import read_parquet

        return read_parquet(path)
    return read_csv(path)


def write(log: Log, path: str | Path) -> Path:
    """Write ``log`` (of its version) as a Parquet file if ``path`` ends in ``.parquet``, else
    as a CSV."""
    if Path(path).suffix.lower() == PARQUET_SUFFIX:
        from diffdrive.logs.parquet import write_parquet

        return write_parquet(log, path)
    return write_csv(log, path)
