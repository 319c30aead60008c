"""Tables and figures of the problem-set study."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from diffdrive.angles import wrap_angle  # noqa: E402
from diffdrive.studies.pset import TrialResult, nees_bounds  # noqa: E402
from diffdrive.studies.tables import text, write_table  # noqa: E402
from diffdrive.viz.figures import draw_robots, error_limits, save  # noqa: E402


def table(summary: dict[str, Any]) -> tuple[list[str], list[list[object]]]:
    """One row a (trial, filter): per-component RMSE, max |error|, NEES; pose NEES."""
    header = ["trial", "filter"]
    for c in ("x", "y", "theta"):
        header += [f"{c} RMSE", f"{c} max|e|", f"{c} NEES"]
    header += ["pose NEES", "95 % band", "max pos err t>=1s [mm]", "repairs", "left arena"]
    header += ["position efficiency"]
    rows: list[list[object]] = []
    for t, v in summary["trials"].items():
        for f in ("ukf", "ekf", "pf"):
            if f not in v:
                continue
            d = v[f]
            row: list[object] = [t, f.upper()]
            for c in ("x", "y", "theta"):
                row += [d[c]["rmse"], d[c]["max_abs"], d[c]["nees_mean"]]
            lo, hi = d["pose"]["nees_bounds_95"]
            row += [d["pose"]["nees_mean"], f"[{lo:.2f}, {hi:.2f}]",
                    d["max_position_error_after_1s_m"] * 1e3, d["covariance_repairs"],
                    v["left_arena"], _efficiency(v, f)]
            rows.append(row)
    return header, rows


def _efficiency(v: dict[str, Any], f: str) -> object:
    e = v.get("reference", {}).get("efficiency", {}).get(f)
    return "n/a (PCRLB 0)" if e is None else e["position"]


def summary_text(summary: dict[str, Any]) -> str:
    header, rows = table(summary)
    h = summary["headline"]
    lines = [f"problem-set trials: {summary['runs']} runs each, seed {summary['seed']}"]
    for t, v in summary["trials"].items():
        lines.append(f"  trial {t}: {v['description']}; UKF {v['ukf']['pose']['verdict']}")
        for finding in v.get("reference", {}).get("findings", []):
            lines.append(f"    {finding}")
    lines.append(f"UKF max position error from t = 1 s on: "
                 f"{h['ukf_max_position_error_after_1s_m'] * 1e3:.1f} mm "
                 f"({'under' if h['below_20mm_in_every_run'] else 'NOT under'} 20 mm in every run)")
    return "\n".join(lines) + "\n" + text(header, rows)


def plot_paths(tr: TrialResult, path: Path, runs: int = 5) -> Path:
    """True and estimated paths of a few runs, with the arena."""
    fig, ax = plt.subplots(figsize=(5, 6.5))
    w = np.vstack([tr.extras["walls"], tr.extras["walls"][:1]])
    ax.plot(w[:, 0], w[:, 1], color="0.2", lw=2.5, label="walls")
    for j in range(min(runs, tr.truth.shape[1])):
        a = tr.alive[:, j]
        # the true path wide and pale, the estimate thin and dashed on top: both visible
        ax.plot(tr.truth[a, j, 0], tr.truth[a, j, 1], color="C0", lw=3.0, alpha=0.45,
                label="true" if j == 0 else None)
        x = tr.filters["ukf"].x
        ax.plot(x[a, j, 0], x[a, j, 1], "--", color="C1", lw=1.0,
                label="UKF estimate" if j == 0 else None)
    a0 = tr.alive[:, 0]
    draw_robots(ax, tr.truth[a0, 0, 0], tr.truth[a0, 0, 1], tr.truth[a0, 0, 2], color="C0",
                count=7, size=0.035)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title(f"trial {tr.trial}: spiral in the 500 × 750 mm arena")
    return save(fig, path)


def plot_errors(tr: TrialResult, path: Path, run: int = 0) -> Path:
    """UKF and EKF errors of one run with their ±3σ bands, side by side (small multiples:
    the two filters agree to a fraction of a millimetre, so overlaid they would hide each
    other), in mm and mrad on axes that fit the errors."""
    fig, axes = plt.subplots(3, 2, figsize=(9, 6.5), sharex=True, sharey="row")
    a = tr.alive[:, run]
    t = tr.t[a]
    labels = ("x error [mm]", "y error [mm]", "θ error [mrad]")
    for i in range(3):
        errs = []
        for j, name in enumerate(("ukf", "ekf")):
            ax = axes[i, j]
            f = tr.filters[name]
            e = f.x[a, run, i] - tr.truth[a, run, i]
            if i == 2:
                e = wrap_angle(e)
            s3 = 3 * np.sqrt(f.P[a, run, i, i])
            ax.fill_between(t, -s3 * 1e3, s3 * 1e3, color=f"C{j}", alpha=0.2, label="±3σ")
            ax.plot(t, e * 1e3, color=f"C{j}", lw=1.0, label="estimate − truth")
            ax.axhline(0.0, color="0.5", lw=0.6)
            ax.grid(alpha=0.3)
            errs.append(e * 1e3)
            if i == 0:
                ax.set_title(f"{name.upper()}", fontsize=10)
                ax.legend(fontsize=7, loc="upper right")
        axes[i, 0].set_ylabel(labels[i])
        axes[i, 0].set_ylim(*error_limits(*errs))
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle(f"trial {tr.trial}, run {run}: estimation error and ±3σ", fontsize=11)
    return save(fig, path)


def plot_nees(results: dict[int, TrialResult], path: Path) -> Path:
    """Run-averaged pose NEES against t for every trial, with the χ² band."""
    fig, ax = plt.subplots(figsize=(7, 4))
    for k, (trial, tr) in enumerate(results.items()):
        nees = tr.filters["ukf"].nees[1:]
        a = tr.alive[1:]
        avg = np.where(a, nees, 0.0).sum(axis=1) / np.maximum(a.sum(axis=1), 1)
        ax.semilogy(tr.t[1:], avg, color=f"C{k}", lw=1.0, label=f"trial {trial}")
    lo, hi = nees_bounds(3, next(iter(results.values())).truth.shape[1])
    ax.axhline(lo, color="k", ls="--", lw=1.0, label="95 % band (trial 5 matched)")
    ax.axhline(hi, color="k", ls="--", lw=1.0)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("run-averaged pose NEES")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, ncol=2)
    ax.set_title("UKF consistency: NEES below the band = conservative")
    return save(fig, path)


def rmse_table(results: dict[int, TrialResult]) -> tuple[list[str], list[list[object]]]:
    """Per trial and step: each filter's position RMSE over the runs and the PCRLB's
    √bound (empty where the bound is 0), in mm."""
    from diffdrive.analysis.pcrlb import rmse_per_step

    names = sorted({f for tr in results.values() for f in tr.filters},
                   key=("ukf", "ekf", "pf").index)
    header = ["trial", "t [s]", *(f"{f.upper()} RMSE [mm]" for f in names), "PCRLB [mm]"]
    rows: list[list[object]] = []
    for trial, tr in results.items():
        r = {f: rmse_per_step(v.x, tr.truth, tr.alive)[:, 0] * 1e3 for f, v in tr.filters.items()}
        b = tr.extras.get("bound")
        for k in range(1, tr.t.size):
            rows.append([trial, float(tr.t[k]), *(float(r[f][k]) if f in r else "" for f in names),
                         "" if b is None else float(b.position[k] * 1e3)])
    return header, rows


def plot_rmse_bound(results: dict[int, TrialResult], path: Path) -> Path:
    """Position RMSE over the runs against t of the UKF, EKF and PF, with the PCRLB's √bound,
    one panel per trial (log scale)."""
    from diffdrive.analysis.pcrlb import rmse_per_step

    n = len(results)
    fig, axes = plt.subplots(n, 1, figsize=(7, 1.9 * n + 0.8), sharex=True, squeeze=False)
    for ax, (trial, tr) in zip(axes[:, 0], results.items(), strict=True):
        for j, (name, f) in enumerate(tr.filters.items()):
            r = rmse_per_step(f.x, tr.truth, tr.alive)[:, 0]
            ax.semilogy(tr.t[1:], r[1:] * 1e3, color=f"C{j}", lw=1.0, label=name.upper())
        b = tr.extras.get("bound")
        if b is not None:
            ax.semilogy(tr.t[1:], b.position[1:] * 1e3, color="k", ls="--", lw=1.2,
                        label="PCRLB √bound")
        else:
            ax.text(0.99, 0.92, "PCRLB 0 (nothing to estimate)", transform=ax.transAxes,
                    ha="right", va="top", fontsize=7)
        ax.set_ylabel(f"trial {trial}\n[mm]")
        ax.grid(alpha=0.3, which="both")
    axes[-1, 0].legend(fontsize=7, ncol=4, loc="upper right")
    axes[-1, 0].set_xlabel("t [s]")
    axes[0, 0].set_title("position RMSE over the runs, and the lowest possible (PCRLB)")
    return save(fig, path)


def write_animation(tr: TrialResult, path: Path, run: int = 0) -> Path:
    """Run ``run`` of a trial: the robot, the walls, both beams and the UKF's 2σ ellipse."""
    from diffdrive.sensors import RangeFinders, WallMap
    from diffdrive.sim.build import robot_params
    from diffdrive.viz.animation import animate

    a = tr.alive[:, run]
    f = tr.filters["ukf"]
    nan = np.full(int(a.sum()), np.nan)  # an open-loop spiral has no reference to show
    traj = {"t": tr.t[a], "x": tr.truth[a, run, 0], "y": tr.truth[a, run, 1],
            "theta": tr.truth[a, run, 2], "x_ref": nan, "y_ref": nan,
            "x_hat": f.x[a, run, 0], "y_hat": f.x[a, run, 1], "theta_hat": f.x[a, run, 2],
            "P_xx": f.P[a, run, 0, 0], "P_yy": f.P[a, run, 1, 1], "P_xy": f.P[a, run, 0, 1]}
    p = robot_params(tr.scenario)
    angles = np.asarray(tr.scenario.sensors.ranges.mount_angles)
    rf = RangeFinders(tuple(angles.tolist()), WallMap(tr.extras["walls"]))
    return animate(traj, path, half_track=p.l, wheel_radius=p.r, walls=tr.extras["walls"],
                   beams={"angles": angles, "ranges": rf.h(tr.truth[a, run])},
                   title=f"trial {tr.trial}, run {run} (beams at their true ranges)")


def write(folder: Path, summary: dict[str, Any], results: dict[int, TrialResult],
          animation: bool = False, figures: bool = True) -> None:
    """summary.json is written by the caller; this writes the tables and (unless
    ``figures`` is False) the figures."""
    header, rows = table(summary)
    write_table(folder, "table", header, rows)
    last = results[max(results)]
    if figures:
        figs = folder / "figures"
        figs.mkdir(exist_ok=True)
        plot_paths(last, figs / "paths_trial5.png")
        plot_errors(last, figs / "errors_trial5.png")
        plot_nees(results, figs / "nees.png")
        plot_rmse_bound(results, figs / "rmse_bound.png")
    header, rows = rmse_table(results)  # a CSV only: 100 rows a trial are data, not a table
    with (folder / "rmse_per_step.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)
    if animation:
        write_animation(last, folder / "animation.gif")
