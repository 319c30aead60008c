"""The tracking env's 2-D frame (``render_mode="rgb_array"``), drawn with Pillow.

A frame is the plane seen from above, scaled to fit the reference path, the robot's trail and
the robot itself (and the arena's walls, when the scenario has them), with equal scales on
both axes and y pointing up. What is drawn, from the back:

- the walls (grey);
- the robot's body at its true pose: a pale disc of the half track's radius, outlined (at
  least a few pixels, so a robot on a path of kilometres stays visible), drawn under the
  lines so that it hides none of them;
- the reference path over the whole episode (blue), the trail of the true pose so far
  (orange), the reference point at the current time (a blue ring);
- the estimate x̂, with estimation on (a green cross);
- the robot's heading (a red line from its centre);
- the time, top left.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageDraw

Array = NDArray[np.float64]

WIDTH, HEIGHT = 480, 480
# the most points of a polyline drawn per frame (the path and the trail are thinned to it)
MAX_POINTS = 2000
MARGIN = 0.08  # of the fitted extent, on each side
MIN_ROBOT_PX = 5.0

BACKGROUND = (255, 255, 255)
WALL = (128, 128, 128)
REFERENCE = (31, 119, 180)
TRAIL = (255, 127, 14)
ROBOT = (40, 40, 90)
BODY = (222, 222, 238)
HEADING = (214, 39, 40)
ESTIMATE = (44, 160, 44)
TEXT = (0, 0, 0)


def thin(xy: Array, most: int = MAX_POINTS) -> Array:
    """At most ``most`` rows of ``xy`` (n, 2), evenly spaced, the last one kept."""
    n = len(xy)
    if n <= most:
        return xy
    idx = np.unique(np.linspace(0, n - 1, most).round().astype(np.int64))
    return xy[idx]


class View:
    """World (m) → pixel map of one frame: equal scales, y up, a margin round ``points``."""

    def __init__(self, points: Array, width: int = WIDTH, height: int = HEIGHT) -> None:
        pts = points[np.isfinite(points).all(axis=1)]
        lo, hi = (pts.min(axis=0), pts.max(axis=0)) if len(pts) else (np.zeros(2), np.ones(2))
        span = np.maximum(hi - lo, 1e-3)
        lo, hi = lo - MARGIN * span, hi + MARGIN * span
        self.width, self.height = width, height
        self.scale = float(min(width / (hi[0] - lo[0]), height / (hi[1] - lo[1])))
        # centred: the unused extent of the tighter axis is split on both sides
        self.x0 = float((lo[0] + hi[0]) / 2 - width / (2 * self.scale))
        self.y0 = float((lo[1] + hi[1]) / 2 - height / (2 * self.scale))

    def px(self, xy: Array) -> list[tuple[float, float]]:
        """Pixel coordinates (column, row) of world points (n, 2)."""
        c = (xy[:, 0] - self.x0) * self.scale
        r = self.height - (xy[:, 1] - self.y0) * self.scale
        return list(zip(c.tolist(), r.tolist(), strict=True))


def draw_frame(reference: Array, trail: Array, pose: Sequence[float] | Array,
               ref_point: Sequence[float] | Array, t: float, half_track: float,
               estimate: Sequence[float] | Array | None = None, walls: Array | None = None,
               width: int = WIDTH, height: int = HEIGHT) -> NDArray[np.uint8]:
    """The frame as an (height, width, 3) uint8 array.

    reference (n, 2): the path over the episode; trail (m, 2): the true positions so far;
    pose: the true (x, y, θ); ref_point: the reference's (x_d, y_d) now; t: the time [s];
    half_track: the robot's half track l [m]; estimate: (x̂, ŷ, θ̂) or None; walls: the
    arena's vertices (k, 2) or None.
    """
    x, y, th = (float(v) for v in pose)
    alive = bool(np.isfinite([x, y, th]).all())
    body = half_track * np.array([[-1.0, -1.0], [1.0, 1.0]]) + [x, y] if alive else []
    parts = [reference, trail, np.array([list(ref_point), *body], dtype=np.float64)]
    if walls is not None:
        parts.append(np.asarray(walls, dtype=np.float64))
    view = View(np.concatenate(parts), width, height)
    img = Image.new("RGB", (width, height), BACKGROUND)
    d = ImageDraw.Draw(img)
    if walls is not None and len(walls) >= 2:
        w = view.px(np.asarray(walls, dtype=np.float64))
        d.line([*w, w[0]], fill=WALL, width=3)
    c = r = rad = 0.0
    if alive:
        (c, r), = view.px(np.array([[x, y]]))
        rad = max(half_track * view.scale, MIN_ROBOT_PX)
        d.ellipse([c - rad, r - rad, c + rad, r + rad], fill=BODY, outline=ROBOT, width=2)
    if len(reference) >= 2:
        d.line(view.px(thin(reference)), fill=REFERENCE, width=2)
    if len(trail) >= 2:
        d.line(view.px(thin(trail)), fill=TRAIL, width=2)
    (rc, rr), = view.px(np.array([ref_point], dtype=np.float64))
    d.ellipse([rc - 4, rr - 4, rc + 4, rr + 4], outline=REFERENCE, width=2)
    est = None if estimate is None else np.asarray(estimate, dtype=np.float64)[:2]
    if est is not None and np.isfinite(est).all():
        (ec, er), = view.px(est.reshape(1, 2))
        d.line([ec - 5, er - 5, ec + 5, er + 5], fill=ESTIMATE, width=2)
        d.line([ec - 5, er + 5, ec + 5, er - 5], fill=ESTIMATE, width=2)
    if alive:
        # image rows grow downwards: the heading's row component is negated
        d.line([c, r, c + rad * np.cos(th), r - rad * np.sin(th)], fill=HEADING, width=3)
    d.text((6, 4), f"t = {t:.2f} s", fill=TEXT)
    return np.asarray(img, dtype=np.uint8)
