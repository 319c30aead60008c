"""Writing sweeps: sweep.csv, summary.json, findings.md, figures and the report."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from diffdrive.report import write_report
from diffdrive.sim.output import write_csv, write_json
from diffdrive.studies.sweep import Sweep, boundary
from diffdrive.studies.tables import text

SHOWN_POINTS = 40  # rows of the printed table; sweep.csv has them all


def _best(sw: Sweep) -> dict[str, Any] | None:
    vals = sw.column("value")
    if not np.isfinite(vals).any():
        return None
    return sw.rows[int(np.nanargmin(vals))]


def sweep_summary(sw: Sweep) -> dict[str, Any]:
    keys = [a.key for a in sw.axes]
    bnd = boundary(sw)
    return {"scenario": sw.spec, "axes": {a.key: list(a.values) for a in sw.axes},
            "runs_per_point": sw.runs, "seed": sw.seed, "points": len(sw.rows),
            "metric": sw.metric, "stat": sw.stat, "best": _best(sw),
            "convergence": {"definition": "status ok and settled (settling_time_s finite); "
                                          "boundary where at least 50 % of a point's runs do",
                            "by": keys[0], "range_of": keys[-1],
                            "boundary": {
                                str(v): {"lowest": b[0] if b else None,
                                         "highest": b[1] if b else None}
                                for v, b in zip(sw.axes[0].values if len(keys) > 1
                                                else ["all"], bnd, strict=True)}},
            "failed_chunks": [f.line() for f in sw.failures],
            **({"warnings": sw.warnings} if sw.warnings else {})}


def sweep_text(sw: Sweep) -> str:
    keys = [a.key for a in sw.axes]
    col = f"{sw.stat}:{sw.metric}"
    head = (f"{sw.spec}: {len(sw.rows)} points x {sw.runs} runs (seed {sw.seed}), "
            f"{col} per point\n")
    rows = [[*(r[k] for k in keys), r["runs"], r["failed"], r["converged"], r["value"]]
            for r in sw.rows[:SHOWN_POINTS]]
    out = head + text([*keys, "runs", "failed", "converged", col], rows)
    if len(sw.rows) > SHOWN_POINTS:
        out += f"... {len(sw.rows) - SHOWN_POINTS} more points in sweep.csv\n"
    best = _best(sw)
    if best is not None:
        out += ("best point: " + ", ".join(f"{k}={best[k]}" for k in keys)
                + f" ({col} = {best['value']:.6g})\n")
    for line in _boundary_lines(sw):
        out += line + "\n"
    for w in sw.warnings:
        out += f"warning: {w}\n"
    return out


def _boundary_lines(sw: Sweep) -> list[str]:
    keys = [a.key for a in sw.axes]
    bnd = boundary(sw)
    if len(keys) == 1:
        b = bnd[0]
        return [f"converges (>= 50 % of runs) for {keys[0]} in [{b[0]}, {b[1]}]" if b
                else f"no value of {keys[0]} converges in >= 50 % of runs"]
    if len(keys) != 2:
        return []
    return [f"{keys[0]}={v}: converges for {keys[1]} in [{b[0]:.4g}, {b[1]:.4g}]" if b
            else f"{keys[0]}={v}: no point converges" for v, b in
            zip(sw.axes[0].values, bnd, strict=True)]


def write_sweep(folder: Path, sw: Sweep, report: bool = True,
                figures: bool = True) -> dict[str, Any]:
    """sweep.csv, summary.json, findings.md, figures/ and report.html (runs.* is already
    there: it streams during the run; ``figures=False``: no figures, no report)."""
    from diffdrive.viz.sweep_figures import plot_band, plot_heatmap

    cols = {k: np.asarray([r[k] for r in sw.rows], dtype=object) for k in sw.rows[0]}
    write_csv(folder / "sweep.csv", cols)
    summary = sweep_summary(sw)
    write_json(folder / "summary.json", summary)
    col = f"{sw.stat}:{sw.metric}"
    if figures:
        figs = folder / "figures"
        figs.mkdir()
        title = f"{sw.spec}: {col} over {sw.runs} runs per point"
        if len(sw.axes) == 2:
            a, b = sw.axes
            plot_heatmap(a.values, b.values, sw.grid("value"), sw.grid("converged"),
                         figs / "heatmap.png", a.key, b.key, col,
                         title + "; white: 50 % of runs converge")
        elif len(sw.axes) == 1:
            a = sw.axes[0]
            stats = {k: sw.column(f"{sw.metric} {k}") for k in ("p5", "p50", "p95", "mean")}
            plot_band(a.values, stats, sw.column("converged"), figs / f"{sw.metric}.png",
                      a.key, sw.metric, title, log_x=a.log)
    best = summary["best"]
    lines = [f"# Sweep of {sw.spec}", "",
             f"{len(sw.rows)} points, {sw.runs} runs each on the same seeds (common random "
             f"numbers, seed {sw.seed}); the value of a point is {col}.", ""]
    if best is not None:
        lines.append("Best point: " + ", ".join(f"{a.key} = {best[a.key]}" for a in sw.axes)
                     + f", {col} = {best['value']:.6g}, {best['converged'] * 100:.0f} % of "
                     "runs converged.")
        lines.append("")
    if len(sw.axes) <= 2:
        lines += ["Where at least half of a point's runs converge (end ok and settle):", "",
                  f"| {sw.axes[0].key if len(sw.axes) == 2 else ''} | lowest "
                  f"{sw.axes[-1].key} | highest {sw.axes[-1].key} |", "| --- | --- | --- |"]
        for v, rng in zip(sw.axes[0].values if len(sw.axes) == 2 else ["all"], boundary(sw),
                          strict=True):
            lo, hi = rng if rng else ("none", "none")
            lines.append(f"| {v} | {lo} | {hi} |")
    if sw.failures:
        lines += ["", "Failed chunks (their runs have status 'error' in the runs file):", ""]
        lines += ["| failed chunk |", "| --- |"] + [f"| {f.line()} |" for f in sw.failures]
    (folder / "findings.md").write_text("\n".join(lines) + "\n")
    if report and figures:
        write_report(folder, title=f"Sweep: {sw.spec}")
    return {"summary": summary}

