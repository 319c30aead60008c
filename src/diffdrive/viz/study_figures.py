"""Figures of batches: spaghetti paths, error envelopes, comparisons, sweeps."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from numpy.typing import NDArray  # noqa: E402

from diffdrive.viz.figures import draw_robots, line_style, save  # noqa: E402

Array = NDArray[np.float64]


def _finish_paths(fig: plt.Figure, ax: plt.Axes, path: Path, title: str) -> Path:
    """Equal axes in metres, grid, legend, title; then save."""
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title or "paths")
    return save(fig, path)


def plot_spaghetti(traj: Mapping[str, Array], path: Path, title: str = "",
                   max_paths: int = 100, walls: Array | None = None) -> Path:
    """Paths of the kept runs over the reference. ``traj`` channels are (steps + 1, K)."""
    fig, ax = plt.subplots(figsize=(6, 5))
    if walls is not None:
        w = np.vstack([walls, walls[:1]])
        ax.plot(w[:, 0], w[:, 1], color="0.3", lw=2)
    k = min(traj["x"].shape[1], max_paths)
    for j in range(k):
        ax.plot(traj["x"][:, j], traj["y"][:, j], color="C0", lw=0.6, alpha=0.35)
    ax.plot(traj["x_ref"][:, 0], traj["y_ref"][:, 0], "k--", lw=1.4, label="reference")
    ax.plot([], [], color="C0", label=f"{k} runs")
    if "theta" in traj and k:
        draw_robots(ax, traj["x"][:, 0], traj["y"][:, 0], traj["theta"][:, 0], color="C0")
    return _finish_paths(fig, ax, path, title)


def plot_envelopes(curves: Mapping[str, tuple[Array, Array]], path: Path,
                   title: str = "position error: median and 5–95 % band",
                   ylabel: str = "position error [m]") -> Path:
    """Median and 5–95 % band against t for one or more labelled batches.

    With several batches the bands would hide one another, so each gets its own panel (small
    multiples on a shared log axis), with the other batches' medians drawn thin and grey.

    Args:
        curves: label → (t (T,), quantiles (T, 3) as p5, p50, p95).
    """
    n = len(curves)
    cols = 1 if n == 1 else 2
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(7 if n == 1 else 10, 4 if n == 1 else
                                                  2.8 * rows + 0.6),
                             sharex=True, sharey=True, squeeze=False)
    items = list(curves.items())
    for i, (label, (t, q)) in enumerate(items):
        ax = axes[i // cols, i % cols]
        for j, (_, (t2, q2)) in enumerate(items):
            if j != i:
                ax.plot(t2, q2[:, 1], color="0.6", lw=0.8,
                        label="the others' medians" if j == (1 if i == 0 else 0) else None)
        ax.fill_between(t, q[:, 0], q[:, 2], color=f"C{i}", alpha=0.25, label="5–95 %")
        ax.plot(t, q[:, 1], color=f"C{i}", lw=1.6, label="median")
        ax.set_yscale("log")
        ax.grid(alpha=0.3, which="both")
        ax.set_title(label, fontsize=9)
        ax.legend(fontsize=7, loc="upper right")
        if i % cols == 0:
            ax.set_ylabel(ylabel)
    for k in range(n, rows * cols):
        axes[k // cols, k % cols].set_visible(False)
    for ax in axes[-1, :]:
        ax.set_xlabel("t [s]")
    fig.suptitle(title, fontsize=11)
    return save(fig, path)


def plot_overlaid_paths(paths: Mapping[str, tuple[Array, ...]], ref: tuple[Array, Array],
                        path: Path, title: str = "") -> Path:
    """One path per variant over the reference; (x, y, θ) paths get the robot drawn along
    them. Later variants are drawn narrower and dashed, so coinciding paths stay visible."""
    fig, ax = plt.subplots(figsize=(6, 5))
    ax.plot(ref[0], ref[1], color="0.35", ls=":", lw=1.4, label="reference")
    for i, (label, xy) in enumerate(paths.items()):
        ax.plot(xy[0], xy[1], label=label, **line_style(i))  # type: ignore[arg-type]
        if len(xy) > 2:
            draw_robots(ax, xy[0], xy[1], xy[2], color=f"C{i}", count=6)
    return _finish_paths(fig, ax, path, title)


def plot_overlaid_series(series: Mapping[str, tuple[Array, Array]], path: Path, ylabel: str,
                         title: str = "", logy: bool = False) -> Path:
    """One time series per variant, overlap-aware (see :func:`line_style`)."""
    fig, ax = plt.subplots(figsize=(7, 3.8))
    for i, (label, (t, y)) in enumerate(series.items()):
        ax.plot(t, y, label=label, **line_style(i))  # type: ignore[arg-type]
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel("t [s]")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title(title)
    return save(fig, path)


def plot_sweep(x: Array, ys: Mapping[str, Array], path: Path, xlabel: str, ylabel: str,
               title: str = "", logx: bool = True, logy: bool = False,
               bound: tuple[float, str] | None = None) -> Path:
    """Metric against a swept parameter, one line per variant, with an optional bound line."""
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for i, (label, y) in enumerate(ys.items()):
        ax.plot(x, y, "o-", color=f"C{i}", lw=1.4, ms=4, label=label)
    if bound is not None:
        ax.axhline(bound[0], color="0.3", ls=":", lw=1.2, label=bound[1])
    if logx:
        ax.set_xscale("log")
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title(title)
    return save(fig, path)


def plot_consistency(t: Array, values: Mapping[str, Array], bounds: Mapping[str, tuple[float,
                     float]], path: Path, title: str = "") -> Path:
    """Run-averaged NEES / NIS against t with their two-sided 95 % χ² bounds.

    Args:
        t: (T,); values: name → (T,) averaged statistic; bounds: name → (lo, hi).
    """
    names: Sequence[str] = list(values)
    fig, axes = plt.subplots(len(names), 1, figsize=(7, 2.6 * len(names)), sharex=True,
                             squeeze=False)
    for ax, name in zip(axes[:, 0], names, strict=True):
        ok = np.isfinite(values[name])
        y, tt = values[name][ok], t[ok]  # NIS exists only on steps with a measurement
        lo, hi = bounds[name]
        ax.plot(tt, y, lw=1.0, label=name)
        ax.axhline(lo, color="C3", ls="--", lw=1.0, label="95 % bounds")
        ax.axhline(hi, color="C3", ls="--", lw=1.0)
        inside = np.mean((y >= lo) & (y <= hi)) * 100 if y.size else 0.0
        ax.set_ylabel(name)
        ax.set_yscale("log")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8, title=f"{inside:.0f} % of steps inside", title_fontsize=8)
    axes[-1, 0].set_xlabel("t [s]")
    axes[0, 0].set_title(title or "consistency")
    return save(fig, path)
