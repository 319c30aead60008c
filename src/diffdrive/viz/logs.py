"""Figures of `diffdrive estimate` and `fit`: the path with 2σ ellipses, the innovations with
their ±2σ bands, the likelihood surface of two parameters."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Ellipse  # noqa: E402
from matplotlib.ticker import NullLocator  # noqa: E402

from diffdrive.viz.figures import save  # noqa: E402


def _ellipse(mean: Any, P: Any, **kw: Any) -> Ellipse:
    """The 2σ ellipse of a 2-D Gaussian (axes 2√λ of the eigenvalues λ of P)."""
    w, V = np.linalg.eigh(P)
    ang = np.degrees(np.arctan2(V[1, 1], V[0, 1]))
    return Ellipse(mean, 4 * np.sqrt(max(w[1], 0)), 4 * np.sqrt(max(w[0], 0)), angle=ang, **kw)


def path_figure(log: Any, est: Any, path: Path, ellipses: int = 20,
                landmarks: Any = None, title: str = "") -> Path:
    """The filter's and the smoother's paths over the truth (when the log has it), their 2σ
    position ellipses, the pose readings and ``landmarks`` (L, 2) (the landmark map)."""
    fig, ax = plt.subplots(figsize=(7, 6))
    if log.truth is not None:
        ax.plot(log.truth[:, 0], log.truth[:, 1], "k-", lw=1.5, label="truth")
    ax.plot(est.x[:, 0], est.x[:, 1], "C0-", lw=1, label="filter")
    ax.plot(est.xs[:, 0], est.xs[:, 1], "C3--", lw=1, label="smoother")
    if "pose" in log.readings:
        z = log.readings["pose"]
        ax.plot(z[:, 0], z[:, 1], ".", color="0.6", ms=2, label="pose readings")
    if landmarks is not None and len(landmarks):
        m = np.asarray(landmarks, dtype=float)
        ax.plot(m[:, 0], m[:, 1], "^", color="C2", ms=7, label="landmarks")
    for k in np.linspace(1, est.x.shape[0] - 1, ellipses).astype(int):
        ax.add_patch(_ellipse(est.x[k, :2], est.P[k, :2, :2], fill=False, color="C0", lw=0.8))
        ax.add_patch(_ellipse(est.xs[k, :2], est.Ps[k, :2, :2], fill=False, color="C3",
                              lw=0.8))
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or "path: filter and smoother, 2σ position ellipses")
    ax.legend(loc="best", fontsize=8)
    return save(fig, path)


def error_figure(log: Any, est: Any, path: Path, title: str = "") -> Path:
    """The filter's and the smoother's x, y and θ errors against the log's truth over time,
    with their ±2σ bands (√diag P): where an error leaves its band, the filter claims more
    than it knows."""
    fig, axes = plt.subplots(3, 1, figsize=(9, 6.2), sharex=True)
    t = log.t - log.t[0]
    for j, (ax, name) in enumerate(zip(axes, ("x [m]", "y [m]", "θ [rad]"), strict=True)):
        for x, P, color, label in ((est.x, est.P, "C0", "filter"),
                                   (est.xs, est.Ps, "C3", "smoother")):
            e = x[:, j] - log.truth[:, j]
            if j == 2:
                e = np.angle(np.exp(1j * e))
            sd = np.sqrt(np.maximum(P[:, j, j], 0.0))
            ax.fill_between(t, -2 * sd, 2 * sd, color=color, alpha=0.15, lw=0)
            inside = float(np.mean(np.abs(e) <= 2 * sd))
            ax.plot(t, e, color=color, lw=0.8, label=f"{label} ({100 * inside:.0f} % in ±2σ)")
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_ylabel(name)
        ax.legend(loc="upper right", fontsize=7)
    axes[0].set_title(title or "errors against the truth, ±2σ bands")
    axes[-1].set_xlabel("t [s]")
    return save(fig, path)


def innovation_figure(log: Any, run: Any, path: Path) -> Path:
    """Each sensor component's innovations over time within ±2√S; a landmark reading's range
    and bearing pooled over the row's slots."""
    rows: list[tuple[str, str, list[int]]] = []
    for k in run.y:
        m = run.y[k].shape[2]
        if k == "landmarks":
            rows += [(k, "range", list(range(0, m, 2))), (k, "bearing", list(range(1, m, 2)))]
        else:
            rows += [(k, str(j), [j]) for j in range(m)]
    fig, axes = plt.subplots(len(rows), 1, figsize=(9, 1.9 * len(rows) + 0.6), sharex=True,
                             squeeze=False)
    for ax, (kind, label, cols) in zip(axes[:, 0], rows, strict=True):
        y = run.y[kind][0][:, cols].reshape(-1)
        sd = run.sd[kind][0][:, cols].reshape(-1)
        tt = np.repeat(log.t - log.t[0], len(cols))  # seconds from the log's start
        ok = np.isfinite(y)
        order = np.argsort(tt[ok], kind="stable")
        t, yo, so = tt[ok][order], y[ok][order], sd[ok][order]
        ax.fill_between(t, -2 * so, 2 * so, color="C1", alpha=0.25, lw=0, label="±2√S")
        ax.plot(t, yo, "C0.", ms=2, label="innovation")
        inside = float(np.mean(np.abs(yo) <= 2 * so)) if yo.size else float("nan")
        ax.set_ylabel(f"{kind} {label}", fontsize=8)
        ax.set_title(f"{kind} {label}: {100 * inside:.0f} % inside ±2σ", fontsize=8)
    axes[0, 0].legend(loc="upper right", fontsize=7)
    axes[-1, 0].set_xlabel("t [s]")
    return save(fig, path)


def surface_figure(a: Any, b: Any, L: Any, names: tuple[str, str], best: Any,
                   truth: Any, path: Path) -> Path:
    """Log-likelihood over a grid a × b (L (len(b), len(a))), log axes."""
    fig, ax = plt.subplots(figsize=(6.5, 5))
    lv = L - np.nanmax(L)
    cs = ax.contourf(a, b, np.maximum(lv, -50), levels=25, cmap="viridis")
    ax.contour(a, b, lv, levels=[-3.0], colors="w", linewidths=1)  # ≈ 95 % (χ²₂/2 = 3.0)
    fig.colorbar(cs, ax=ax, label="log-likelihood − max")
    ax.plot(*best, "r*", ms=12, label="fit")
    if truth is not None:
        ax.plot(*truth, "wx", ms=10, mew=2, label="truth")
    ax.set_xscale("log")
    ax.set_yscale("log")
    # the grid spans a factor of about 20: five labelled ticks across it, not the one decade
    # tick (or overlapping minor labels) a log axis would show
    for axis, v in ((ax.xaxis, a), (ax.yaxis, b)):
        ticks = np.geomspace(float(np.min(v)), float(np.max(v)), 5)
        axis.set_ticks(ticks, labels=[f"{x:.3g}" for x in ticks])
        axis.set_minor_locator(NullLocator())
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    ax.set_title("innovation log-likelihood (white: 95 % region)")
    ax.legend(loc="best", fontsize=8)
    return save(fig, path)
