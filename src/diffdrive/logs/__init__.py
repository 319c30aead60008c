"""Recorded logs: the versioned CSV format (docs/logs.md), the recorder, the offline filter and
smoother (:func:`estimate_log`) and the noise fit (:func:`fit_noise`)."""

from diffdrive.logs.format import Log, LogError, read_csv, validate, write_csv

__all__ = ["Log", "LogError", "read", "read_csv", "validate", "write", "write_csv"]


def read(path: str, mapping: str | None = None) -> Log:
    """Read a log: a version-1 CSV file, or a ROS 2 bag folder (with its topic mapping,
    default the bag's diffdrive.toml; :mod:`diffdrive.logs.bag`)."""
    from pathlib import Path

    if Path(path).is_dir():
        from diffdrive.logs.bag import read_bag

        return read_bag(path, mapping)
    if mapping is not None:
        raise LogError(f"{path}: --mapping is for ROS 2 bag folders, expected a bag folder")
    return read_csv(path)


def write(log: Log, path: str) -> object:
    """Write ``log`` as a version-1 CSV."""
    return write_csv(log, path)
