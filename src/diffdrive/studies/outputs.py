"""Writing study results: summary.json, tables, figures, report."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from diffdrive.report import write_report
from diffdrive.report.fmt import (
    FEW_PAIRS_NOTE,
    few_pairs,
    fmt_p,
    fmt_quantity,
    pairs_cell,
    quantity,
)
from diffdrive.sim.output import json_ready, write_csv, write_json
from diffdrive.studies.compare import Variant, disturbances, paired_table, table_rows
from diffdrive.studies.montecarlo import MonteCarlo, identical_warning
from diffdrive.studies.tables import text, write_table

SUMMARY_METRICS = ("final_position_error_m", "rmse_position_error_m", "max_abs_v_cmd",
                   "max_abs_torque", "settling_time_s")


def montecarlo_text(mc: MonteCarlo) -> str:
    s = mc.summary
    head = (f"{s['scenario']}: {s['runs']} runs from seed {s['seed']}, {s['failed']} failed "
            f"{s['status_counts']}\n")
    if s.get("engine_reason"):
        head += f"  engine: {s['engine']} ({s['engine_reason']})\n"
    for w in s.get("warnings", []):
        head += f"  warning: {w}\n"
    bad = s["metrics"].get("estimator_inconsistent")
    if bad and bad["mean"] > 0:
        head += (f"  warning: the estimator is inconsistent in {bad['mean'] * 100:.0f} % of "
                 "the runs (NEES or gate rejections beyond their bounds, docs/step.md)\n")
    if "consistency" in s:
        for key in ("nees", "nis"):
            d = s["consistency"][key]
            head += (f"  mean {key.upper()} {d['mean']:.3f} ({d['dof']} dof), 95 % band "
                     f"[{d['band_95'][0]:.3f}, {d['band_95'][1]:.3f}], "
                     f"{d['steps_inside'] * 100:.0f} % of steps inside\n")
    for name, counts in s.get("categories", {}).items():  # the fault detector's findings
        head += f"  {name}: " + ", ".join(f"{n} {label}" for label, n in counts.items()) + "\n"
    rows = [[m, *(s["metrics"][m][k] for k in ("mean", "std", "p5", "p50", "p95", "max"))]
            for m in SUMMARY_METRICS + tuple(k for k in s["metrics"]
                                             if "estimation" in k or k.startswith("fault_"))
            if m in s["metrics"]]
    return head + text(["metric", "mean", "std", "p5", "p50", "p95", "max"], rows)


def write_montecarlo(folder: Path, mc: MonteCarlo, report: bool = True,
                     figures: bool = True) -> None:
    """summary.json, runs.csv, scenario.json, figures/ (spaghetti, envelope) and the report
    (``figures=False``: neither of the last two)."""
    from diffdrive.viz.study_figures import plot_envelopes, plot_spaghetti

    r = mc.result
    write_json(folder / "summary.json", mc.summary)
    write_csv(folder / "runs.csv", mc.runs_table())
    write_json(folder / "scenario.json", r.scenario.model_dump(mode="json"))
    if not figures:
        return
    figs = folder / "figures"
    figs.mkdir()
    if len(r.kept):  # none with --keep 0, or when the head chunk failed
        plot_spaghetti(r.trajectories, figs / "spaghetti.png",
                       f"{r.scenario.name}: {len(r.kept)} of {r.n} runs",
                       walls=r.extras.get("walls"))
    if "envelope" in r.extras:  # absent only when the head chunk failed
        plot_envelopes({r.scenario.name: (r.extras["t"], r.extras["envelope"])},
                       figs / "error_envelope.png")
    if "consistency" in r.extras:
        write_consistency_figure(figs / "consistency.png", r.extras["t"], mc.summary,
                                 r.extras["consistency"])
    if report:
        write_report(folder, title=f"Monte Carlo: {r.scenario.name}")


def write_consistency_figure(path: Path, t: Any, summary: dict[str, Any],
                             c: dict[str, Any]) -> None:
    """Run-averaged NEES and NIS against t with their χ² 95 % bands."""
    from diffdrive.viz.study_figures import plot_consistency

    cs = summary["consistency"]
    # the NIS is the primary pose-filter sensor's: the pose sensor, else the ranges or heading
    nis = f"NIS ({c.get('nis_sensor', 'pose')}, {c['nis_dof']} dof)"
    plot_consistency(t, {"NEES (pose, 3 dof)": c["nees_avg"], nis: c["nis_avg"]},
                     {"NEES (pose, 3 dof)": tuple(cs["nees"]["band_95"]),
                      nis: tuple(cs["nis"]["band_95"])}, path,
                     f"consistency over {cs['runs']} runs")


PAIRED_COLUMNS = ("variant", "metric", "n", "mean_diff", "ci95_lo", "ci95_hi", "relative",
                  "wins", "losses", "ties", "p_value", "ci95_unpaired_lo", "ci95_unpaired_hi",
                  "n_dropped")


def paired_columns(paired: dict[str, Any]) -> dict[str, Any]:
    """The paired rows as the columns of ``paired.csv`` (the CIs split into lo and hi)."""
    flat = [{**r, "ci95_lo": r["ci95"][0], "ci95_hi": r["ci95"][1],
             "ci95_unpaired_lo": r["ci95_unpaired"][0],
             "ci95_unpaired_hi": r["ci95_unpaired"][1]} for r in paired["rows"]]
    return {c: np.asarray([r[c] for r in flat], dtype=object) for c in PAIRED_COLUMNS}


def compare_text(results: Sequence[tuple[Variant, MonteCarlo]], baseline: int = 0) -> str:
    """The paired differences first (by how much, how often, how sure), then the means."""
    header, rows = table_rows(results)
    keep = [0, 1, 2] + [i for i, h in enumerate(header) if h.endswith("mean")]
    out = ""
    if len(results) > 1:
        p = paired_table(results, baseline)
        out += (f"paired against {p['baseline']} ({p['difference']}; CI: {p['ci']}; "
                f"p: {p['test']})\n")
        prows = []
        for r in p["rows"]:
            q = quantity(r["metric"])
            lo, hi = r["ci95"]
            prows.append([r["variant"], q.label, pairs_cell(r),
                          fmt_quantity(r["mean_diff"], q.unit),
                          f"{fmt_quantity(lo, q.unit)} to {fmt_quantity(hi, q.unit)}",
                          f"{r['wins']}/{r['losses']}/{r['ties']}", fmt_p(r["p_value"])])
        out += text(["variant", "metric", "pairs", "mean diff", "95 % CI", "lower/higher/tied",
                     "p"], prows)
        if any(few_pairs(r) for r in p["rows"]):
            out += FEW_PAIRS_NOTE + "\n"
        out += "\n"
    out += text([header[i] for i in keep], [[row[i] for i in keep] for row in rows])
    for v, mc in results:  # as montecarlo says it: a variant off the compiled loop, and why
        if mc.summary.get("engine_reason"):
            out += (f"\n{v.label}: engine {mc.summary['engine']} "
                    f"({mc.summary['engine_reason']})")
    if all(mc.summary.get("warnings") for _, mc in results):  # every variant: no noise
        mc0 = results[0][1]
        out += "\nwarning: " + identical_warning(mc0.summary["scenario"], mc0.summary["runs"],
                                                 "runs of each variant")
    return out


def write_compare(folder: Path, results: Sequence[tuple[Variant, MonteCarlo]],
                  spec: str, report: bool = True, baseline: int = 0,
                  figures: bool = True) -> dict[str, Any]:
    """Per-variant runs.csv (variants/<slug>/), the paired differences against the baseline
    (paired.csv, and in summary.json), the side-by-side table (CSV and Markdown), overlaid
    figures and the report (``figures=False``: neither). Returns the numbers for
    ``--json``."""
    from diffdrive.viz.study_figures import (
        plot_envelopes,
        plot_overlaid_paths,
        plot_overlaid_series,
    )

    header, rows = table_rows(results)
    write_table(folder, "table", header, rows)
    slugs: list[str] = []
    for v, mc in results:
        slug = v.slug if v.slug not in slugs else f"{v.slug}-{len(slugs)}"  # never overwrite
        slugs.append(slug)
        sub = folder / "variants" / slug
        sub.mkdir(parents=True)
        write_csv(sub / "runs.csv", mc.runs_table())
    doc: dict[str, Any] = {
        "scenario": spec, "baseline": results[baseline][0].label,
        "disturbances": disturbances(results[0][0].scenario),
        "variants": {v.label: {"overrides": v.overrides, "runs_csv": f"variants/{slug}/runs.csv",
                               **mc.summary} for (v, mc), slug in zip(results, slugs,
                                                                       strict=True)}}
    if len(results) > 1:
        doc["paired"] = paired_table(results, baseline)
        write_csv(folder / "paired.csv", paired_columns(doc["paired"]))
    write_json(folder / "summary.json", doc)
    write_json(folder / "scenario.json", results[0][1].result.scenario.model_dump(mode="json"))
    table = [dict(zip(header, row, strict=True)) for row in rows]
    numbers = json_ready({"table": table, "baseline": doc["baseline"],
                          "paired": doc.get("paired")})
    if not figures:
        return numbers
    figs = folder / "figures"
    figs.mkdir()
    first = {v.label: mc.result.member_trajectory(0) for v, mc in results}
    tr0 = next(iter(first.values()))
    plot_overlaid_paths({k: (tr["x"], tr["y"], tr["theta"]) for k, tr in first.items()},
                        (tr0["x_ref"], tr0["y_ref"]), figs / "paths.png", "run 0 of each variant")
    plot_envelopes({v.label: (mc.result.extras["t"], mc.result.extras["envelope"])
                    for v, mc in results}, figs / "error_envelopes.png")
    plot_overlaid_series({k: (tr["t"], tr["v_cmd"]) for k, tr in first.items()},
                         figs / "v_cmd.png", "v_cmd [m/s]", "commanded speed, run 0")
    plot_overlaid_series({k: (tr["t"], np.maximum(np.abs(tr["tau_R"]), np.abs(tr["tau_L"])))
                          for k, tr in first.items()}, figs / "torque.png", "max |τ| [N m]",
                         "largest wheel torque, run 0")
    if report:
        write_report(folder, title=f"Comparison: {spec}")
    return numbers
