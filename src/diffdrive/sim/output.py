"""Writing results: all into a temporary folder, then one rename into place.

A reader never sees half-written results: the folder appears complete or not at all, and an
existing one is replaced only when asked to.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import shutil
import socket
import tempfile
import time
import unicodedata
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray


class OutputExistsError(FileExistsError):
    """The output folder exists and overwriting was not asked for."""


def _clean(obj: Any) -> Any:
    """JSON-ready: numpy scalars to Python, non-finite floats to None."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


json_ready = _clean  # for callers that print JSON themselves (the CLI's --json)


def write_json(path: Path, data: Any) -> None:
    path.write_text(json.dumps(_clean(data), indent=2, sort_keys=False) + "\n")


def write_csv(path: Path, columns: dict[str, NDArray[Any]]) -> None:
    """One column per key; floats written with repr precision so they round-trip exactly."""
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(list(columns))
        write_csv_rows(w, columns)


def write_csv_rows(writer: Any, columns: dict[str, NDArray[Any]]) -> None:
    """The rows of ``columns`` (no header) to a ``csv.writer``, as :func:`write_csv` writes them;
    for files written a block of rows at a time."""
    cols = [np.asarray(c) for c in columns.values()]
    for row in zip(*cols, strict=True):
        writer.writerow([_cell(v) for v in row])


def _cell(v: Any) -> Any:
    """Floats at full precision; a non-finite value is an empty cell, never 'nan'."""
    if isinstance(v, float | np.floating):
        return repr(float(v)) if math.isfinite(v) else ""
    return v


#: the longest folder name :func:`safe_name` gives (a file name's limit is 255 bytes; the
#: timestamp and suffixes the CLI adds need room)
NAME_CHARS = 120


def safe_name(name: str) -> str:
    """``name`` (a scenario's) as one folder name that stays where it is put: separators
    (``/``, ``\\``), control characters and NUL become ``_``, a run of dots becomes one dot,
    leading and trailing dots and spaces go (so no ``..``, no hidden or absolute name), at most
    :data:`NAME_CHARS` characters; "scenario" if nothing is left."""
    out = "".join("_" if c in "/\\" or unicodedata.category(c).startswith("C") else c
                  for c in name)
    out = re.sub(r"\.{2,}", ".", out).strip(" .")[:NAME_CHARS].rstrip(" .")
    return out or "scenario"


# Folders this process has claimed (see claim_output), released when their results are in place.
_CLAIMS: dict[Path, Path] = {}


def _lock_path(out: Path) -> Path:
    return out.parent / f".{out.name}.claim"


def _stale(lock: Path) -> bool:
    """A claim left by a process of this host that no longer runs (killed, not cleaned up)."""
    try:
        host, pid = lock.read_text().split()
        if host != socket.gethostname():
            return False
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except (OSError, ValueError):
        return False
    return False


def claim_output(out: Path, overwrite: bool = False, unique: bool = False,
                 wait: bool = False) -> Path:
    """Reserve the results folder ``out`` for this process, atomically, before any work.

    The claim is a lock file ``.<name>.claim`` beside ``out``, created with O_EXCL, so of two
    runs started at once exactly one gets a name. ``unique`` (default folder names) tries
    ``out``, ``out-2``, ``out-3``, … and returns the first free one; otherwise a folder that
    exists (unless ``overwrite``) or is claimed by a live run raises :class:`OutputExistsError`.
    With ``overwrite``, a folder another run holds is not an error: this run goes ahead
    unclaimed, and :func:`atomic_output` waits for the claim (``wait``) only to rename its
    complete results into place, after the other run's.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    for i in range(1, 10_000):
        cand = out if i == 1 else out.with_name(f"{out.name}-{i}")
        if cand.exists() and not overwrite:
            if unique:
                continue
            raise OutputExistsError(str(cand))
        lock = _lock_path(cand)
        while True:
            try:
                fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                if _stale(lock):
                    lock.unlink(missing_ok=True)
                    continue
                if wait:
                    time.sleep(0.1)
                    continue
                fd = -1
            break
        if fd < 0:
            if unique:
                continue
            if overwrite:
                return cand
            raise OutputExistsError(f"{cand}: in use by another run")
        with os.fdopen(fd, "w") as fh:
            fh.write(f"{socket.gethostname()} {os.getpid()}\n")
        if cand.exists() and not overwrite:  # finished by another run since the first check
            lock.unlink(missing_ok=True)
            if unique:
                continue
            raise OutputExistsError(str(cand))
        _CLAIMS[cand.resolve()] = lock
        return cand
    raise OutputExistsError(f"{out}: no free name")


def release_claim(out: Path | None = None) -> None:
    """Drop this process's claim on ``out`` (every claim when None)."""
    keys = list(_CLAIMS) if out is None else [Path(out).resolve()]
    for k in keys:
        lock = _CLAIMS.pop(k, None)
        if lock is not None:
            lock.unlink(missing_ok=True)


#: an interrupt (Ctrl-C, SIGTERM, SIGHUP) the CLI received: raised in the main thread where the
#: run is, but numba's compiler runs Python callbacks from C, and an exception raised inside one
#: is printed and dropped; atomic_output raises it again before it commits, so an interrupted
#: run never writes its results
_PENDING_STOP: list[BaseException] = []


def note_stop(exc: BaseException) -> None:
    """Record an interrupt that is being raised (:data:`_PENDING_STOP`)."""
    _PENDING_STOP[:] = [exc]


def clear_pending_stop() -> None:
    """Forget a recorded interrupt (it ended the command)."""
    _PENDING_STOP.clear()


def raise_pending_stop() -> None:
    """Raise a recorded interrupt that did not end the run (it landed where it was dropped)."""
    if _PENDING_STOP:
        exc = _PENDING_STOP.pop()
        raise exc


@contextmanager
def atomic_output(out: Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary folder beside ``out``; on success it replaces ``out`` in one rename.

    On any exception (Ctrl-C included) the temporary folder is removed and ``out`` is untouched.
    """
    out = Path(out)
    if out.resolve() not in _CLAIMS:
        claim_output(out, overwrite)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp's 0700 would outlive the rename
    try:
        yield tmp
        raise_pending_stop()
        if out.resolve() not in _CLAIMS:  # --overwrite of a folder another run held
            claim_output(out, overwrite=True, wait=True)
        if out.exists():
            old = out.with_name(f".{out.name}.old-{os.getpid()}")
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException as exc:
        if _PENDING_STOP and _PENDING_STOP[0] is exc:  # it ended the run: nothing pending
            _PENDING_STOP.clear()
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        release_claim(out)


@contextmanager
def atomic_file(out: Path, overwrite: bool = False) -> Iterator[Path]:
    """:func:`atomic_output` for one file: yield a temporary path beside ``out``, renamed onto
    it on success, removed on any exception; the claim as for a folder."""
    out = Path(out)
    if out.resolve() not in _CLAIMS:
        claim_output(out, overwrite)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    try:
        yield tmp
        if out.resolve() not in _CLAIMS:
            claim_output(out, overwrite=True, wait=True)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
        release_claim(out)


def write_run(folder: Path, metrics: dict[str, Any],
              trajectory: dict[str, NDArray[Any]] | None, scenario: dict[str, Any],
              figures: Callable[[Path], Any] | None = None) -> None:
    """The files of one run: metrics.json, trajectory.csv (unless it was streamed already),
    scenario.json and figures/."""
    write_json(folder / "metrics.json", metrics)
    if trajectory is not None:
        write_csv(folder / "trajectory.csv", trajectory)
    write_json(folder / "scenario.json", scenario)
    if figures is not None:
        figures(folder / "figures")
