"""Writing results: all into a temporary folder, then one rename into place.

A reader never sees half-written results: the folder appears complete or not at all, and an
existing one is replaced only when asked to.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import tempfile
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
    names = list(columns)
    cols = [np.asarray(columns[n]) for n in names]
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(names)
        for row in zip(*cols, strict=True):
            w.writerow([_cell(v) for v in row])


def _cell(v: Any) -> Any:
    """Floats at full precision; a non-finite value is an empty cell, never 'nan'."""
    if isinstance(v, float | np.floating):
        return repr(float(v)) if math.isfinite(v) else ""
    return v


@contextmanager
def atomic_output(out: Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary folder beside ``out``; on success it replaces ``out`` in one rename.

    On any exception (Ctrl-C included) the temporary folder is removed and ``out`` is untouched.
    """
    out = Path(out)
    if out.exists() and not overwrite:
        raise OutputExistsError(str(out))
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp's 0700 would outlive the rename
    try:
        yield tmp
        if out.exists():
            old = out.with_name(f".{out.name}.old-{os.getpid()}")
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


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
