"""Writing a tuning: trials.csv, best.toml, summary.json, findings.md, figures, the report."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from diffdrive.report import write_report
from diffdrive.sim.output import write_csv, write_json
from diffdrive.studies.tune import Tune, pareto_mask


def tune_summary(tn: Tune) -> dict[str, Any]:
    states: dict[str, int] = {}
    for r in tn.trials:
        states[r["state"]] = states.get(r["state"], 0) + 1
    return {"scenario": tn.spec, "objective": tn.objective, "sampler": tn.sampler,
            "trials": len(tn.trials), "trial_states": states, "ran_now": tn.ran,
            "resumed": tn.resumed,
            "runs_per_trial": tn.runs, "seed": tn.seed, "held_out_runs": tn.holdout_runs,
            "params": {p.key: {"lo": p.lo, "hi": p.hi, "log": p.log} for p in tn.params},
            "best": tn.best, "best_value": tn.best_value,
            "check": {"scenario_gains": tn.baseline, "best_gains": tn.held_out},
            "importances": tn.importances,
            **({"warnings": tn.warnings} if tn.warnings else {})}


def tune_text(tn: Tune) -> str:
    b, h = tn.baseline, tn.held_out
    lines = [f"{tn.spec}: {tn.ran + tn.resumed} trials ({tn.ran} run now, "
             f"{tn.resumed} resumed), {tn.sampler}, objective {tn.objective}",
             "best gains: " + ", ".join(f"{k}={v:.6g}" for k, v in tn.best.items()),
             f"tuning seeds ({tn.runs} runs):    best {h['tuning']:.6g}, "
             f"scenario's gains {b['tuning']:.6g}"]
    if tn.holdout_runs:
        lines.append(f"held-out seeds ({tn.holdout_runs} runs): best {h['held_out']:.6g}, "
                     f"scenario's gains {b['held_out']:.6g}"
                     + ("  (best is lower)" if h["held_out"] < b["held_out"] else
                        "  (best is NOT lower)"))
    if tn.importances:
        lines.append("importances: " + ", ".join(f"{k} {v:.2f}"
                                                 for k, v in tn.importances.items()))
    lines += [f"warning: {w}" for w in tn.warnings]
    return "\n".join(lines) + "\n"


def write_tune(folder: Path, tn: Tune, report: bool = True,
               figures: bool = True) -> dict[str, Any]:
    """trials.csv, best.toml, summary.json, findings.md, pareto.csv (two terms), figures/ and
    report.html (``figures=False``: no figures, no report)."""
    from diffdrive.viz.sweep_figures import plot_history, plot_importances, plot_pareto

    cols = {k: np.asarray([r.get(k, np.nan) for r in tn.trials], dtype=object)
            for k in dict.fromkeys(k for r in tn.trials for k in r)}
    write_csv(folder / "trials.csv", cols)
    (folder / "best.toml").write_text(tn.best_toml)
    summary = tune_summary(tn)
    write_json(folder / "summary.json", summary)
    figs = folder / "figures"
    if figures:
        figs.mkdir()
    values = np.array([r["value"] if r["state"] == "complete" else np.nan for r in tn.trials],
                      float)
    if figures:
        plot_history(values, figs / "history.png", f"{tn.spec}: {tn.objective}",
                     baseline=tn.baseline["tuning"])
    if tn.importances and figures:
        plot_importances(tn.importances, figs / "importances.png",
                         "parameter importances")
    if len(tn.terms) >= 2:
        a = np.array([r.get(tn.terms[0], np.nan) for r in tn.trials], float)
        b = np.array([r.get(tn.terms[1], np.nan) for r in tn.trials], float)
        ok = values == values  # complete trials only
        a, b = np.where(ok, a, np.nan), np.where(ok, b, np.nan)
        front = pareto_mask(a, b)
        if front.any():
            if figures:
                plot_pareto(a, b, front, figs / "pareto.png", tn.terms[0], tn.terms[1],
                            "trials and their Pareto front")
            write_csv(folder / "pareto.csv", {k: v[front] for k, v in cols.items()})
    h, b0 = tn.held_out, tn.baseline
    lines = [f"# Tuning {tn.spec}", "", f"Objective `{tn.objective}`, {len(tn.trials)} trials "
             f"({tn.sampler}), {tn.runs} runs per trial on the same seeds.", "",
             "Best gains: " + ", ".join(f"{k} = {v:.6g}" for k, v in tn.best.items())
             + " (written as best.toml).", "",
             "| objective | best gains | scenario's gains |", "| --- | --- | --- |",
             f"| tuning seeds ({tn.runs} runs) | {h['tuning']:.6g} | {b0['tuning']:.6g} |"]
    if tn.holdout_runs:
        lines.append(f"| held-out seeds ({tn.holdout_runs} runs) | {h['held_out']:.6g} | "
                     f"{b0['held_out']:.6g} |")
    (folder / "findings.md").write_text("\n".join(lines) + "\n")
    if report and figures:
        write_report(folder, title=f"Tuning: {tn.spec}")
    return {"summary": summary}
