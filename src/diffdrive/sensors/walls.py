"""Polygonal wall maps and exact ray casting against them.

Ray casting conventions (documented because the corner and contact cases are ambiguous):

* Hits are decided from the side of the beam line on which each *vertex* lies. Both segments that
  share a vertex use the very same number for it, so a beam through a corner can never slip between
  the two segments through rounding (the map is watertight).
* A beam that grazes a vertex exactly (both neighbours on the same side) touches the wall there and
  returns the vertex distance: walls are closed sets.
* A beam collinear with a segment ignores that segment (it slides along it) and is stopped by the
  next wall it meets, typically at the far corner.
* An origin on a wall (within ``1e-12 * scale``) sees that wall at range 0 only if the beam points
  out of the arena through it; a beam pointing into the arena sees the far side.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["WallMap"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
BoolArray = NDArray[np.bool_]

# Contact tolerance, relative to the map's size: rounding of a hit point near the origin is a few
# ulps of the coordinates, far below this.
_CONTACT_RTOL = 1e-12


def _cross(ax: FloatArray, ay: FloatArray, bx: FloatArray, by: FloatArray) -> FloatArray:
    """z-component of the 2-D cross product a x b."""
    return ax * by - ay * bx


class WallMap:
    """A closed polygon of walls (a simple polygon with K vertices, either orientation).

    Parameters
    ----------
    vertices : array_like, shape (K, 2)
        Polygon vertices in metres, in order (clockwise or counter-clockwise). A repeated closing
        vertex is dropped. The polygon must be simple (no self-intersections); this is not checked.

    Attributes
    ----------
    vertices : ndarray, shape (K, 2)
        The vertices, re-ordered counter-clockwise.
    starts, ends : ndarray, shape (K, 2)
        Segment k runs from ``starts[k]`` to ``ends[k] = starts[k + 1]``.
    normals : ndarray, shape (K, 2)
        Outward unit normal of each segment.
    scale : float
        Largest extent of the bounding box (sets the contact tolerance).
    """

    def __init__(self, vertices: ArrayLike) -> None:
        v = np.array(vertices, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 2:
            raise ValueError(f"vertices must have shape (K, 2), got {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ValueError("vertices must be finite")
        if len(v) > 1 and np.array_equal(v[0], v[-1]):
            v = v[:-1]
        if len(v) < 3:
            raise ValueError(f"a wall polygon needs at least 3 distinct vertices, got {len(v)}")
        e = np.roll(v, -1, axis=0) - v
        if np.any(np.all(e == 0.0, axis=1)):
            raise ValueError("consecutive vertices must be distinct (zero-length wall segment)")
        # Shoelace signed area; make the order counter-clockwise so that "left of each segment"
        # is the interior and the outward normal is the segment direction rotated by -90 deg.
        area2 = float(np.sum(_cross(v[:, 0], v[:, 1], np.roll(v[:, 0], -1), np.roll(v[:, 1], -1))))
        if area2 == 0.0:
            raise ValueError("wall polygon has zero area")
        if area2 < 0.0:
            v = v[::-1].copy()
        self.vertices: FloatArray = v
        self.starts: FloatArray = v
        self.ends: FloatArray = np.roll(v, -1, axis=0)
        d = self.ends - self.starts
        self._lengths: FloatArray = np.hypot(d[:, 0], d[:, 1])
        self.normals: FloatArray = np.stack([d[:, 1], -d[:, 0]], axis=1) / self._lengths[:, None]
        self.scale: float = float(np.max(np.ptp(v, axis=0)))
        for a in (self.vertices, self.ends, self.normals, self._lengths):  # starts is vertices
            a.setflags(write=False)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def rectangle(
        cls,
        width: float = 0.5,
        height: float = 0.75,
        center: Sequence[float] = (0.0, 0.0),
    ) -> WallMap:
        """Axis-aligned rectangular arena.

        The default is the problem set's 500 mm x 750 mm arena centred on the origin: walls at
        x = +-0.25 m and y = +-0.375 m.
        """
        if not (width > 0.0 and height > 0.0):
            raise ValueError(f"width and height must be positive, got {width}, {height}")
        cx, cy = (float(c) for c in center)
        hw, hh = 0.5 * width, 0.5 * height
        return cls([(cx - hw, cy - hh), (cx + hw, cy - hh), (cx + hw, cy + hh), (cx - hw, cy + hh)])

    @classmethod
    def polygon(cls, vertices: ArrayLike) -> WallMap:
        """Arena bounded by an arbitrary simple polygon, vertices (K, 2) in either orientation."""
        return cls(vertices)

    @property
    def num_segments(self) -> int:
        """Number K of wall segments."""
        return len(self.vertices)

    # ------------------------------------------------------------------ ray casting
    def _cast(
        self, origin: ArrayLike, angle: ArrayLike
    ) -> tuple[FloatArray, IntArray, FloatArray, FloatArray, FloatArray]:
        """Core ray cast.

        Returns distance (...), hit segment index (...; -1 if none), n.u of the hit segment (...;
        n outward normal, u beam direction), and the beam direction components ux, uy (...).
        """
        o = np.asarray(origin, dtype=np.float64)
        a = np.asarray(angle, dtype=np.float64)
        if o.ndim < 1 or o.shape[-1] != 2:
            raise ValueError(f"origin must have shape (..., 2), got {o.shape}")
        shape = np.broadcast_shapes(o.shape[:-1], a.shape)
        ox = np.broadcast_to(o[..., 0], shape)[..., None]  # (..., 1)
        oy = np.broadcast_to(o[..., 1], shape)[..., None]
        ux = np.broadcast_to(np.cos(a), shape)
        uy = np.broadcast_to(np.sin(a), shape)
        uxk, uyk = ux[..., None], uy[..., None]

        # Side of the beam line for every vertex, (..., K); segment k uses c[k] and c[k+1], so a
        # vertex shared by two segments is classified identically for both.
        vx, vy = self.vertices[:, 0], self.vertices[:, 1]
        c0 = _cross(vx - ox, vy - oy, uxk, uyk)
        c1 = np.roll(c0, -1, axis=-1)
        straddle = ((c0 <= 0.0) & (c1 >= 0.0)) | ((c0 >= 0.0) & (c1 <= 0.0))
        straddle &= ~((c0 == 0.0) & (c1 == 0.0))  # collinear: the beam slides along the wall
        dc = c0 - c1  # = cross(u, e) = |e| (n.u); nonzero wherever straddle holds

        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.clip(np.where(straddle, c0 / np.where(straddle, dc, 1.0), 0.0), 0.0, 1.0)
        ex = self.ends[:, 0] - vx
        ey = self.ends[:, 1] - vy
        qx = vx + s * ex  # hit point on the segment
        qy = vy + s * ey
        t = (qx - ox) * uxk + (qy - oy) * uyk  # signed distance along the beam

        tol = _CONTACT_RTOL * self.scale
        exiting = dc > 0.0  # beam leaves the interior through this segment
        ok = straddle & ((t > tol) | ((t >= -tol) & exiting))
        t_ok = np.where(ok, np.maximum(t, 0.0), np.inf)

        idx = np.argmin(t_ok, axis=-1)
        dist = np.take_along_axis(t_ok, idx[..., None], axis=-1)[..., 0]
        hit = np.isfinite(dist)
        ndotu = np.take_along_axis(dc, idx[..., None], axis=-1)[..., 0] / self._lengths[idx]
        idx = np.where(hit, idx, -1)
        return dist, idx, np.where(hit, ndotu, np.nan), ux, uy

    def ray_cast(self, origin: ArrayLike, angle: ArrayLike) -> tuple[FloatArray, IntArray]:
        """Distance to the nearest wall along each ray and the index of the wall hit.

        Parameters
        ----------
        origin : array_like, shape (..., 2)
            Ray origins (x, y) in metres.
        angle : array_like, shape (...)
            World-frame ray directions in radians; broadcast against ``origin[..., 0]``.

        Returns
        -------
        distance : ndarray, shape (...)
            Range in metres; ``np.inf`` where the ray meets no wall.
        segment : ndarray of int, shape (...)
            Index k of the wall segment hit (``starts[k] -> ends[k]``), -1 where none.
        """
        dist, idx, _, _, _ = self._cast(origin, angle)
        return dist, idx

    def ray_distance(self, origin: ArrayLike, angle: ArrayLike) -> FloatArray:
        """Distance (...) along rays from ``origin`` (..., 2) at ``angle`` (...) to the first wall.

        ``np.inf`` where a ray meets no wall (only possible from outside the arena). See the module
        docstring for corner, parallel and on-wall conventions.
        """
        return self._cast(origin, angle)[0]

    def range_jacobian(self, origin: ArrayLike, angle: ArrayLike) -> FloatArray:
        """Partial derivatives of the ray distance w.r.t. (origin x, origin y, angle).

        For a ray hitting a wall with outward unit normal n at the point p_w, the range is
        rho = n.(p_w - p) / (n.u) with u = (cos a, sin a), so

            d rho/dx = -n_x / (n.u),  d rho/dy = -n_y / (n.u),  d rho/da = -rho (n.u_perp) / (n.u)

        with u_perp = (-sin a, cos a). At a corner the derivative of the segment reported by
        :meth:`ray_cast` is returned (a one-sided derivative).

        Parameters
        ----------
        origin : array_like, shape (..., 2)
        angle : array_like, shape (...)

        Returns
        -------
        ndarray, shape (..., 3)
            Zero where the ray meets no wall.
        """
        return self.ray_distance_jacobian(origin, angle)[1]

    def ray_distance_jacobian(
        self, origin: ArrayLike, angle: ArrayLike
    ) -> tuple[FloatArray, FloatArray]:
        """Distance (...) and its Jacobian (..., 3) in one cast; see :meth:`range_jacobian`."""
        dist, idx, ndotu, ux, uy = self._cast(origin, angle)
        hit = idx >= 0
        n = self.normals[np.where(hit, idx, 0)]  # (..., 2)
        nx, ny = n[..., 0], n[..., 1]
        # n.u is nonzero for every hit (the beam crosses the segment), so only misses need masking.
        inv = np.where(hit, 1.0 / np.where(hit, ndotu, 1.0), 0.0)
        rho = np.where(hit, dist, 0.0)
        d_a = -rho * (-nx * uy + ny * ux) * inv
        return dist, np.stack([-nx * inv, -ny * inv, d_a], axis=-1)

    # ------------------------------------------------------------------ inside test
    def contains(
        self, points: ArrayLike, *, include_boundary: bool = True, atol: float = 1e-12
    ) -> BoolArray:
        """Whether points lie inside the polygon.

        Parameters
        ----------
        points : array_like, shape (..., 2)
        include_boundary : bool
            Whether points within ``atol`` metres of a wall count as inside (closed set).
        atol : float
            Boundary tolerance in metres.

        Returns
        -------
        ndarray of bool, shape (...)
        """
        p = np.asarray(points, dtype=np.float64)
        if p.ndim < 1 or p.shape[-1] != 2:
            raise ValueError(f"points must have shape (..., 2), got {p.shape}")
        px, py = p[..., 0:1], p[..., 1:2]  # (..., 1) against (K,)
        ax, ay = self.starts[:, 0], self.starts[:, 1]
        bx, by = self.ends[:, 0], self.ends[:, 1]
        # Even-odd rule with the half-open convention (a_y > y) != (b_y > y): a horizontal ray to
        # +x crossing exactly through a vertex is counted once.
        spans = (ay > py) != (by > py)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_cross = ax + (py - ay) * (bx - ax) / np.where(spans, by - ay, 1.0)
        inside = (np.count_nonzero(spans & (px < x_cross), axis=-1) % 2) == 1

        # Distance to each segment, to settle points on (or within atol of) a wall.
        ex, ey = bx - ax, by - ay
        s = np.clip(((px - ax) * ex + (py - ay) * ey) / (self._lengths**2), 0.0, 1.0)
        dist = np.min(np.hypot(px - (ax + s * ex), py - (ay + s * ey)), axis=-1)
        on_wall = dist <= atol
        return np.where(on_wall, include_boundary, inside)

    def __repr__(self) -> str:
        return f"WallMap(vertices={self.vertices.tolist()!r})"
