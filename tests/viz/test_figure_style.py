"""What the figures promise: error axes that fit the error, the robot drawn along its path,
coinciding lines that stay distinguishable, small multiples for several envelopes."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from diffdrive.viz.figures import draw_robots, error_limits, line_style, plot_estimation  # noqa: E402
from diffdrive.viz.study_figures import plot_envelopes  # noqa: E402


def test_error_limits_fit_the_error_not_the_band():
    t = np.linspace(0, 10, 1001)
    e = 0.005 * np.sin(t)          # ±5 mm
    lo, hi = error_limits(e)
    assert lo == -hi and 0.005 < hi < 0.0075


def _saved_axes(monkeypatch: pytest.MonkeyPatch) -> list[list[plt.Axes]]:
    """The axes of every figure as it is saved."""
    saved: list[list[plt.Axes]] = []
    orig = plt.Figure.savefig

    def keep(fig: plt.Figure, *a: object, **k: object) -> None:
        saved.append(list(fig.axes))
        orig(fig, *a, **k)

    monkeypatch.setattr(plt.Figure, "savefig", keep)
    return saved


def test_estimation_figure_shows_millimetres(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    t = np.linspace(0, 10, 501)
    tr = {"t": t, "x": t, "y": 0 * t, "theta": 0 * t, "x_hat": t + 0.004 * np.sin(t),
          "y_hat": 0.002 * np.cos(t), "theta_hat": 0.001 * np.sin(t),
          "P_xx": np.full_like(t, 0.01**2), "P_yy": np.full_like(t, 0.01**2),
          "P_thth": np.full_like(t, 0.01**2)}
    saved = _saved_axes(monkeypatch)
    plot_estimation(tr, tmp_path / "estimation.png")
    (x_lo, x_hi), (y_lo, y_hi), _ = [ax.get_ylim() for ax in saved[0]]
    # in mm, fitting the ±4 mm error, not the ±30 mm band
    assert 4.0 < x_hi < 6.0 and 2.0 < y_hi < 3.0 and x_lo == -x_hi


def test_robot_drawn_at_intervals_and_styles_differ():
    fig, ax = plt.subplots()
    s = np.linspace(0, 2 * np.pi, 300)
    draw_robots(ax, np.cos(s), np.sin(s), s + np.pi / 2, count=8)
    assert len(ax.patches) == 8
    plt.close(fig)
    styles = [line_style(i) for i in range(4)]
    assert len({(st["lw"], st["ls"]) for st in styles}) == 4
    assert [st["lw"] for st in styles] == sorted((st["lw"] for st in styles), reverse=True)


@pytest.mark.parametrize("n", [1, 3])
def test_envelopes_get_a_panel_each(tmp_path: Path, n: int, monkeypatch: pytest.MonkeyPatch):
    t = np.linspace(0, 1, 20)
    q = np.stack([t + 0.1, t + 0.2, t + 0.3], axis=1)
    saved = _saved_axes(monkeypatch)
    plot_envelopes({f"v{i}": (t, q * (i + 1)) for i in range(n)}, tmp_path / "e.png")
    assert sum(ax.get_visible() for ax in saved[0]) == n
