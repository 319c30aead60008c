"""FilterPy's ``IMMEstimator``: an interacting multiple model estimator over a bank of filters.

The filters are any with FilterPy's interface (``x``, ``P``, ``predict(u)``, ``update(z)``,
``likelihood`` or ``log_likelihood``): this package's KalmanFilter, ExtendedKalmanFilter,
UnscentedKalmanFilter, or FilterPy's own. The IMM's arithmetic (mixing, mode probabilities,
combination; Blom and Bar-Shalom, IEEE TAC 1988) is :mod:`diffdrive.estimation.imm`'s
compiled kernels on one member; each mode's step is its filter's. Where this departs from
FilterPy 2.0 (the prior's combination, ``update(None)``, likelihoods that underflow) is listed
in docs/api.md ("Coming from FilterPy").
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from diffdrive.estimation.imm import imm_work, mix, mixing_probabilities, mode_probabilities
from diffdrive.estimation.imm import moments as _moments

__all__ = ["IMMEstimator"]

Array = NDArray[np.float64]


def _log_likelihood(f: Any) -> float:
    """A filter's log-likelihood of its last update (from ``likelihood`` if it has no log)."""
    ll = getattr(f, "log_likelihood", None)
    if ll is None:
        lk = float(f.likelihood)
        return math.log(lk) if lk > 0.0 else -math.inf
    return float(ll)


class IMMEstimator:
    """FilterPy's ``IMMEstimator(filters, mu, M)``: same constructor, methods and attributes.

    Parameters
    ----------
    filters : sequence of r >= 2 filters with states of one shape
    mu : (r,) initial mode probabilities (normalised)
    M : (r, r) mode transition matrix, M[i, j] = P{mode j | mode i before} (FilterPy's code;
        rows sum to 1 for a Markov chain)

    Attributes
    ----------
    As FilterPy: filters, N (= r), mu (r,), M, cbar (r,) = μ M, omega (r, r) with
    omega[i, j] = M[i, j] μ_i / c̄_j, likelihood (r,) the filters' of the last update, x, P
    (the combination, x shaped as the filters'), x_prior, P_prior, x_post, P_post. In addition
    ``log_likelihood``: log Σ_j c̄_j Λ_j of the last update (the IMM's likelihood of z).
    """

    def __init__(self, filters: Sequence[Any], mu: ArrayLike, M: ArrayLike) -> None:
        if len(filters) < 2:
            raise ValueError("filters must contain at least two filters")
        r = len(filters)
        shape = np.shape(filters[0].x)
        for f in filters:
            if np.shape(f.x) != shape:
                raise ValueError("All filters must have the same state dimension")
        Ma = np.array(M, dtype=np.float64)
        if Ma.shape != (r, r) or not np.all(np.isfinite(Ma)) or np.any(Ma < 0.0):
            raise ValueError(f"M must be a finite non-negative ({r}, {r}) matrix, got "
                             f"shape {Ma.shape}")
        mua = np.array(mu, dtype=np.float64).reshape(-1)
        if mua.shape != (r,) or not np.all(np.isfinite(mua)) or np.any(mua < 0.0) or \
                not mua.sum() > 0.0:
            raise ValueError(f"mu must be {r} non-negative probabilities, not all 0")
        self.filters = filters
        self.mu = mua / np.sum(mua)
        self.M = Ma
        self.N = r
        self._n = int(np.size(filters[0].x))
        self._work = imm_work(r, self._n, 1)
        self.x = np.zeros(shape)
        self.P = np.zeros(np.shape(filters[0].P))
        self.likelihood = np.zeros(r)
        self.log_likelihood = 0.0
        self.omega = np.zeros((r, r))
        self.cbar = np.zeros(r)
        self._compute_mixing_probabilities()
        self._compute_state_estimate(self.mu)
        self.x_prior = self.x.copy()
        self.P_prior = self.P.copy()
        self.x_post = self.x.copy()
        self.P_post = self.P.copy()

    # -- internals --------------------------------------------------------------------------
    def _stack(self) -> tuple[Array, Array]:
        n = self._n
        X = np.array([np.asarray(f.x, dtype=np.float64).reshape(n) for f in self.filters])
        Pm = np.array([np.asarray(f.P, dtype=np.float64).reshape(n, n) for f in self.filters])
        return X, Pm

    def _compute_mixing_probabilities(self) -> None:
        cbar, omega = np.empty(self.N), np.empty((self.N, self.N))
        mixing_probabilities(np.array(self.mu, dtype=np.float64),
                             np.array(self.M, dtype=np.float64), cbar, omega)
        self.cbar, self.omega = cbar, omega

    def _compute_state_estimate(self, w: Array) -> None:
        """x, P ← the moments of the modes' mixture with weights w (normalised)."""
        X, Pm = self._stack()
        x, P = np.empty(self._n), np.empty((self._n, self._n))
        _moments(X, Pm, np.array(w / np.sum(w), dtype=np.float64), x, P)
        self.x = x.reshape(np.shape(self.x))
        self.P = P.reshape(np.shape(self.P))

    # -- FilterPy's API ---------------------------------------------------------------------
    def predict(self, u: Any = None) -> None:
        """Mix the filters' estimates (step 1, with the ω of the last update), predict each
        filter from its mixture (``f.predict(u)``), and combine the priors with the predicted
        mode probabilities c̄ into x, P (x_prior, P_prior). ``mu`` stays the last update's."""
        X, Pm = self._stack()
        mix(X, Pm, np.array(self.omega, dtype=np.float64), self._work)
        shape = np.shape(self.filters[0].x)
        for j, f in enumerate(self.filters):
            f.x = X[j].reshape(shape).copy()
            f.P = Pm[j].reshape(np.shape(f.P)).copy()
            if u is None:
                f.predict()
            else:
                f.predict(u)
        self._compute_state_estimate(self.cbar)
        self.x_prior = self.x.copy()
        self.P_prior = self.P.copy()

    def update(self, z: Any) -> None:
        """Update every filter with z, then the mode probabilities μ ∝ c̄ Λ, the mixing
        weights for the next predict, and the combination x, P (x_post, P_post).

        ``None``: no reading. The filters take ``update(None)`` and μ becomes c̄ (the
        predicted mode probabilities); ``likelihood`` is 1 for every mode.
        """
        r = self.N
        ll = np.zeros(r)
        for j, f in enumerate(self.filters):
            f.update(z)
            if z is not None:
                ll[j] = _log_likelihood(f)
        self.likelihood = (np.array([float(f.likelihood) for f in self.filters])
                           if z is not None else np.ones(r))
        mu = np.empty(r)
        self.log_likelihood = mode_probabilities(np.array(self.cbar, dtype=np.float64), ll, mu)
        self.mu = mu
        self._compute_mixing_probabilities()
        self._compute_state_estimate(self.mu)
        self.x_post = self.x.copy()
        self.P_post = self.P.copy()

    def __repr__(self) -> str:
        keys = ("x", "P", "x_prior", "P_prior", "x_post", "P_post", "N", "mu", "M", "cbar",
                "likelihood", "omega")
        return "IMMEstimator object\n" + "\n".join(f"{k} = {getattr(self, k)!r}" for k in keys)
