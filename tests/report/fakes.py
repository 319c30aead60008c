"""Fake results folders, shaped like what ``diffdrive run`` and the studies write."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

RUN_METRICS: dict[str, Any] = {
    "status": "ok",
    "rmse_position_error_m": 0.0123456789,
    "peak_position_error_m": 1.23456,
    "final_position_error_m": 3.2e-7,
    "steps_run": 2000,
    "settling_time_s": None,
    "max_abs_torque": 12.5,
}

RUN_SCENARIO: dict[str, Any] = {
    "name": "circle-demo",
    "seed": 7,
    "robot": {"half_track": 0.2, "wheel_radius": 0.05, "mass": 10.0},
    "reference": {"kind": "circle", "radius": 2.0, "speed": 0.5},
    "controller": {"gains": {"k1": 1.0, "k2": 2.0, "k3": 0.5}, "shunting": True},
    "sensors": [{"kind": "gps", "sigma": 0.1}, {"kind": "gyro", "sigma": 0.01}],
    "t_final": 20.0,
}

SUMMARY: dict[str, Any] = {
    "runs": 120,
    "failed": 2,
    "status_counts": {"ok": 118, "diverged": 2},
    "metrics": {
        "rmse_position_error_m": {"mean": 0.0456789, "std": 0.0123456, "p5": 0.0201,
                                  "p50": 0.044444, "p95": 0.07777777, "max": 0.0999999},
        "peak_position_error_m": {"mean": 1.5, "std": 0.25, "p5": 1.1, "p50": 1.49,
                                  "p95": 1.91, "max": 2.3456789},
        "final_position_error_m": {"mean": 0.0031, "std": 0.001, "p5": 0.002, "p50": 0.003,
                                   "p95": 0.0049, "max": 0.006},
    },
    "scenario": "circle-demo",
}

TABLE_MD = """# Monte Carlo summary

| metric | mean | p95 |
|---|---:|---:|
| rms_position_error | 0.0456789 | 0.07777777 |
| peak_position_error | 1.5 | 1.91 |
"""


def png(path: Path, label: str, seed: int = 0) -> Path:
    """A small real PNG figure, made with matplotlib."""
    rng = np.random.default_rng(seed)
    fig = Figure(figsize=(3, 2), dpi=60)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.plot(np.cumsum(rng.standard_normal(50)), lw=1.5)
    ax.set_title(label)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def make_run(folder: Path, figures: tuple[str, ...] = ("path", "position_error"),
             name: str = "circle-demo") -> Path:
    """A run folder: metrics.json, scenario.json, trajectory.csv and figures/*.png."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "metrics.json").write_text(json.dumps(RUN_METRICS, indent=2))
    (folder / "scenario.json").write_text(json.dumps({**RUN_SCENARIO, "name": name}, indent=2))
    t = np.linspace(0.0, 2.0, 21)
    cols = {"t": t, "x": 2 * np.cos(t), "y": 2 * np.sin(t), "theta": t + np.pi / 2,
            "x_ref": 2 * np.cos(t), "y_ref": 2 * np.sin(t), "position_error": np.exp(-t)}
    with (folder / "trajectory.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for row in zip(*cols.values(), strict=True):
            w.writerow([repr(float(v)) for v in row])
    for i, f in enumerate(figures):
        png(folder / "figures" / f"{f}.png", f, seed=i)
    return folder


def make_study(folder: Path, n_runs_rows: int = 120) -> Path:
    """A study folder: summary.json, table.md, runs.csv, figures/, and two sub-folders (a run,
    and a study holding a run)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "summary.json").write_text(json.dumps(SUMMARY, indent=2))
    (folder / "table.md").write_text(TABLE_MD)
    with (folder / "runs.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["run", "status", "rmse_position_error_m"])
        for i in range(n_runs_rows):
            w.writerow([i, "ok", 0.01 + 1e-4 * i])
    png(folder / "figures" / "error_envelope.png", "envelope", seed=5)
    make_run(folder / "paper", figures=("path",), name="paper-circle")
    trials = folder / "pset-trials"
    trials.mkdir()
    (trials / "summary.json").write_text(json.dumps({"trial-1": {"rms": 0.1, "status": "ok"},
                                                     "trial-2": {"rms": 0.2, "status": "ok"}}))
    make_run(trials / "trial-1", figures=("errors",), name="trial-1")
    return folder


def count_figures(folder: Path) -> int:
    """PNG files the report is expected to embed (figures/ of every folder)."""
    return sum(1 for p in folder.rglob("*.png"))
