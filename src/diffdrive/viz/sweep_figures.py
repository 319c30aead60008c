"""Figures of sweeps and tuning: heatmap with the convergence boundary, lines with bands,
optimisation history, parameter importances, a Pareto front."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from numpy.typing import NDArray  # noqa: E402

from diffdrive.viz.figures import save  # noqa: E402

Array = NDArray[np.float64]


def _ticks(values: Sequence[Any]) -> list[str]:
    return [f"{v:.3g}" if isinstance(v, float) else str(v) for v in values]


def plot_heatmap(xvals: Sequence[Any], yvals: Sequence[Any], z: Array, conv: Array, path: Path,
                 xlabel: str, ylabel: str, zlabel: str, title: str) -> Path:
    """z[i, j] at (x_i, y_j) on the grid's own index axes (uniform or log grids alike), the
    value in colour (log scale when it spans decades), the 50 % convergence contour in white."""
    fig, ax = plt.subplots(figsize=(7.5, 5.5))
    zz = np.asarray(z, float).T
    finite = zz[np.isfinite(zz)]
    norm = None
    if finite.size and finite.min() > 0 and finite.max() / finite.min() > 100:
        norm = matplotlib.colors.LogNorm(finite.min(), finite.max())
    im = ax.imshow(zz, origin="lower", aspect="auto", cmap="viridis", norm=norm,
                   extent=(-0.5, len(xvals) - 0.5, -0.5, len(yvals) - 0.5))
    fig.colorbar(im, ax=ax, label=zlabel)
    c = np.asarray(conv, float).T
    if c.shape[0] > 1 and c.shape[1] > 1 and np.nanmin(c) < 0.5 <= np.nanmax(c):
        cs = ax.contour(np.arange(len(xvals)), np.arange(len(yvals)), c, levels=[0.5],
                        colors="white", linewidths=2.0)
        ax.clabel(cs, fmt={0.5: "50 % converge"}, fontsize=8)
    for i in range(c.shape[1]):  # mark the converged cells, so the boundary reads cell by cell
        for j in range(c.shape[0]):
            if c[j, i] >= 0.5:
                ax.plot(i, j, "w.", ms=3)
    ax.set_xticks(range(len(xvals)), _ticks(xvals), rotation=45 if len(xvals) > 8 else 0)
    ax.set_yticks(range(len(yvals)), _ticks(yvals))
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    return save(fig, path)


def plot_band(x: Sequence[Any], stats: Mapping[str, Array], conv: Array, path: Path,
              xlabel: str, ylabel: str, title: str, log_x: bool = False) -> Path:
    """mean and median of a metric against one key, the 5–95 % band, and the converged share."""
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    numeric = all(isinstance(v, int | float) for v in x)
    xs = np.asarray(x, float) if numeric else np.arange(len(x), dtype=float)
    ax.fill_between(xs, stats["p5"], stats["p95"], alpha=0.25, label="5–95 % of runs")
    ax.plot(xs, stats["p50"], "o-", label="median")
    ax.plot(xs, stats["mean"], "--", label="mean")
    if log_x and numeric:
        ax.set_xscale("log")
    if not numeric:
        ax.set_xticks(xs, _ticks(x))
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax2 = ax.twinx()
    ax2.plot(xs, conv, "k:", label="converged share")
    ax2.set_ylim(-0.05, 1.05)
    ax2.set_ylabel("converged share")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=8, loc="center left", framealpha=0.9)
    ax.set_title(title, fontsize=10)
    return save(fig, path)


def plot_history(values: Array, path: Path, title: str, baseline: float | None = None) -> Path:
    """Each trial's objective and the best so far."""
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    v = np.asarray(values, float)
    n = np.arange(len(v))
    ax.plot(n, v, ".", alpha=0.6, label="trial")
    best = np.fmin.accumulate(np.where(np.isfinite(v), v, np.inf))
    ax.step(n, np.where(np.isfinite(best), best, np.nan), where="post", label="best so far")
    if baseline is not None and np.isfinite(baseline):
        ax.axhline(baseline, color="k", ls=":", label="scenario's gains")
    if np.nanmin(v) > 0 and np.nanmax(v) / np.nanmin(v) > 50:
        ax.set_yscale("log")
    ax.set_xlabel("trial")
    ax.set_ylabel("objective")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=10)
    return save(fig, path)


def plot_importances(imp: Mapping[str, float], path: Path, title: str) -> Path:
    fig, ax = plt.subplots(figsize=(6.5, 0.6 * len(imp) + 1.5))
    names = list(imp)[::-1]
    ax.barh(names, [imp[k] for k in names])
    ax.set_xlabel("importance (PED-ANOVA, Optuna)")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3, axis="x")
    return save(fig, path)


def plot_pareto(a: Array, b: Array, front: NDArray[np.bool_], path: Path, xlabel: str,
                ylabel: str, title: str) -> Path:
    fig, ax = plt.subplots(figsize=(6.5, 5))
    ax.plot(a, b, ".", alpha=0.4, label="trials")
    order = np.argsort(a[front])
    ax.plot(a[front][order], b[front][order], "o-", color="C3", label="Pareto front")
    for axis, v in (("x", a), ("y", b)):  # outlying trials would squash the front
        f = v[np.isfinite(v)]
        if f.size and f.min() > 0 and f.max() / f.min() > 20:
            getattr(ax, f"set_{axis}scale")("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=10)
    return save(fig, path)
