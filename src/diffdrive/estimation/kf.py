"""Linear Kalman filter, batched over N independent members (FilterPy-compatible names).

Predict: x ← F x + B u, P ← F P Fᵀ + Q. Update (Joseph form, valid for any gain and
numerically robust; FilterPy uses it too):

    y = z − H x,  S = H P Hᵀ + R,  K = P Hᵀ S⁻¹,  x ← x + K y,
    P ← (I − K H) P (I − K H)ᵀ + K R Kᵀ.

Matrices F, B, H, Q, R may be shared ((n, n) etc.) or per member ((N, n, n) etc.).
Covariances are symmetrised and, if not positive definite, repaired and counted (see
:mod:`diffdrive.estimation.linalg`).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from diffdrive.estimation import _tcore as tc
from diffdrive.estimation._base import (
    FilterBase,
    Owned,
    as_batch_vec,
    as_batch_z,
    as_cov,
    as_mask,
    as_mat,
)
from diffdrive.estimation._tcore import CovarianceError

__all__ = ["KFPrediction", "KFUpdate", "KalmanFilter", "kf_predict", "kf_update"]

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


class KFPrediction(NamedTuple):
    """Result of :func:`kf_predict` / :func:`~diffdrive.estimation.ekf.ekf_predict`."""

    x: Array  #: (N, n) prior mean
    P: Array  #: (N, n, n) prior covariance
    repaired: BoolArray  #: (N,) members whose covariance needed a repair


class KFUpdate(NamedTuple):
    """Result of :func:`kf_update` / :func:`~diffdrive.estimation.ekf.ekf_update`."""

    x: Array  #: (N, n) posterior mean
    P: Array  #: (N, n, n) posterior covariance
    y: Array  #: (N, m) innovation; 0 where not measured
    S: Array  #: (N, m, m) innovation covariance
    SI: Array  #: (N, m, m) its inverse
    K: Array  #: (N, n, m) gain; 0 where not measured
    nis: Array  #: (N,) yᵀ S⁻¹ y; 0 where not measured
    measured: BoolArray  #: (N,) members that used a measurement
    repaired: BoolArray  #: (N,) members whose P or S needed a repair


class Correction(NamedTuple):
    """Component-major correction result (internal)."""

    x: Array
    P: Array
    y: Array
    S: Array
    SI: Array
    K: Array
    nis: Array
    measured: BoolArray
    repaired: BoolArray

    def public(self) -> KFUpdate:
        return KFUpdate(
            self.x.T, tc.mat_N(self.P), self.y.T, tc.mat_N(self.S), tc.mat_N(self.SI),
            tc.mat_N(self.K), self.nis, self.measured, self.repaired,
        )


def predict_core(
    xT: Array, PT: Array, F: Array, QT: Array | None, BuT: Array | None, step: int | None
) -> tuple[Array, Array, BoolArray]:
    """x ← F x (+ B u), P ← F P Fᵀ (+ Q), component-major; F: (n, n) or (n, n, N)."""
    xp = tc.mv(F, xT)
    if BuT is not None:
        xp = xp + BuT
    tc.check_finite(xp, "predicted state", step)
    Pp = tc.mm_t(tc.mm(F, PT), F)
    if QT is not None:
        Pp = Pp + tc.bcast(QT)
    Pp, _, rep = tc.chol_repair(Pp, step)
    return xp, Pp, rep


def correct_core(
    xT: Array,
    PT: Array,
    yT: Array,
    H: Array,
    RT: Array,
    mask: BoolArray | None,
    step: int | None,
    MT: Array | None = None,
) -> Correction:
    """Joseph-form correction given the innovation yT: (m, N), H: (m, n) or (m, n, N).

    ``MT`` (n, m[, N]): cross covariance E[e⁻ vᵀ] of the prior error and the measurement
    noise (correlated noise; Simon, *Optimal State Estimation*, 2006, §7.1). Then
    S = H P Hᵀ + H M + Mᵀ Hᵀ + R, K = (P Hᵀ + M) S⁻¹ and the Joseph form gains the terms
    −(I − K H) M Kᵀ − K Mᵀ (I − K H)ᵀ, which keeps it valid for any gain.
    """
    n, N = xT.shape
    PHT = tc.mm_t(PT, H)  # P Hᵀ (n, m, N)
    S_raw = tc.mm(H, PHT) + tc.bcast(RT)
    if MT is not None:
        HM = tc.mm(H, MT)
        S_raw = S_raw + HM + HM.swapaxes(0, 1)
        PHT = PHT + tc.bcast(MT)
    ST, SIT, repS = tc.inv_repair(S_raw, step)
    KT = tc.mm(PHT, SIT)
    measured = np.ones(N, dtype=bool) if mask is None else mask
    if mask is not None:
        yT = np.where(mask, yT, 0.0)
        KT = np.where(mask, KT, 0.0)
    x_new = xT + tc.mv(KT, yT)
    I_KH = tc.bcast(np.eye(n)) - tc.mm(KT, H)
    P_new = tc.mm_t(tc.mm(I_KH, PT), I_KH) + tc.mm_t(tc.mm(KT, RT), KT)
    if MT is not None:
        C = tc.mm_t(tc.mm(I_KH, MT), KT)  # (I − K H) M Kᵀ
        P_new = P_new - C - C.swapaxes(0, 1)
    tc.check_finite(x_new, "updated state", step)
    P_new, _, rep = tc.chol_repair(P_new, step)
    if mask is not None:
        P_new = np.where(mask, P_new, PT)
    nis = tc.quad(yT, SIT)
    return Correction(x_new, P_new, yT, ST, SIT, KT, nis, measured, rep | (repS & measured))


def _unbatch(t: Any, batched: bool) -> Any:
    return t if batched else type(t)(*(v[0] for v in t))


def _state(x: ArrayLike, P: ArrayLike) -> tuple[Array, Array, bool, int, int]:
    xa = np.asarray(x, dtype=np.float64)
    Pa = np.asarray(P, dtype=np.float64)
    n = Pa.shape[-1] if Pa.ndim >= 2 else (xa.shape[-1] if xa.ndim else 1)
    if n > 1 and xa.shape == (n, 1):
        xa = xa[:, 0]  # a FilterPy-style column state of one member, not N = n members
    xb, batched = as_batch_vec(xa, n, "x")
    N, n = xb.shape
    Pb = np.broadcast_to(as_cov(P, n, N, "P"), (N, n, n))
    return tc.vec_T(xb), tc.mat_T(Pb), batched, N, n


def kf_predict(
    x: ArrayLike,
    P: ArrayLike,
    F: ArrayLike,
    Q: ArrayLike | None = None,
    B: ArrayLike | None = None,
    u: ArrayLike | None = None,
    step: int | None = None,
) -> KFPrediction:
    """Kalman time update x ← F x + B u, P ← F P Fᵀ + Q.

    Parameters
    ----------
    x : (n,) or (N, n)
    P : (n, n) or (N, n, n)
    F : (n, n) or (N, n, n)
    Q : (n, n) or (N, n, n), optional
    B : (n, k) or (N, n, k), optional
    u : (k,) or (N, k), optional
    step : int, optional
        Reported in errors.

    Returns
    -------
    KFPrediction
        ``x`` (N, n), ``P`` (N, n, n), ``repaired`` (N,); unbatched input drops N.
    """
    xT, PT, batched, N, n = _state(x, P)
    FT = tc.mat_T(as_mat(F, n, n, N, "F"))
    QT = None if Q is None else tc.mat_T(as_cov(Q, n, N, "Q"))
    BuT = None
    if B is not None and u is not None:
        ua = np.asarray(u, dtype=np.float64)
        ub, _ = as_batch_vec(ua, ua.shape[-1] if ua.ndim else 1, "u")
        ub = np.broadcast_to(ub, (N, ub.shape[1]))
        BuT = tc.mv(tc.mat_T(as_mat(B, n, ub.shape[1], N, "B")), tc.vec_T(ub))
    xp, Pp, rep = predict_core(xT, PT, FT, QT, BuT, step)
    return _unbatch(KFPrediction(xp.T, tc.mat_N(Pp), rep), batched)  # type: ignore[no-any-return]


def kf_update(
    x: ArrayLike,
    P: ArrayLike,
    z: ArrayLike,
    H: ArrayLike,
    R: ArrayLike,
    mask: ArrayLike | None = None,
    step: int | None = None,
) -> KFUpdate:
    """Kalman measurement update, Joseph form.

    Parameters
    ----------
    x : (n,) or (N, n)
    P : (n, n) or (N, n, n)
    z : (m,) or (N, m)
        Rows with ``mask`` False are not read (may be NaN).
    H : (m, n) or (N, m, n)
    R : (m, m) or (N, m, m)
    mask : (N,) bool, optional
        Members with a measurement; the others keep (x, P) with y = 0, K = 0, nis = 0.
    step : int, optional
        Reported in errors.

    Returns
    -------
    KFUpdate
        See :class:`KFUpdate`; unbatched input drops N.
    """
    xT, PT, batched, N, n = _state(x, P)
    Ha = np.asarray(H, dtype=np.float64)
    m = Ha.shape[-2]
    HT = tc.mat_T(as_mat(Ha, m, n, N, "H"))
    zT = tc.vec_T(as_batch_z(z, m, N))
    mk = as_mask(mask, N)
    if mk is not None:
        zT = np.where(mk, zT, 0.0)
    yT = zT - tc.mv(HT, xT)
    r = correct_core(xT, PT, yT, HT, tc.mat_T(as_cov(R, m, N, "R")), mk, step)
    return _unbatch(r.public(), batched)  # type: ignore[no-any-return]


class KalmanFilter(FilterBase):
    """Batched linear Kalman filter.

    Parameters
    ----------
    dim_x, dim_z : int
        State and measurement dimensions n, m.
    dim_u : int
        Control dimension k (0: no control; ``B`` is then None).
    batch : int, optional
        Number N of independent members; ``None`` for a single unbatched filter.

    Attributes
    ----------
    x (N, n), P (N, n, n), F (n, n) | (N, n, n), B (n, k) | (N, n, k) | None,
    H (m, n) | (N, m, n), Q, R, and the innovation / repair attributes of the base class
    (y, S, SI, K, nis, log_likelihood, measured, repairs, last_repaired, step, x_prior,
    P_prior, x_post, P_post). Without ``batch`` the leading N is dropped.
    """

    F = Owned(doc="state transition (n, n) or (N, n, n)")
    B = Owned(optional=True, doc="control matrix (n, k) or (N, n, k), or None")
    H = Owned(doc="measurement matrix (m, n) or (N, m, n)")
    M = Owned(doc="process-measurement cross covariance (n, m) or (N, n, m), for update_correlated")

    def __init__(self, dim_x: int, dim_z: int, dim_u: int = 0, batch: int | None = None) -> None:
        super().__init__(dim_x, dim_z, batch)
        self.dim_u = int(dim_u)
        self.F = np.eye(dim_x)
        self.B = np.zeros((dim_x, dim_u)) if dim_u > 0 else None
        self.H = np.zeros((dim_z, dim_x))
        self.M = np.zeros((dim_x, dim_z))

    def predict(
        self,
        u: ArrayLike | None = None,
        B: ArrayLike | None = None,
        F: ArrayLike | None = None,
        Q: ArrayLike | None = None,
    ) -> None:
        """x ← F x + B u, P ← F P Fᵀ + Q; ``step`` += 1.

        Parameters
        ----------
        u : (k,) or (N, k), optional
        B : (n, k) or (N, n, k), optional
            Overrides ``self.B`` for this call.
        F : (n, n) or (N, n, n), optional
            Overrides ``self.F``.
        Q : (n, n) or (N, n, n), optional
            Overrides ``self.Q``.
        """
        step = self.step + 1
        n = self.dim_x
        FT = self._mat_T(self.F if F is None else F, n, n, "F")
        QT = self._cov_T(self.Q if Q is None else Q, n, "Q")
        Bm = self.B if B is None else B
        BuT = None
        if Bm is not None and u is not None:
            ub = self._u_T(u)
            BuT = tc.mv(self._mat_T(Bm, n, ub.shape[1], "B"), tc.vec_T(ub))
        try:
            xp, Pp, rep = predict_core(self.__dict__["_x"], self.__dict__["_P"], FT, QT, BuT, step)
        except CovarianceError as exc:
            raise self._wrap_error(exc, step) from None
        self._commit_prior(xp, Pp)
        self._record(rep)
        self.step = step

    def update(
        self,
        z: ArrayLike | None,
        R: ArrayLike | None = None,
        H: ArrayLike | None = None,
        mask: ArrayLike | None = None,
        M: ArrayLike | None = None,
    ) -> None:
        """Joseph-form measurement update.

        Parameters
        ----------
        z : (m,) or (N, m), or None
            ``None``: no measurement — the prior becomes the posterior, y, K, nis zeroed.
        R : (m, m) or (N, m, m), optional
            Overrides ``self.R``.
        H : (m, n) or (N, m, n), optional
            Overrides ``self.H``.
        mask : (N,) bool, optional
            Members with a measurement (others keep the prior; y = 0, K = 0, nis = 0).
        M : (n, m) or (N, n, m), optional
            Cross covariance of the prior error and the measurement noise (correlated
            noise, see :func:`correct_core`); None: uncorrelated.
        """
        if z is None:
            self._no_measurement()
            return
        N, n, m = self.batch, self.dim_x, self.dim_z
        MT = None if M is None else self._mat_T(M, n, m, "M")
        HT = self._mat_T(self.H if H is None else H, m, n, "H")
        RT = self._cov_T(self.R if R is None else R, m, "R")
        zb = as_batch_z(z, m, N)
        mk = as_mask(mask, N)
        zT = tc.vec_T(zb)
        if mk is not None:
            zT = np.where(mk, zT, 0.0)
        xT = self.__dict__["_x"]
        try:
            r = correct_core(
                xT, self.__dict__["_P"], zT - tc.mv(HT, xT), HT, RT, mk, self.step, MT
            )
        except CovarianceError as exc:
            raise self._wrap_error(exc, self.step) from None
        self._store_innovation(zb, r.y, r.S, r.SI, r.K, r.nis, r.measured)
        self._commit_post(r.x, r.P)
        self._record(r.repaired)

    def update_correlated(
        self,
        z: ArrayLike | None,
        R: ArrayLike | None = None,
        H: ArrayLike | None = None,
        mask: ArrayLike | None = None,
    ) -> None:
        """:meth:`update` with the cross covariance ``self.M`` of process and measurement noise."""
        self.update(z, R=R, H=H, mask=mask, M=self.M)
