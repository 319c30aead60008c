"""State estimators: the batched KF, EKF, UKF (additive and augmented) for users' own models,
and the loop's compiled filters and particle filter.

The general-purpose filters work on a leading batch axis N of independent filters
(x: (N, n), P: (N, n, n)); unbatched input (x: (n,), P: (n, n)) gives unbatched output.
Names and semantics follow FilterPy; the UKF equations are those of Wan & van der Merwe
(2000). They are numpy; ``loop``, ``particle`` and the Euler step of ``jacobians`` are numba
kernels (:mod:`diffdrive._jit`). Modules:

- :mod:`~diffdrive.estimation.ukf`: UKF classes and pure functions; the vectorised model
  convention and the repair / error reporting are described there;
- :mod:`~diffdrive.estimation.kf`, :mod:`~diffdrive.estimation.ekf`: linear and extended KF;
- :mod:`~diffdrive.estimation.imm`: the interacting multiple model estimator of linear modes,
  compiled per member (``IMMEstimator`` batched; ``velocity_modes`` the velocity KF's modes
  normal, slipping and stuck wheels);
- :mod:`~diffdrive.estimation.sigma_points`: Merwe, Julier and simplex points;
- :mod:`~diffdrive.estimation.smoothers`: RTS, unscented RTS and fixed-lag smoothers;
- :mod:`~diffdrive.estimation.angles`: residual / mean / add hooks for angle components;
- :mod:`~diffdrive.estimation.jacobians`: the robot's Euler step (the loop's) and its
  analytic Jacobians, batched;
- :mod:`~diffdrive.estimation.linalg`: batched Cholesky, repair, small SPD solves;
- :mod:`~diffdrive.estimation.loop`: the closed loop's KF, UKF and EKF as compiled kernels on
  one member's small arrays (``diffdrive.sim.loop`` runs them; the tests check them against
  the batched filters above and FilterPy);
- :mod:`~diffdrive.estimation.particle`: a batched particle filter (``ParticleFilter`` for any
  state, ``PoseParticleFilter`` for the loop's pose), imported from its module (not re-exported
  here).
"""

from diffdrive.estimation.ekf import ExtendedKalmanFilter, ekf_predict, ekf_update
from diffdrive.estimation.imm import IMMEstimator, VelocityModes, velocity_modes
from diffdrive.estimation.jacobians import (
    unicycle_jacobian_input,
    unicycle_jacobian_state,
    unicycle_step,
    wheel_jacobian_input,
    wheel_jacobian_state,
    wheel_rate_jacobian,
    wheel_step,
)
from diffdrive.estimation.kf import KalmanFilter, KFPrediction, KFUpdate, kf_predict, kf_update
from diffdrive.estimation.linalg import (
    CovarianceError,
    cholesky,
    det_spd,
    inv_spd,
    is_positive_definite,
    repair_covariance,
    solve_spd,
    symmetrize,
)
from diffdrive.estimation.sigma_points import (
    JulierSigmaPoints,
    MerweScaledSigmaPoints,
    SigmaPoints,
    SimplexSigmaPoints,
)
from diffdrive.estimation.smoothers import (
    FixedLagSmoother,
    SmootherResult,
    erts_smoother,
    rts_smoother,
    urts_smoother,
)
from diffdrive.estimation.ukf import (
    AugmentedUKFPrediction,
    AugmentedUnscentedKalmanFilter,
    UKFPrediction,
    UKFUpdate,
    UnscentedKalmanFilter,
    angle_add,
    angle_residual,
    aukf_predict,
    circular_mean,
    ukf_predict,
    ukf_update,
    unscented_transform,
    wrap_angle,
)

__all__ = [
    "AugmentedUKFPrediction",
    "AugmentedUnscentedKalmanFilter",
    "CovarianceError",
    "ExtendedKalmanFilter",
    "FixedLagSmoother",
    "IMMEstimator",
    "JulierSigmaPoints",
    "KFPrediction",
    "KFUpdate",
    "KalmanFilter",
    "MerweScaledSigmaPoints",
    "SigmaPoints",
    "SimplexSigmaPoints",
    "SmootherResult",
    "UKFPrediction",
    "UKFUpdate",
    "UnscentedKalmanFilter",
    "VelocityModes",
    "angle_add",
    "angle_residual",
    "aukf_predict",
    "cholesky",
    "circular_mean",
    "det_spd",
    "ekf_predict",
    "ekf_update",
    "inv_spd",
    "is_positive_definite",
    "kf_predict",
    "kf_update",
    "repair_covariance",
    "rts_smoother",
    "solve_spd",
    "symmetrize",
    "ukf_predict",
    "ukf_update",
    "unicycle_jacobian_input",
    "unicycle_jacobian_state",
    "unicycle_step",
    "unscented_transform",
    "urts_smoother",
    "velocity_modes",
    "erts_smoother",
    "wheel_jacobian_input",
    "wheel_jacobian_state",
    "wheel_rate_jacobian",
    "wheel_step",
    "wrap_angle",
]
