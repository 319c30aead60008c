"""Animated GIF of one run: the robot body and wheels, the reference, the estimate and its 2σ
ellipse, the walls and the range beams.

Rendering uses the object-oriented matplotlib API on an Agg canvas (no pyplot, so no global
backend state) and :class:`matplotlib.animation.PillowWriter`. It blits: the static part (axes,
ticks, grid, walls, legend) is rendered once, and each frame restores it and draws only the
moving artists, whose data is updated in place. A full redraw per frame, which is what
``FuncAnimation.save`` and ``PillowWriter.grab_frame`` do (``savefig`` each time), is ~5× slower.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.animation import PillowWriter
from matplotlib.artist import Artist
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.patches import Polygon
from numpy.typing import NDArray
from PIL import Image

Array = NDArray[np.float64]

REQUIRED = ("t", "x", "y", "theta", "x_ref", "y_ref")

# The robot is drawn to scale, but never smaller than this fraction of the view span, so that a
# small robot on a long path stays visible.
MIN_ROBOT_FRACTION = 0.03
# 2σ ellipse resolution (vertices per ellipse).
ELLIPSE_POINTS = 48
DPI = 80


class _BlitPillowWriter(PillowWriter):
    """A PillowWriter that takes the canvas as it is (already blitted) instead of re-saving it,
    and maps every frame onto one shared palette.

    Pillow's per-frame adaptive quantization is most of the cost of a GIF (~15 ms a frame);
    mapping onto a fixed palette is ~30× cheaper, keeps colours steady between frames and
    stores the frames in P mode (a third of the memory).
    """

    palette: Image.Image | None = None
    _frames: list[Image.Image]  # set by PillowWriter.setup

    def grab_frame(self, **savefig_kwargs: Any) -> None:
        frame = _snapshot(self.fig.canvas)
        if self.palette is not None:
            frame = frame.quantize(palette=self.palette, dither=Image.Dither.NONE)
        self._frames.append(frame)


def _snapshot(canvas: Any) -> Image.Image:
    """The Agg canvas as an RGB image (opaque: RGB quantizes better than RGBA for GIF)."""
    assert isinstance(canvas, FigureCanvasAgg)
    w, h = canvas.get_width_height(physical=True)
    rgba = Image.frombuffer("RGBA", (w, h), canvas.buffer_rgba(), "raw", "RGBA", 0, 1)
    return rgba.convert("RGB")


def frame_indices(n: int, max_frames: int) -> NDArray[np.int64]:
    """At most ``max_frames`` sample indices spread evenly over ``range(n)``, first and last kept.

    Returns shape (F,), F = min(n, max_frames), strictly increasing.
    """
    if n <= 0:
        raise ValueError("the trajectory is empty")
    if max_frames < 1:
        raise ValueError(f"max_frames must be ≥ 1, got {max_frames}")
    if n <= max_frames:
        return np.arange(n, dtype=np.int64)
    if max_frames == 1:
        return np.array([n - 1], dtype=np.int64)
    # linspace over [0, n-1] with F ≤ n points gives distinct integers after rounding
    return np.unique(np.round(np.linspace(0, n - 1, max_frames)).astype(np.int64))


def ellipse_2sigma(mx: Array, my: Array, pxx: Array, pyy: Array, pxy: Array,
                   n_points: int = ELLIPSE_POINTS) -> tuple[Array, Array]:
    """Vertices of the 2σ ellipses of the position covariances [[pxx, pxy], [pxy, pyy]].

    All inputs have shape (F,). Returns (ex, ey), each (F, n_points), closed (last = first).
    Negative eigenvalues (round-off in a filter) are clipped to 0; a non-finite covariance
    gives NaN vertices, which matplotlib does not draw.
    """
    cov = np.empty((mx.size, 2, 2))
    cov[:, 0, 0], cov[:, 1, 1] = pxx, pyy
    cov[:, 0, 1] = cov[:, 1, 0] = pxy
    ok = np.all(np.isfinite(cov), axis=(1, 2))
    cov[~ok] = np.eye(2)  # eigh cannot take NaN; these ellipses are blanked below
    lam, vec = np.linalg.eigh(cov)                        # (F, 2), (F, 2, 2)
    axes = vec * (2.0 * np.sqrt(np.clip(lam, 0.0, None)))[:, None, :]
    s = np.linspace(0.0, 2.0 * np.pi, n_points)
    circle = np.stack([np.cos(s), np.sin(s)])             # (2, n_points)
    pts = axes @ circle                                   # (F, 2, n_points)
    ex = mx[:, None] + pts[:, 0, :]
    ey = my[:, None] + pts[:, 1, :]
    ex[~ok] = np.nan
    ey[~ok] = np.nan
    return ex, ey


def _pose(shape: Array, x: float, y: float, th: float) -> Array:
    """Body-frame points (N, 2) moved to the world pose (x, y, θ); returns (N, 2)."""
    c, s = np.cos(th), np.sin(th)
    return np.column_stack([x + c * shape[:, 0] - s * shape[:, 1],
                            y + s * shape[:, 0] + c * shape[:, 1]])


def _finite(*arrays: Array | None) -> Array:
    vals = [np.asarray(a, dtype=float).ravel() for a in arrays if a is not None]
    cat = np.concatenate(vals) if vals else np.zeros(0)
    return cat[np.isfinite(cat)]


def _as_arrays(traj: Mapping[str, Any]) -> dict[str, Array]:
    missing = [k for k in REQUIRED if k not in traj]
    if missing:
        raise KeyError(f"trajectory lacks {', '.join(missing)}")
    out = {k: np.asarray(v, dtype=float).ravel() for k, v in traj.items()
           if k in REQUIRED or k in ("x_hat", "y_hat", "theta_hat", "P_xx", "P_yy", "P_xy")}
    n = out["t"].size
    bad = [k for k, v in out.items() if v.size != n]
    if bad:
        raise ValueError(f"trajectory channels {', '.join(bad)} do not have length {n}")
    return out


def animate(traj: Mapping[str, Any], path: Path | str, *, half_track: float = 1.0,
            wheel_radius: float = 1.0, walls: Array | None = None,
            beams: Mapping[str, Any] | None = None, fps: int = 20, max_frames: int = 150,
            title: str = "") -> Path:
    """Write an animated GIF of one run and return its path.

    traj: 1-D arrays of one length T: ``t, x, y, theta, x_ref, y_ref``; optionally the estimate
        ``x_hat, y_hat`` (and ``theta_hat``, for a ghost body) and the position covariance
        ``P_xx, P_yy`` (and ``P_xy``, 0 when absent) for the 2σ ellipse.
    half_track: half the wheel separation [m]: wheels are drawn at ±half_track on the body's
        left axis. wheel_radius: a wheel is drawn as a bar 2·wheel_radius long.
    walls: (K, 2) polygon vertices, drawn closed.
    beams: ``{"angles": (B,) mount angles relative to the body, "ranges": (T, B)}``; a
        non-finite range (no hit) is not drawn.
    fps: GIF frame rate. max_frames: frames are subsampled evenly to at most this many.
    Axis limits are fixed from the whole trajectory (and walls) with a margin, equal aspect.
    The file is written to a temporary name and renamed into place.
    """
    tr = _as_arrays(traj)
    n = tr["t"].size
    idx = frame_indices(n, max_frames)
    if fps <= 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    if half_track <= 0 or wheel_radius <= 0:
        raise ValueError("half_track and wheel_radius must be > 0")
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)

    wall_xy = None
    if walls is not None:
        wall_xy = np.asarray(walls, dtype=float).reshape(-1, 2)
    beam_ang = beam_rng = None
    if beams is not None:
        beam_ang = np.asarray(beams["angles"], dtype=float).ravel()
        beam_rng = np.asarray(beams["ranges"], dtype=float).reshape(n, -1)
        if beam_rng.shape[1] != beam_ang.size:
            raise ValueError(f"beams: ranges {beam_rng.shape} do not match "
                             f"{beam_ang.size} angles")
    has_hat = "x_hat" in tr and "y_hat" in tr
    has_cov = has_hat and "P_xx" in tr and "P_yy" in tr

    # Fixed view: everything the robot, reference, estimate and walls ever reach.
    xs = _finite(tr["x"], tr["x_ref"], tr.get("x_hat") if has_hat else None,
                 wall_xy[:, 0] if wall_xy is not None else None)
    ys = _finite(tr["y"], tr["y_ref"], tr.get("y_hat") if has_hat else None,
                 wall_xy[:, 1] if wall_xy is not None else None)
    if xs.size == 0 or ys.size == 0:
        xs, ys = np.array([-1.0, 1.0]), np.array([-1.0, 1.0])
    span = max(float(np.ptp(xs)), float(np.ptp(ys)), 1e-9)
    size = max(half_track, wheel_radius)
    scale = max(1.0, MIN_ROBOT_FRACTION * span / size)  # enlarge a robot too small to see
    ht, wr = half_track * scale, wheel_radius * scale
    margin = 0.06 * span + 1.3 * max(ht, wr)
    x0, x1 = float(xs.min()) - margin, float(xs.max()) + margin
    y0, y1 = float(ys.min()) - margin, float(ys.max()) + margin

    # Body-frame shapes (x forward, y left): chassis inside the wheels, arrow from the centre.
    body_l = max(ht, wr) * 1.1
    body = np.array([[-body_l, -0.8 * ht], [body_l, -0.8 * ht],
                     [body_l, 0.8 * ht], [-body_l, 0.8 * ht]])
    wheels = np.array([[-wr, ht], [wr, ht], [np.nan, np.nan], [-wr, -ht], [wr, -ht]])
    a = 1.6 * body_l
    arrow = np.array([[0.0, 0.0], [a, 0.0], [np.nan, np.nan],
                      [a - 0.35 * body_l, 0.25 * ht], [a, 0.0], [a - 0.35 * body_l, -0.25 * ht]])

    # A figure shaped like the view keeps the equal-aspect box from leaving wide margins.
    ratio = float(np.clip((y1 - y0) / (x1 - x0), 0.55, 1.6))
    fig = Figure(figsize=(6.0, 6.0 * ratio + 0.6), dpi=DPI)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal", adjustable="box")
    ax.set_autoscale_on(False)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)
    ax.set_title(title or "run")

    # Static artists.
    if wall_xy is not None and len(wall_xy):
        closed = np.vstack([wall_xy, wall_xy[:1]])
        ax.plot(closed[:, 0], closed[:, 1], color="0.25", lw=2.0, label="walls")
    ax.plot(tr["x_ref"], tr["y_ref"], color="k", ls="--", lw=0.8, alpha=0.35,
            label="reference path")

    # Dynamic artists, updated in place.
    beam_lc = None
    if beam_ang is not None:
        beam_lc = LineCollection([], colors="tab:red", linewidths=0.8, alpha=0.6)
        ax.add_collection(beam_lc)
    (trail,) = ax.plot([], [], color="C0", lw=1.5, label="robot")
    hat_trail = ell = None
    ghost: Polygon | None = None
    hat_mark = None
    if has_hat:
        (hat_trail,) = ax.plot([], [], color="C1", lw=0.9, alpha=0.8, label="estimate")
        if "theta_hat" in tr:
            ghost = Polygon(body, closed=True, fill=False, ec="C1", ls="--", lw=1.2)
            ax.add_patch(ghost)
        else:
            (hat_mark,) = ax.plot([], [], "x", color="C1", ms=8, mew=2)
    if has_cov:
        (ell,) = ax.plot([], [], color="C1", lw=1.0, label="2σ ellipse")
    chassis = Polygon(body, closed=True, fc="C0", ec="k", alpha=0.55, lw=1.0)
    ax.add_patch(chassis)
    (wheel_ln,) = ax.plot([], [], color="k", lw=5.0, solid_capstyle="butt")
    (arrow_ln,) = ax.plot([], [], color="k", lw=1.5)
    (ref_mark,) = ax.plot([], [], "*", color="tab:green", ms=12, mec="k", mew=0.6,
                          label="reference")
    clock = ax.text(0.02, 0.97, "", transform=ax.transAxes, va="top", fontsize=9,
                    bbox={"fc": "white", "ec": "0.7", "alpha": 0.8})
    ax.legend(loc="lower right", fontsize=7, framealpha=0.8)
    fig.tight_layout()

    # Draw order: the estimate and its ellipse over the body, so a small ellipse still shows.
    moving: list[Artist] = [a for a in (beam_lc, trail, hat_trail, chassis, wheel_ln, arrow_ln,
                                        ghost, hat_mark, ell, ref_mark, clock)
                            if a is not None]
    for art in moving:
        art.set_animated(True)  # left out of the full draw: they are blitted per frame
    canvas = fig.canvas
    assert isinstance(canvas, FigureCanvasAgg)
    canvas.draw()
    background = canvas.copy_from_bbox(fig.bbox)

    if has_cov:
        ex, ey = ellipse_2sigma(tr["x_hat"][idx], tr["y_hat"][idx], tr["P_xx"][idx],
                                tr["P_yy"][idx], tr.get("P_xy", np.zeros(n))[idx])

    def update(j: int) -> None:
        k = int(idx[j])
        x, y, th = tr["x"][k], tr["y"][k], tr["theta"][k]
        trail.set_data(tr["x"][: k + 1], tr["y"][: k + 1])
        chassis.set_xy(_pose(body, x, y, th))
        w = _pose(wheels, x, y, th)
        wheel_ln.set_data(w[:, 0], w[:, 1])
        ar = _pose(arrow, x, y, th)
        arrow_ln.set_data(ar[:, 0], ar[:, 1])
        ref_mark.set_data([tr["x_ref"][k]], [tr["y_ref"][k]])
        clock.set_text(f"t = {tr['t'][k]:.2f} s")
        if hat_trail is not None:
            hat_trail.set_data(tr["x_hat"][: k + 1], tr["y_hat"][: k + 1])
        if ghost is not None:
            ghost.set_xy(_pose(body, tr["x_hat"][k], tr["y_hat"][k], tr["theta_hat"][k]))
        if hat_mark is not None:
            hat_mark.set_data([tr["x_hat"][k]], [tr["y_hat"][k]])
        if ell is not None:
            ell.set_data(ex[j], ey[j])
        if beam_lc is not None and beam_ang is not None and beam_rng is not None:
            r = beam_rng[k]
            hit = np.isfinite(r)
            ang = th + beam_ang[hit]
            ends = np.column_stack([x + r[hit] * np.cos(ang), y + r[hit] * np.sin(ang)])
            start = np.broadcast_to([x, y], ends.shape)
            beam_lc.set_segments(list(np.stack([start, ends], axis=1)))

    def render(j: int) -> None:
        update(j)
        canvas.restore_region(background)
        for art in moving:
            ax.draw_artist(art)

    fd, tmp_name = tempfile.mkstemp(prefix=f".{out.name}.tmp-", suffix=".gif", dir=out.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        writer = _BlitPillowWriter(fps=fps)
        # The palette comes from the first, middle and last frames, which between them
        # hold every colour (the full trail, the beams, the ellipse).
        samples = []
        for j in sorted({0, idx.size // 2, idx.size - 1}):
            render(j)
            samples.append(_snapshot(canvas))
        strip = Image.new("RGB", (samples[0].width, samples[0].height * len(samples)))
        for i, im in enumerate(samples):
            strip.paste(im, (0, i * im.height))
        writer.palette = strip.quantize(colors=255, method=Image.Quantize.MEDIANCUT)
        with writer.saving(fig, str(tmp), DPI):
            for j in range(idx.size):
                render(j)
                writer.grab_frame()
        os.replace(tmp, out)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
    return out
