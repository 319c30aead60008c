"""Each sensor's measurement model as one Python object, in the Stone Soup sense: h, its
Jacobian, the assumed R and which components are angles, for the filters and studies that
work on arrays (a user's estimator, the bound, the Python particle filter of the studies).

A :class:`SensorModel` is a view of the compiled loop's own kernels (:mod:`diffdrive.sensors
.kernels`: ``expected``, ``expected_jacobian``, ``reading_sigma``, ``is_angle``,
``velocity_jacobian``) with a plan's numbers, so the loop's simulation, its UKF, EKF and
particle filter, the log replay, the fit and these objects evaluate one model. A new sensor
is a new kind in sensors/kernels.py; nothing here changes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from diffdrive.sensors import kernels as sk

Array = NDArray[np.float64]

#: the kinds whose h reads the velocity V = (v, ω) rather than the pose
VELOCITY_KINDS = ("encoders", "wheel_rates", "gyro")


@dataclass(frozen=True)
class SensorModel:
    """One sensor of a plan.

    kind: a name of ``SENSOR_KINDS``; dim: the reading's length m; sp, rp, lm: the loop's
    numbers of this sensor, the range finders and the landmark camera; l, r: the robot's half
    wheel separation and wheel radius; beams, cb, sb (B,), starts, ends (K, 2), lengths (K,),
    normals (K, 2), marks (K', 2): the loop's arrays (sim.loop.Constants).
    """

    kind: str
    dim: int
    sp: sk.SensorParams
    rp: sk.RangeParams
    lm: sk.LandmarkParams
    l: float
    r: float
    beams: Array
    cb: Array
    sb: Array
    starts: Array
    ends: Array
    lengths: Array
    normals: Array
    marks: Array

    @property
    def code(self) -> int:
        return sk.SENSOR_KINDS.index(self.kind)

    @property
    def on_velocity(self) -> bool:
        """h reads V = (v, ω) (the wheel sensors), not the pose."""
        return self.kind in VELOCITY_KINDS

    @property
    def angular(self) -> NDArray[np.bool_]:
        """(dim,) which components are angles (their residuals are wrapped)."""
        return np.array([sk.is_angle(self.code, a) for a in range(self.dim)], dtype=bool)

    @property
    def max_range(self) -> float:
        """A reading at or beyond it carries no information (a range beam without return)."""
        return float(self.rp.max_range) if self.kind == "ranges" else float("inf")

    def landmark_xy(self, ids: ArrayLike) -> Array:
        """(…, 2) the map's positions of landmark ids (NaN for an id not in the map)."""
        i = np.asarray(ids, dtype=np.float64)
        ok = np.isfinite(i) & (i >= 0) & (i < self.marks.shape[0]) & (i == np.round(i))
        out = np.full(i.shape + (2,), np.nan)
        out[ok] = self.marks[i[ok].astype(np.int64)]
        return out

    def _poses(self, x: ArrayLike, landmark: ArrayLike | None) -> tuple[Array, Array, Array]:
        X = np.ascontiguousarray(np.asarray(x, dtype=np.float64).reshape(-1, 3))
        n = X.shape[0]
        if self.kind == "landmarks":
            if landmark is None:
                raise ValueError("the landmark sensor's h needs the landmark: landmark=(x, y)")
            L = np.broadcast_to(np.asarray(landmark, dtype=np.float64), (n, 2))
            return X, np.ascontiguousarray(L[:, 0]), np.ascontiguousarray(L[:, 1])
        return X, np.zeros(n), np.zeros(n)

    def _eval(self, x: ArrayLike, landmark: ArrayLike | None,
              jacobian: bool) -> tuple[Array, Array]:
        lead = np.shape(x)[:-1]
        if self.on_velocity:
            V = np.asarray(x, dtype=np.float64).reshape(-1, 2)
            H = np.zeros((2, 2))
            sk.velocity_jacobian(self.code, self.l, self.r, H)
            H = H[:self.dim]
            Z = V @ H.T
            return Z.reshape(*lead, self.dim), np.broadcast_to(H, (*lead, self.dim, 2)).copy()
        X, lx, ly = self._poses(x, landmark)
        Z = np.zeros((X.shape[0], self.dim))
        J = np.zeros((X.shape[0], self.dim, 3))
        sk.expected_all(self.code, X, lx, ly, self.sp, self.rp, self.lm, self.beams, self.cb,
                        self.sb, self.starts, self.ends, self.lengths, self.normals, Z, J,
                        jacobian, np.zeros((1, self.dim)), np.zeros(3))
        return Z.reshape(*lead, self.dim), J.reshape(*lead, self.dim, 3)

    def h(self, x: ArrayLike, landmark: ArrayLike | None = None) -> Array:
        """The noise-free reading of states (…, 3) poses (or (…, 2) velocities for the wheel
        sensors) → (…, dim); ``landmark`` (…, 2) or (2,): the landmark the reading names."""
        return self._eval(x, landmark, False)[0]

    def jacobian(self, x: ArrayLike, landmark: ArrayLike | None = None) -> Array:
        """∂h/∂x of states (…, 3) (or (…, 2)) → (…, dim, 3) (or (…, dim, 2))."""
        return self._eval(x, landmark, True)[1]

    def sigma(self, zhat: ArrayLike) -> Array:
        """The σ the filters assume per component of predicted readings (…, dim): constant,
        or for a range beam max(hypot(σ_abs, σ_rel ẑ), MIN_STD), for a landmark's range
        hypot(σ_range, σ_range_rel ẑ)."""
        Z = np.asarray(zhat, dtype=np.float64)
        flat = np.ascontiguousarray(np.broadcast_to(Z, Z.shape).reshape(-1, self.dim))
        out = np.empty_like(flat)
        sk.reading_sigmas(self.code, self.sp, self.rp, self.lm, flat, out)
        return out.reshape(Z.shape)

    def R(self, zhat: ArrayLike) -> Array:
        """(…, dim, dim) the assumed R at predicted readings (diagonal)."""
        s = self.sigma(zhat)
        return s[..., :, None] ** 2 * np.eye(self.dim)


def sensor_models(lp: object, cs: object) -> dict[str, SensorModel]:
    """Every sensor's model of a plan's loop parameters ``lp`` (sim.loop.LoopParams) and
    constants ``cs`` (sim.loop.Constants), by kind."""
    out = {}
    for j, kind in enumerate(sk.SENSOR_KINDS):
        sp = lp.sensors[j]  # type: ignore[attr-defined]
        out[kind] = SensorModel(
            kind, int(sp.dim), sp, lp.rng, lp.lm,  # type: ignore[attr-defined]
            float(lp.plant.l), float(lp.plant.r), *(np.ascontiguousarray(getattr(cs, a))  # type: ignore[attr-defined]
                                                     for a in ("beams", "cb", "sb", "starts",
                                                               "ends", "lengths", "normals",
                                                               "marks")))
    return out
