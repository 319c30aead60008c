"""Figures of a single run. matplotlib is imported here and in nothing below this layer."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from numpy.typing import NDArray  # noqa: E402

Array = NDArray[np.float64]


def save(fig: plt.Figure, path: Path) -> Path:
    """The one way a figure is written: tight layout, 110 dpi, then closed. Returns path."""
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# Overlap-aware styles: the first line widest and solid, each later one narrower and dashed,
# so a line drawn on top of an identical one leaves the one below visible at its edges.
WIDTHS = (3.2, 2.2, 1.5, 1.0)
DASHES = ("-", "--", "-.", ":")


def line_style(i: int) -> dict[str, object]:
    """matplotlib keywords of the i-th of several lines that may coincide."""
    return {"color": f"C{i}", "lw": WIDTHS[min(i, len(WIDTHS) - 1)],
            "ls": DASHES[i % len(DASHES)], "alpha": 0.9}


def draw_robots(ax: plt.Axes, x: Array, y: Array, theta: Array, color: str = "C0",
                count: int = 8, size: float | None = None) -> None:
    """The robot drawn at ``count`` instants along its path: a triangle pointing along θ.

    size: the triangle's length [m]; default 4 % of the path's extent, so it reads at any
    scale."""
    from matplotlib.patches import Polygon

    ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(theta)
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return
    if size is None:
        extent = max(float(np.ptp(x[ok])), float(np.ptp(y[ok])), 1e-3)
        size = 0.04 * extent
    shape = np.array([[0.6, 0.0], [-0.4, 0.35], [-0.4, -0.35]]) * size
    for k in idx[np.linspace(0, idx.size - 1, count).round().astype(int)]:
        c, sn = np.cos(theta[k]), np.sin(theta[k])
        pts = shape @ np.array([[c, sn], [-sn, c]]) + (x[k], y[k])
        ax.add_patch(Polygon(pts, closed=True, facecolor=color, edgecolor="k", lw=0.6,
                             alpha=0.85, zorder=5))


def error_limits(*errors: Array, floor: float = 1e-6) -> tuple[float, float]:
    """Symmetric y-limits that show the error itself: a little over its 99.5th percentile
    of |e|, so a covariance band a hundred times wider does not flatten it to a line."""
    vals = np.concatenate([np.abs(np.asarray(e, dtype=float)).ravel() for e in errors])
    vals = vals[np.isfinite(vals)]
    top = float(np.percentile(vals, 99.5)) if vals.size else 1.0
    top = max(top * 1.3, floor)
    return -top, top


def plot_path(tr: dict[str, Array], path: Path, title: str = "",
              walls: Array | None = None) -> Path:
    """The robot path over the reference (and the estimate, when there is one)."""
    fig, ax = plt.subplots(figsize=(6, 5))
    if walls is not None:
        w = np.vstack([walls, walls[:1]])
        ax.plot(w[:, 0], w[:, 1], color="0.3", lw=2, label="walls")
    ax.plot(tr["x_ref"], tr["y_ref"], color="0.35", ls=":", lw=1.4, label="reference")
    ax.plot(tr["x"], tr["y"], color="C0", lw=3.0, alpha=0.55, label="robot (true)")
    if "x_hat" in tr:  # thin and dashed on top of the wide true path: both stay visible
        ax.plot(tr["x_hat"], tr["y_hat"], color="C1", lw=1.0, ls="--", label="estimate")
    draw_robots(ax, tr["x"], tr["y"], tr["theta"], color="C0")
    ax.plot(tr["x"][0], tr["y"][0], "o", color="C0", ms=6, label="start")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title or "path")
    return save(fig, path)


def plot_errors(tr: dict[str, Array], path: Path) -> Path:
    """e_D, e_L, e_θ against t."""
    fig, axes = plt.subplots(3, 1, figsize=(7, 6), sharex=True)
    for ax, key, label in zip(axes, ("e_D", "e_L", "e_theta"),
                              ("e_D [m]", "e_L [m]", "e_θ [rad]"), strict=True):
        ax.plot(tr["t"], tr[key], lw=1.4)
        ax.axhline(0.0, color="0.5", lw=0.8)
        # linear within ±1 mm (or mrad), logarithmic beyond: the first second's metre and the
        # millimetre that remains are both readable
        ax.set_yscale("symlog", linthresh=1e-3)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, which="both")
    axes[-1].set_xlabel("t [s]")
    axes[0].set_title("tracking errors in the robot frame (linear within ±1e-3, log beyond)")
    return save(fig, path)


def plot_velocities(tr: dict[str, Array], path: Path) -> Path:
    """Commanded and actual v and ω."""
    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    axes[0].plot(tr["t"], tr["v_cmd"], label="v_r (command)")
    axes[0].plot(tr["t"], tr["v"], label="v (actual)")
    axes[0].set_ylabel("v [m/s]")
    axes[1].plot(tr["t"], tr["omega_cmd"], label="ω_r (command)")
    axes[1].plot(tr["t"], tr["omega"], label="ω (actual)")
    axes[1].set_ylabel("ω [rad/s]")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[-1].set_xlabel("t [s]")
    axes[0].set_title("velocity command and response")
    return save(fig, path)


def plot_torques(tr: dict[str, Array], path: Path) -> Path:
    """Wheel torques."""
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(tr["t"], tr["tau_R"], label="τ_R")
    ax.plot(tr["t"], tr["tau_L"], label="τ_L")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("torque [N m]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("wheel torques")
    return save(fig, path)


def plot_lyapunov(tr: dict[str, Array], path: Path) -> Path:
    """V1 (and V2) against t, log scale."""
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.semilogy(tr["t"], np.maximum(tr["V1"], 1e-16), label="V1")
    ax.semilogy(tr["t"], np.maximum(tr["V2"], 1e-16), label="V2", alpha=0.7)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("V")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title("Lyapunov functions")
    return save(fig, path)


def plot_estimation(tr: dict[str, Array], path: Path) -> Path:
    """Estimation errors with ±3σ bands from the filter's covariance."""
    fig, axes = plt.subplots(3, 1, figsize=(7, 6), sharex=True)
    names = (("x", "x_hat", "P_xx", "x [mm]", 1e3), ("y", "y_hat", "P_yy", "y [mm]", 1e3),
             ("theta", "theta_hat", "P_thth", "θ [mrad]", 1e3))
    for ax, (k, kh, pk, label, scale) in zip(axes, names, strict=True):
        e = tr[kh] - tr[k]
        if k == "theta":
            e = np.pi - np.mod(np.pi - e, 2 * np.pi)
        s3 = 3.0 * np.sqrt(np.maximum(tr[pk], 0.0))
        ax.fill_between(tr["t"], -s3 * scale, s3 * scale, color="C1", alpha=0.25, label="±3σ")
        ax.plot(tr["t"], e * scale, lw=1.0, label="estimate − truth")
        ax.axhline(0.0, color="0.5", lw=0.6)
        ax.set_ylim(*error_limits(e * scale))
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper right")
    axes[-1].set_xlabel("t [s]")
    axes[0].set_title("estimation error (axes fit the error; the ±3σ band may run off them)")
    return save(fig, path)


def run_figures(tr: dict[str, Array], folder: Path, title: str = "",
                walls: Array | None = None) -> list[Path]:
    """All figures of one run into ``folder``; returns their paths."""
    folder.mkdir(parents=True, exist_ok=True)
    out = [
        plot_path(tr, folder / "path.png", title, walls),
        plot_errors(tr, folder / "errors.png"),
        plot_velocities(tr, folder / "velocities.png"),
    ]
    if np.any(tr["tau_R"] != 0.0) or np.any(tr["tau_L"] != 0.0):
        out.append(plot_torques(tr, folder / "torques.png"))
    out.append(plot_lyapunov(tr, folder / "lyapunov.png"))
    if "x_hat" in tr:
        out.append(plot_estimation(tr, folder / "estimation.png"))
    return out
