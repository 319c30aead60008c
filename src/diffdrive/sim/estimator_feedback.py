"""Seed 1's estimated-feedback loop: a KF on V and a UKF (or EKF) on P, batched.

Xu, Yang and Gadsden (2020) and model.md §7:

- **KF on V = (v, ω).** Input τ, prediction V_{k+1} = V_k + Δt M⁻¹B̄ τ_k, measurement
  z = V + β from the wheel encoders (H = I). Q = Δt² M⁻¹B̄ diag(σ_τ², σ_τ²) (M⁻¹B̄)ᵀ: the torque
  disturbance τ_d mapped to the velocity.
- **UKF on P = (x, y, θ).** Input V̂ (the KF's posterior), prediction
  P_{k+1} = P_k + Δt (v̂ cos θ, v̂ sin θ, ω̂), measurement z = P + γ (pose sensor, h = I), and
  optionally an absolute heading. By default V̂ here is the trapezoid (V̂_k + V̂_{k+1})/2, the
  velocity the pose actually moved with over the step; ``velocity_input = "posterior"`` uses
  V̂_{k+1} as the seed writes it, which lags by Δt/2 and makes the UKF optimistic.
- **How the UKF's process noise accounts for V̂'s uncertainty.** The prediction is linear in V̂
  with G(θ) = Δt [[cos θ, 0], [sin θ, 0], [0, 1]], so an error δV with covariance P_V (the KF's
  posterior covariance) enters the pose as G δV. The UKF's Q is therefore
  Q_k = G(θ̂) P_V,k G(θ̂)ᵀ + diag(process_pose_std²), the second term for slip and model error.
  Q changes every step with θ̂ and P_V.

The controller computes its errors from P̂, and the torque law uses V̂.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from diffdrive.control.backstepping import wrap_angle
from diffdrive.estimation import (
    CovarianceError,
    MerweScaledSigmaPoints,
    angle_residual,
    circular_mean,
    ekf_predict,
    ekf_update,
    inv_spd,
    kf_predict,
    kf_update,
    ukf_predict,
    ukf_update,
)
from diffdrive.models import RobotParams, input_matrix
from diffdrive.scenario.schema import Scenario
from diffdrive.sim.faults import FaultStream, SensorFaultModel

Array = NDArray[np.float64]

# Noise channels this feedback draws per step, in order (always drawn, see engine).
ENCODER_DIM, POSE_DIM, HEADING_DIM = 2, 3, 1
NOISE_DIM = ENCODER_DIM + POSE_DIM + HEADING_DIM
# Floors of assumed noise: a filter told "no noise" would be singular.
MIN_STD = 1e-6
# An estimate this far from anything sensible counts as divergence.
DIVERGENCE_M = 1e6

_RES_POSE = angle_residual(2)
_MEAN_POSE = circular_mean(2)
_RES_HEADING = angle_residual(0)
_MEAN_HEADING = circular_mean(0)

CHANNELS = ("x_hat", "y_hat", "theta_hat", "v_hat", "omega_hat", "P_xx", "P_yy", "P_thth",
            "P_xy", "P_vv", "P_ww", "nees")


def fx_pose(sigmas: Array, dt: float, u: Array) -> Array:
    """Euler step of the unicycle for sigma points (N, S, 3) with V̂ = u (N, 2)."""
    v, w = u[:, None, 0], u[:, None, 1]
    th = sigmas[..., 2]
    return np.stack([sigmas[..., 0] + dt * v * np.cos(th), sigmas[..., 1] + dt * v * np.sin(th),
                     th + dt * w], axis=-1)


def hx_pose(sigmas: Array) -> Array:
    return sigmas


def hx_heading(sigmas: Array) -> Array:
    return sigmas[..., 2:3]


def _f_ekf(x: Array, u: Array, dt: float) -> Array:
    return fx_pose(x[:, None, :], dt, u)[:, 0, :]


def _F_ekf(x: Array, u: Array, dt: float) -> Array:
    """∂f/∂P of the Euler unicycle step: the only non-trivial column is θ's."""
    F = np.tile(np.eye(3), (x.shape[0], 1, 1))
    F[:, 0, 2] = -dt * u[:, 0] * np.sin(x[:, 2])
    F[:, 1, 2] = dt * u[:, 0] * np.cos(x[:, 2])
    return F


def _identity(x: Array) -> Array:
    return x


def _H_pose(x: Array) -> Array:
    return np.broadcast_to(np.eye(3), (x.shape[0], 3, 3))


def _heading(x: Array) -> Array:
    return x[:, 2:3]


def _H_heading(x: Array) -> Array:
    return np.broadcast_to(np.array([[0.0, 0.0, 1.0]]), (x.shape[0], 1, 3))


def _period(rate: float | None, dt: float) -> int:
    return 1 if rate is None else int(round(1.0 / (rate * dt)))


class EstimatorFeedback:
    """KF on V + UKF/EKF on P for N members; the controller sees (P̂, V̂)."""

    is_truth = False
    noise_dim = NOISE_DIM
    channels = CHANNELS

    def __init__(self, s: Scenario, p: RobotParams, n: int,
                 seeds: Sequence[int] | None = None) -> None:
        self.s, self.p, self.n = s, p, n
        e, sens = s.estimation, s.sensors
        self.dt = s.dt
        self.MB = input_matrix(p)
        tq = s.robot.torque_noise_std if e.torque_noise_std is None else e.torque_noise_std
        tq = max(tq, MIN_STD)
        self.Q_kf = (s.dt**2) * self.MB @ np.diag([tq**2, tq**2]) @ self.MB.T + 1e-9 * np.eye(2)
        self.B_kf = s.dt * self.MB
        enc = sens.encoders
        self.sig_enc = np.array([enc.sigma_v, enc.sigma_omega])
        self.R_enc = np.diag(np.maximum(self.sig_enc, MIN_STD) ** 2)
        ps = sens.pose
        self.sig_pose = np.array([ps.sigma_xy, ps.sigma_xy, ps.sigma_theta])
        self.R_pose = np.diag(np.maximum(self.sig_pose, MIN_STD) ** 2)
        hs = sens.heading
        self.R_head = np.array([[max(hs.sigma, MIN_STD) ** 2]])
        self.per = {"enc": _period(enc.rate_hz, s.dt), "pose": _period(ps.rate_hz, s.dt),
                    "head": _period(hs.rate_hz, s.dt)}
        self.Q_slip = np.diag(np.asarray(e.process_pose_std) ** 2)
        self.points = MerweScaledSigmaPoints(3, e.alpha, e.beta, e.kappa)
        self.use_ekf = e.pose_filter == "ekf"
        self.midpoint = e.velocity_input == "midpoint"
        # online estimation metrics
        self.sum_sq_pos = np.zeros(n)
        self.max_pos = np.zeros(n)
        self.sum_sq_th = np.zeros(n)
        self.sum_nees = np.zeros(n)
        self.sum_nis = np.zeros(n)
        self.nis_count = np.zeros(n, dtype=np.int64)
        self.count = np.zeros(n, dtype=np.int64)
        self.repairs = np.zeros(n, dtype=np.int64)
        self._nees = np.zeros(n)
        self._bad = np.zeros(n, dtype=bool)
        # per-step sums over the batch, for run-averaged NEES/NIS against χ² bounds
        T = s.steps + 1
        self.nees_t = np.zeros(T)
        self.nees_n = np.zeros(T, dtype=np.int64)
        self.nis_t = np.zeros(T)
        self.nis_n = np.zeros(T, dtype=np.int64)
        # faults and the defences against them
        self.f_enc = SensorFaultModel(sens.encoders.faults, ENCODER_DIM, n)
        self.f_pose = SensorFaultModel(sens.pose.faults, POSE_DIM, n, position_only=True)
        self.f_head = SensorFaultModel(sens.heading.faults, HEADING_DIM, n)
        faulty = self.f_enc.active or self.f_pose.active or self.f_head.active
        self.fault_stream = (FaultStream(seeds if seeds is not None else range(n),
                                         (ENCODER_DIM, POSE_DIM, HEADING_DIM), s.steps + 1)
                             if faulty else None)
        self.gate = {d: float(chi2.ppf(e.gate_prob, d)) for d in (1, 2, 3)} \
            if e.gate_prob is not None else None
        self.rejected = np.zeros(n, dtype=np.int64)

    # -- life cycle -------------------------------------------------------------------------
    def start(self, pose: Array, V: Array, eps0: Array, nominal: Array | None = None) -> None:
        e = self.s.estimation
        nominal = pose if nominal is None else nominal
        self.x = nominal + eps0 * np.asarray(e.initial_error_std)
        var0 = (np.asarray(self.s.robot.initial_pose_std) ** 2
                + np.asarray(e.initial_error_std) ** 2)
        self.P = np.tile(np.diag(np.maximum(var0, e.initial_variance_floor)), (self.n, 1, 1))
        self.V = np.tile(np.asarray(self.s.robot.initial_velocity, float), (self.n, 1))
        self.PV = np.tile(np.diag([e.initial_variance_floor] * 2), (self.n, 1, 1))

    def estimate(self, pose: Array, V: Array) -> tuple[Array, Array]:
        return self.x, self.V

    def after_plant(self, step: int, pose: Array, V: Array, tau: Array, eps: Array,
                    alive: NDArray[np.bool_]) -> None:
        """Sensors on the new true state, then KF and UKF (or EKF) updates.

        A member whose filter fails (a typed CovarianceError naming it) is stopped, and the
        step is redone for the others: one member's failure never freezes the batch. Stopped
        members go through the filters on harmless stand-in values, which are discarded.
        """
        fl = self.fault_stream.step() if self.fault_stream is not None else None
        for _ in range(8):
            dead = ~alive | self._bad
            saved = (self.x, self.P, self.V, self.PV)
            if dead.any():
                d1, d2 = dead[:, None], dead[:, None, None]
                self.x = np.where(d1, 0.0, self.x)
                self.P = np.where(d2, 1e-2 * np.eye(3), self.P)
                self.V = np.where(d1, 0.0, self.V)
                self.PV = np.where(d2, 1e-2 * np.eye(2), self.PV)
                pose, V, tau = (np.where(d1, 0.0, a) for a in (pose, V, tau))
            failed: int | None = -1
            try:
                self._filter_step(step, pose, V, tau, eps, alive & ~self._bad, fl)
            except CovarianceError as exc:
                failed = exc.member
            if dead.any():  # stopped members keep their last estimates
                self.x = np.where(d1, saved[0], self.x)
                self.P = np.where(d2, saved[1], self.P)
                self.V = np.where(d1, saved[2], self.V)
                self.PV = np.where(d2, saved[3], self.PV)
            if failed == -1:
                return
            if failed is None:
                break
            self._bad[failed] = True
        self._bad |= alive

    def _filter_step(self, step: int, pose: Array, V: Array, tau: Array, eps: Array,
                     alive: NDArray[np.bool_], fl: list[Array] | None) -> None:
        enc_eps = eps[:, :ENCODER_DIM]
        pose_eps = eps[:, ENCODER_DIM:ENCODER_DIM + POSE_DIM]
        head_eps = eps[:, ENCODER_DIM + POSE_DIM:]
        kp = kf_predict(self.V, self.PV, np.eye(2), self.Q_kf, self.B_kf, tau, step=step)
        Vx, PV = kp.x, kp.P
        rep = kp.repaired.copy()
        if step % self.per["enc"] == 0:
            z = V + enc_eps * self.sig_enc
            got = None
            if fl is not None:
                z, got = self.f_enc.apply(z, fl[0], alive)

            def enc_update(mask: Any, Vx: Array = Vx, PV: Array = PV, z: Array = z) -> Any:
                return kf_update(Vx, PV, z, np.eye(2), self.R_enc, mask=mask, step=step)

            ku = self._gated(enc_update, got, ENCODER_DIM, alive)
            Vx, PV = ku.x, ku.P
            rep |= ku.repaired
        # the pose moved with V's average over the step; the posterior V̂_{k+1} alone lags
        # by Δt/2 and makes the UKF optimistic (NEES ≈ 4.7 instead of 3 on paper-straight)
        V_in = 0.5 * (self.V + Vx) if self.midpoint else Vx
        x, P = self._pose_predict(V_in, PV, step)
        rep |= self._rep
        if self.s.sensors.pose.enabled and step % self.per["pose"] == 0:
            z = pose + pose_eps * self.sig_pose
            got = None
            if fl is not None:
                z, got = self.f_pose.apply(z, fl[1], alive)
            z[:, 2] = wrap_angle(z[:, 2])

            def pose_update(mask: Any, x: Array = x, P: Array = P, z: Array = z) -> Any:
                return self._pose_update(x, P, z, step, mask)

            r = self._gated(pose_update, got, POSE_DIM, alive)
            x, P, nis = r.x, r.P, r.nis
            rep |= r.repaired
            used = alive & r.measured
            self.sum_nis += np.where(used, nis, 0.0)
            self.nis_count += used
            self.nis_t[step] = np.sum(nis[used])
            self.nis_n[step] = int(used.sum())
        if self.s.sensors.heading.enabled and step % self.per["head"] == 0:
            z = pose[:, 2:3] + head_eps * np.sqrt(self.R_head[0, 0])
            got = None
            if fl is not None:
                z, got = self.f_head.apply(z, fl[2], alive)
            z = wrap_angle(z)

            def head_update(mask: Any, x: Array = x, P: Array = P, z: Array = z) -> Any:
                return self._heading_update(x, P, z, step, mask)

            r = self._gated(head_update, got, HEADING_DIM, alive)
            x, P = r.x, r.P
            rep |= r.repaired
        keep = alive[:, None]
        self.V = np.where(keep, Vx, self.V)
        self.PV = np.where(keep[:, :, None], PV, self.PV)
        self.x = np.where(keep, x, self.x)
        self.P = np.where(keep[:, :, None], P, self.P)
        self.repairs += rep & alive

    def _pose_predict(self, Vx: Array, PV: Array, step: int) -> tuple[Array, Array]:
        dt = self.dt
        th = self.x[:, 2]
        G = np.zeros((self.n, 3, 2))
        G[:, 0, 0] = dt * np.cos(th)
        G[:, 1, 0] = dt * np.sin(th)
        G[:, 2, 1] = dt
        Q = G @ PV @ np.swapaxes(G, 1, 2) + self.Q_slip
        r: Any
        if self.use_ekf:
            r = ekf_predict(self.x, self.P, _f_ekf, _F_ekf, Q, fx_args={"u": Vx, "dt": dt},
                            step=step)
        else:
            r = ukf_predict(self.x, self.P, fx_pose, self.points, dt, Q, fx_args={"u": Vx},
                            x_mean_fn=_MEAN_POSE, residual_x=_RES_POSE, step=step)
        self._rep = r.repaired
        return r.x, r.P

    def _gated(self, update: Any, got: NDArray[np.bool_] | None, dof: int,
               alive: NDArray[np.bool_]) -> Any:
        """Run ``update(mask)``; with a NIS gate, reject the members whose innovation is too
        unlikely and run it again without them (they get a predict-only step)."""
        r = update(got)
        if self.gate is None:
            return r
        measured = r.measured
        reject = measured & (r.nis > self.gate[dof])
        if not reject.any():
            return r
        self.rejected += reject & alive
        return update(measured & ~reject)

    def _pose_update(self, x: Array, P: Array, z: Array, step: int, mask: Any = None) -> Any:
        if self.use_ekf:
            return ekf_update(x, P, z, _identity, _H_pose, self.R_pose, residual_z=_RES_POSE,
                              mask=mask, step=step)
        return ukf_update(x, P, z, hx_pose, self.points, self.R_pose, z_mean_fn=_MEAN_POSE,
                          residual_x=_RES_POSE, residual_z=_RES_POSE, mask=mask, step=step)

    def _heading_update(self, x: Array, P: Array, z: Array, step: int, mask: Any = None) -> Any:
        if self.use_ekf:
            return ekf_update(x, P, z, _heading, _H_heading, self.R_head,
                              residual_z=_RES_HEADING, mask=mask, step=step)
        return ukf_update(x, P, z, hx_heading, self.points, self.R_head,
                          z_mean_fn=_MEAN_HEADING, residual_x=_RES_POSE,
                          residual_z=_RES_HEADING, mask=mask, step=step)

    # -- metrics and logs -------------------------------------------------------------------
    def accumulate(self, step: int, st: Any, alive: NDArray[np.bool_]) -> None:
        err = self.x - st.pose
        err[:, 2] = wrap_angle(err[:, 2])
        d2 = err[:, 0] ** 2 + err[:, 1] ** 2
        self._nees = np.einsum("ni,nij,nj->n", err, inv_spd(self.P), err)
        self.sum_sq_pos += np.where(alive, d2, 0.0)
        self.max_pos = np.where(alive, np.maximum(self.max_pos, np.sqrt(d2)), self.max_pos)
        self.sum_sq_th += np.where(alive, err[:, 2] ** 2, 0.0)
        self.sum_nees += np.where(alive, self._nees, 0.0)
        self.count += alive
        self.nees_t[step] = np.sum(self._nees[alive])
        self.nees_n[step] = int(alive.sum())

    def log(self) -> dict[str, Array]:
        P, PV = self.P, self.PV
        return {"x_hat": self.x[:, 0], "y_hat": self.x[:, 1], "theta_hat": self.x[:, 2],
                "v_hat": self.V[:, 0], "omega_hat": self.V[:, 1], "P_xx": P[:, 0, 0],
                "P_yy": P[:, 1, 1], "P_thth": P[:, 2, 2], "P_xy": P[:, 0, 1],
                "P_vv": PV[:, 0, 0], "P_ww": PV[:, 1, 1], "nees": self._nees}

    def metrics(self) -> dict[str, Array]:
        c = np.maximum(self.count, 1)
        return {
            "rmse_estimation_position_m": np.sqrt(self.sum_sq_pos / c),
            "max_estimation_position_error_m": self.max_pos,
            "rmse_estimation_heading_rad": np.sqrt(self.sum_sq_th / c),
            "nees_mean": self.sum_nees / c,
            "nis_mean": self.sum_nis / np.maximum(self.nis_count, 1),
            "covariance_repairs": self.repairs,
            "dropouts": self.f_enc.dropouts + self.f_pose.dropouts + self.f_head.dropouts,
            "outliers_injected": (self.f_enc.outliers + self.f_pose.outliers
                                  + self.f_head.outliers),
            "gate_rejections": self.rejected,
        }

    def failed(self) -> NDArray[np.bool_] | None:
        bad = self._bad | ~np.isfinite(self.x).all(axis=1) | (
            np.abs(self.x[:, :2]).max(axis=1) > DIVERGENCE_M)
        return bad if bad.any() else None

    def extras(self) -> dict[str, Any]:
        """Run-averaged NEES (3 dof) and pose-sensor NIS (3 dof) per step, (steps + 1,)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return {"consistency": {
                "nees_avg": np.where(self.nees_n > 0, self.nees_t / np.maximum(self.nees_n, 1),
                                     np.nan),
                "nis_avg": np.where(self.nis_n > 0, self.nis_t / np.maximum(self.nis_n, 1),
                                    np.nan),
                "runs": int(self.nees_n.max()), "nees_dof": 3, "nis_dof": 3}}
