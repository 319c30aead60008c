"""animate: a GIF with the robot, the estimate and its 2σ ellipse, the walls and the beams."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray
from PIL import Image

from diffdrive.viz.animation import animate, ellipse_2sigma, frame_indices

Array = NDArray[np.float64]


def _traj(n: int = 400, estimate: bool = True) -> dict[str, Array]:
    t = np.linspace(0.0, 8.0, n)
    x, y = 1.5 * np.cos(0.5 * t) + 0.3 * np.exp(-t), 1.5 * np.sin(0.5 * t)
    tr = {"t": t, "x": x, "y": y, "theta": 0.5 * t + np.pi / 2,
          "x_ref": 1.5 * np.cos(0.5 * t), "y_ref": 1.5 * np.sin(0.5 * t)}
    if estimate:
        tr |= {"x_hat": x + 0.05 * np.sin(3 * t), "y_hat": y - 0.04 * np.cos(2 * t),
               "theta_hat": tr["theta"] + 0.03, "P_xx": 0.02 + 0.05 * np.exp(-t),
               "P_yy": np.full(n, 0.01), "P_xy": np.full(n, 0.004)}
    return tr


WALLS = np.array([[-2.5, -2.5], [2.5, -2.5], [2.5, 2.5], [-2.5, 2.5]])


def _frames(path: Path) -> list[NDArray[np.uint8]]:
    with Image.open(path) as im:
        assert im.format == "GIF"
        out = []
        for k in range(getattr(im, "n_frames", 1)):
            im.seek(k)
            out.append(np.asarray(im.convert("RGB")))
    return out


def test_gif_with_estimate_ellipse_walls_and_beams(tmp_path: Path) -> None:
    n = 400
    tr = _traj(n)
    angles = np.array([-np.pi / 2, -np.pi / 4, 0.0, np.pi / 4, np.pi / 2])
    ranges = np.tile([1.0, 1.5, 2.0, np.inf, 0.5], (n, 1))  # inf: no hit, not drawn
    t0 = time.perf_counter()
    out = animate(tr, tmp_path / "sub" / "animation.gif", half_track=0.15, wheel_radius=0.05,
                  walls=WALLS, beams={"angles": angles, "ranges": ranges}, fps=15,
                  max_frames=40, title="test")
    elapsed = time.perf_counter() - t0
    assert out == tmp_path / "sub" / "animation.gif" and out.is_file()
    frames = _frames(out)
    assert 1 < len(frames) <= 40
    assert not np.array_equal(frames[0], frames[-1])
    # consecutive frames move too (Pillow merges identical ones, so most must differ)
    moved = sum(not np.array_equal(a, b) for a, b in zip(frames, frames[1:], strict=False))
    assert moved >= len(frames) - 2
    assert elapsed < 30.0
    assert not list(out.parent.glob(".*tmp*"))  # written atomically


def test_a_long_run_is_150_frames_at_the_frame_rate(tmp_path: Path) -> None:
    n = 3000
    tr = _traj(n)
    beams = {"angles": np.linspace(-1.0, 1.0, 7), "ranges": np.full((n, 7), 1.2)}
    out = animate(tr, tmp_path / "a.gif", half_track=0.15, walls=WALLS, beams=beams, fps=25)
    with Image.open(out) as im:
        assert im.n_frames == 150 == frame_indices(n, 150).size  # the default max_frames
        durations = []
        for k in range(im.n_frames):
            im.seek(k)
            durations.append(im.info["duration"])
    assert durations == [1000 / 25] * 150  # ms per frame
    frames = _frames(out)
    # the clock moves every frame, so Pillow merged none
    assert all(not np.array_equal(a, b) for a, b in zip(frames, frames[1:], strict=False))
    # the beams are drawn on every frame: tab:red at α 0.6 over white is the only colour with
    # R ≫ G ≈ B (about 160 such pixels a frame; none in the same GIF without beams)
    for f in frames[::30]:
        rgb = f.astype(int)
        red = (rgb[..., 0] - rgb[..., 1] > 60) & (np.abs(rgb[..., 1] - rgb[..., 2]) < 20)
        assert red.sum() > 50


def test_without_estimate_or_extras(tmp_path: Path) -> None:
    tr = _traj(30, estimate=False)
    out = animate(tr, tmp_path / "plain.gif", max_frames=150)
    assert 1 < len(_frames(out)) <= 30


def test_estimate_without_heading_or_cross_covariance(tmp_path: Path) -> None:
    tr = _traj(60)
    del tr["theta_hat"], tr["P_xy"]
    tr["P_xx"][10] = np.nan  # a non-finite covariance hides that frame's ellipse
    out = animate(tr, tmp_path / "e.gif", max_frames=12)
    assert 1 < len(_frames(out)) <= 12


def test_bad_input(tmp_path: Path) -> None:
    tr = _traj(20)
    with pytest.raises(KeyError):
        animate({k: v for k, v in tr.items() if k != "x_ref"}, tmp_path / "a.gif")
    with pytest.raises(ValueError):
        animate({**tr, "y": tr["y"][:-1]}, tmp_path / "a.gif")
    with pytest.raises(ValueError):
        animate(tr, tmp_path / "a.gif",
                beams={"angles": np.zeros(3), "ranges": np.ones((20, 2))})
    assert not (tmp_path / "a.gif").exists()


def test_frame_indices() -> None:
    assert frame_indices(5, 150).tolist() == [0, 1, 2, 3, 4]
    idx = frame_indices(1001, 150)
    assert idx.size == 150 and idx[0] == 0 and idx[-1] == 1000
    assert np.all(np.diff(idx) > 0)
    assert frame_indices(10, 1).tolist() == [9]
    with pytest.raises(ValueError):
        frame_indices(0, 10)


def test_ellipse_is_the_2_sigma_contour() -> None:
    # diag(4, 1): semi-axes 2·2 = 4 along x and 2·1 = 2 along y
    ex, ey = ellipse_2sigma(np.array([1.0]), np.array([-1.0]), np.array([4.0]),
                            np.array([1.0]), np.array([0.0]))
    assert ex.shape == ey.shape == (1, 48)
    assert np.isclose(ex.max() - ex.min(), 8.0, rtol=1e-2)
    assert np.isclose(ey.max() - ey.min(), 4.0, rtol=1e-2)
    # every vertex on the Mahalanobis-distance-2 contour, also with a cross term
    cov = np.array([[0.5, 0.3], [0.3, 0.4]])
    ex, ey = ellipse_2sigma(np.zeros(1), np.zeros(1), np.array([0.5]), np.array([0.4]),
                            np.array([0.3]))
    d = np.stack([ex[0], ey[0]])
    maha = np.einsum("in,ij,jn->n", d, np.linalg.inv(cov), d)
    assert np.allclose(maha, 4.0)
