"""Recorded logs: the versioned CSV format (docs/logs.md), the recorder, the offline filter and
smoother (:func:`estimate_log`) and the noise fit (:func:`fit_noise`)."""

from diffdrive.logs.format import Log, LogError, read_csv, validate, write_csv

__all__ = ["Log", "LogError", "read", "read_csv", "validate", "write", "write_csv"]


def read(path: str) -> Log:
    """Read a log: a version-1 CSV (``.csv``) or a ROS 2 bag folder (with a mapping)."""
    return read_csv(path)


def write(log: Log, path: str) -> object:
    """Write ``log`` as a version-1 CSV."""
    return write_csv(log, path)
