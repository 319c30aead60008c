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

from diffdrive.sensors import kernels as _k

__all__ = ["WallMap"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]
BoolArray = NDArray[np.bool_]

# Contact tolerance, relative to the map's size: rounding of a hit point near the origin is a few
# ulps of the coordinates, far below this.
_CONTACT_RTOL = 1e-12


def _cross(ax: FloatArray, ay: FloatArray, bx: FloatArray, by: FloatArray) -> FloatArray:
    """z-component of the 2-D cross product a x b (the polygon's orientation)."""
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
        # contiguous copies for the kernels
        self._starts_c = np.ascontiguousarray(self.starts)
        self._ends_c = np.ascontiguousarray(self.ends)
        self._normals_c = np.ascontiguousarray(self.normals)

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
    def _cast(self, origin: ArrayLike, angle: ArrayLike) -> tuple[FloatArray, IntArray, FloatArray]:
        """Core ray cast (the kernel :func:`diffdrive.sensors.kernels.ray_cast`).

        Returns distance (...), hit segment index (...; -1 if none) and the Jacobian (..., 3)
        of the distance with respect to (x, y, angle) (zero where nothing is hit).
        """
        o = np.asarray(origin, dtype=np.float64)
        a = np.asarray(angle, dtype=np.float64)
        if o.ndim < 1 or o.shape[-1] != 2:
            raise ValueError(f"origin must have shape (..., 2), got {o.shape}")
        shape = np.broadcast_shapes(o.shape[:-1], a.shape)
        ox, oy, aa = (np.ascontiguousarray(np.broadcast_to(v, shape)).reshape(-1)
                      for v in (o[..., 0], o[..., 1], a))
        dist = np.empty(ox.size)
        seg = np.empty(ox.size, dtype=np.int64)
        jac = np.empty((ox.size, 3))
        _k.ray_casts(ox, oy, aa, self._starts_c, self._ends_c, self._lengths,
                     self._normals_c, _CONTACT_RTOL * self.scale, dist, seg, jac)
        return dist.reshape(shape), seg.reshape(shape).astype(np.intp), jac.reshape(*shape, 3)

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
        dist, idx, _ = self._cast(origin, angle)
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
        dist, _, jac = self._cast(origin, angle)
        return dist, jac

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
        px = np.ascontiguousarray(p[..., 0]).reshape(-1)
        py = np.ascontiguousarray(p[..., 1]).reshape(-1)
        out = np.empty(px.size, dtype=np.bool_)
        _k.contains_all(px, py, self._starts_c, self._ends_c, self._lengths,
                        bool(include_boundary), float(atol), out)
        return out.reshape(p.shape[:-1])

    def __repr__(self) -> str:
        return f"WallMap(vertices={self.vertices.tolist()!r})"
