"""A drop-in for ``filterpy.kalman``: FilterPy users' code runs with only the import changed.

    from diffdrive.filterpy import KalmanFilter, UnscentedKalmanFilter, MerweScaledSigmaPoints

Same class and function names, signatures, defaults, shapes ((dim_x, 1) column states where
FilterPy keeps them), scalar semantics and attributes (``Saver`` records them) as FilterPy
2.0. The arithmetic is not reimplemented: every step calls the batched filters' cores of
:mod:`diffdrive.estimation` on one member, so covariances that lose positive definiteness
are repaired and counted (``repairs``) and non-finite ones raise
:class:`~diffdrive.estimation.linalg.CovarianceError`, where FilterPy raises ``LinAlgError``
or goes on with NaN. The remaining differences, with their reasons, are listed in
docs/api.md ("Coming from FilterPy"). To batch, move to :mod:`diffdrive.estimation`.
"""

from diffdrive.estimation.linalg import CovarianceError
from diffdrive.filterpy.ekf import ExtendedKalmanFilter
from diffdrive.filterpy.fixed_lag_smoother import FixedLagSmoother
from diffdrive.filterpy.imm import IMMEstimator
from diffdrive.filterpy.kalman_filter import (
    KalmanFilter,
    batch_filter,
    predict,
    predict_steadystate,
    rts_smoother,
    update,
    update_steadystate,
)
from diffdrive.filterpy.ukf import (
    JulierSigmaPoints,
    MerweScaledSigmaPoints,
    SimplexSigmaPoints,
    UnscentedKalmanFilter,
    unscented_transform,
)

__all__ = [
    "CovarianceError",
    "ExtendedKalmanFilter",
    "FixedLagSmoother",
    "IMMEstimator",
    "JulierSigmaPoints",
    "KalmanFilter",
    "MerweScaledSigmaPoints",
    "SimplexSigmaPoints",
    "UnscentedKalmanFilter",
    "batch_filter",
    "predict",
    "predict_steadystate",
    "rts_smoother",
    "unscented_transform",
    "update",
    "update_steadystate",
]
