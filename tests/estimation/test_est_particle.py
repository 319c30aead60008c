"""The batched particle filter: against Stone Soup's particle filter (an independent SMC
implementation) on the growth model of Gordon, Salmond & Smith (1993), against the Kalman
filter on a linear model, its resampling schemes' invariants, its degeneracy counts, and its
reproducibility."""

from __future__ import annotations

import math
from datetime import datetime, timedelta

import numpy as np
import pytest

from diffdrive.analysis.pcrlb import information_recursion
from diffdrive.components import MeasurementModel, PoseEstimator
from diffdrive.estimation import ExtendedKalmanFilter, kf_predict, kf_update
from diffdrive.estimation.particle import (
    ParticleFilter,
    PoseParticleFilter,
    regularisation_bandwidth,
    resample_indices,
)

T_GSS, Q_GSS, R_GSS = 50, 10.0, 1.0


def gss_f(x, k):
    """x_{k+1} = x_k/2 + 25 x_k/(1 + x_k²) + 8 cos(1.2 k) (Gordon et al. 1993, eq. 17)."""
    return 0.5 * x + 25.0 * x / (1.0 + x**2) + 8.0 * np.cos(1.2 * k)


def gss_data(seed, T=T_GSS):
    rng = np.random.default_rng(seed)
    x = np.zeros(T)
    x[0] = 2.0 * rng.standard_normal()
    for k in range(1, T):  # X_k = f(X_{k−1}, k − 1) + w, the first reading at k = 0
        x[k] = gss_f(x[k - 1], k - 1) + math.sqrt(Q_GSS) * rng.standard_normal()
    return x, x**2 / 20.0 + math.sqrt(R_GSS) * rng.standard_normal(T)


def gss_loglik(X, z):
    return -0.5 * (z - X[..., 0] ** 2 / 20.0) ** 2 / R_GSS - 0.5 * math.log(2 * math.pi * R_GSS)


def run_gss_pf(z, runs, M, **kw):
    pf = ParticleFilter(1, M, list(range(runs)), **kw)
    pf.reset(np.zeros((runs, 1)), np.full((runs, 1, 1), 4.0))
    means = np.zeros((len(z), runs))
    for k in range(len(z)):
        if k:
            pf.predict_with(lambda X, w, k=k: gss_f(X, k - 1) + w, [[Q_GSS]])
        pf.update_loglik(gss_loglik(pf.particles, z[k]))
        means[k] = pf.x[:, 0]
    return pf, means


T0 = datetime(2000, 1, 1)  # Stone Soup's states carry a timestamp: step k is T0 + k s


def _stonesoup_gss():
    """The growth model as Stone Soup models: the transition reads the step k − 1 of its
    cos(1.2 (k − 1)) term from the prior's timestamp; both are additive-Gaussian, so
    Stone Soup's GaussianModel supplies their noise draws (rvs) and log-densities (logpdf)."""
    from stonesoup.base import Property
    from stonesoup.models.base import GaussianModel, TimeVariantModel
    from stonesoup.models.measurement.base import MeasurementModel as SSMeasurementModel
    from stonesoup.models.transition.nonlinear import GaussianTransitionModel
    from stonesoup.types.array import CovarianceMatrix, StateVectors

    def with_noise(model, value, state, noise, **kw):
        if isinstance(noise, bool) or noise is None:
            noise = model.rvs(num_samples=state.state_vector.shape[1], **kw) if noise else 0
        return StateVectors(value) + noise

    class GrowthTransition(GaussianTransitionModel, TimeVariantModel):
        q: float = Property(doc="process noise variance")

        @property
        def ndim_state(self):
            return 1

        def function(self, state, noise=False, **kw):
            k = (state.timestamp - T0).total_seconds()
            return with_noise(self, gss_f(np.asarray(state.state_vector, float), k), state,
                              noise, **kw)

        def covar(self, **kw):
            return CovarianceMatrix([[self.q]])

    class SquareMeasurement(SSMeasurementModel, GaussianModel):
        r: float = Property(doc="measurement noise variance")

        @property
        def ndim_meas(self):
            return 1

        def function(self, state, noise=False, **kw):
            return with_noise(self, np.asarray(state.state_vector, float) ** 2 / 20.0, state,
                              noise, **kw)

        def covar(self, **kw):
            return CovarianceMatrix([[self.r]])

    return GrowthTransition(q=Q_GSS), SquareMeasurement(ndim_state=1, mapping=(0,), r=R_GSS)


def run_stonesoup_pf(z, M):
    """One run of Stone Soup's bootstrap filter (ParticlePredictor, ParticleUpdater with a
    SystematicResampler behind an ESSResampler at ESS < M/2, as the batched PF resamples).
    Stone Soup's updater normalises the weights and keeps no evidence, so it is computed
    here from the unnormalised weights of each step: with the predicted particles x_k^i and
    their normalised log-weights log w_{k|k−1}^i (uniform after a resampling),
    log p̂(z_k | z_{1:k−1}) = logsumexp_i(log w_{k|k−1}^i + log p(z_k | x_k^i)), with
    log p(z_k | x) the measurement model's own logpdf (what the updater multiplies in),
    and log p̂(z_{1:T}) is their sum. Returns it and the filtering means (T,)."""
    from scipy.special import logsumexp
    from stonesoup.predictor.particle import ParticlePredictor
    from stonesoup.resampler.particle import ESSResampler, SystematicResampler
    from stonesoup.types.array import StateVectors
    from stonesoup.types.detection import Detection
    from stonesoup.types.hypothesis import SingleHypothesis
    from stonesoup.types.prediction import ParticleStatePrediction
    from stonesoup.updater.particle import ParticleUpdater

    transition, measurement = _stonesoup_gss()
    predictor = ParticlePredictor(transition)
    updater = ParticleUpdater(measurement, resampler=ESSResampler(
        threshold=M / 2, resampler=SystematicResampler()))
    x0 = StateVectors(2.0 * np.random.standard_normal((1, M)))  # noqa: NPY002
    state = ParticleStatePrediction(x0, log_weight=np.full(M, -math.log(M)), timestamp=T0)
    ll, means = 0.0, np.zeros(len(z))
    for k in range(len(z)):
        if k:
            state = predictor.predict(state, timestamp=T0 + timedelta(seconds=k))
        det = Detection([[z[k]]], timestamp=state.timestamp, measurement_model=measurement)
        ll += logsumexp(state.log_weight + measurement.logpdf(det, state))
        state = updater.update(SingleHypothesis(state, det))
        means[k] = float(state.mean[0, 0])
    return ll, means


def test_growth_model_matches_stone_soup():
    pytest.importorskip("stonesoup")
    _, z = gss_data(11)
    runs, M = 16, 1000
    pf, means = run_gss_pf(z, runs, M)
    np.random.seed(5)  # noqa: NPY002  (Stone Soup draws from numpy's global generator)
    ll_ref, m_ref = zip(*(run_stonesoup_pf(z, M) for _ in range(runs)), strict=True)
    ll_ref, m_ref = np.array(ll_ref), np.array(m_ref).T
    se = math.sqrt(pf.log_likelihood.var(ddof=1) / runs + ll_ref.var(ddof=1) / runs)
    assert abs(pf.log_likelihood.mean() - ll_ref.mean()) < 4 * se + 0.05
    se_m = np.sqrt(means.var(axis=1, ddof=1) / runs + m_ref.var(axis=1, ddof=1) / runs)
    assert np.all(np.abs(means.mean(axis=1) - m_ref.mean(axis=1)) < 4 * se_m + 0.05)


def _gss_pcrlb(x_runs):
    """Tichavský et al. 1998 on the growth model, over the true trajectories x_runs (R, T)."""
    R_, T = x_runs.shape
    F = (0.5 + 25.0 * (1 - x_runs[:, :-1] ** 2) / (1 + x_runs[:, :-1] ** 2) ** 2).T
    H = (x_runs[:, 1:] / 10.0).T
    J0 = 1 / 4.0 + np.mean((x_runs[:, 0] / 10.0) ** 2) / R_GSS
    J, form = information_recursion([[J0]], F[..., None, None],
                                    np.full((T - 1, R_, 1, 1), Q_GSS),
                                    (H**2 / R_GSS)[..., None, None])
    assert form == "tichavsky"
    return 1.0 / J[:, 0, 0]


def test_growth_model_pf_beats_the_ekf_and_its_efficiency_is_reported(capsys):
    runs, M = 30, 500
    xs, zs = zip(*(gss_data(100 + i) for i in range(runs)), strict=True)
    x, z = np.array(xs), np.array(zs)  # (R, T)
    pf = ParticleFilter(1, M, list(range(runs)))
    pf.reset(np.zeros((runs, 1)), np.full((runs, 1, 1), 4.0))
    ekf = ExtendedKalmanFilter(1, 1, batch=runs)
    ekf.x, ekf.P = np.zeros((runs, 1)), np.full((runs, 1, 1), 4.0)
    e_pf, e_ekf = np.zeros((T_GSS, runs)), np.zeros((T_GSS, runs))
    hx = lambda X: X**2 / 20.0  # noqa: E731
    H = lambda X: (X / 10.0)[:, :, None]  # noqa: E731
    for k in range(T_GSS):
        if k:
            pf.predict_with(lambda X, w, k=k: gss_f(X, k - 1) + w, [[Q_GSS]])
            ekf.predict(lambda X, k=k: gss_f(X, k - 1),
                        lambda X, k=k: (0.5 + 25 * (1 - X**2) / (1 + X**2) ** 2)[:, :, None],
                        Q=[[Q_GSS]])
        pf.update_loglik(-0.5 * (z[:, k, None] - pf.particles[..., 0] ** 2 / 20.0) ** 2)
        ekf.update(z[:, k:k + 1], hx, H, R=[[R_GSS]])
        e_pf[k], e_ekf[k] = pf.x[:, 0] - x[:, k], ekf.x[:, 0] - x[:, k]
    rmse_pf, rmse_ekf = np.sqrt(np.mean(e_pf**2)), np.sqrt(np.mean(e_ekf**2))
    assert rmse_ekf > 2.0 * rmse_pf
    bound = _gss_pcrlb(x)
    eff = np.mean(np.sqrt(np.mean(e_pf**2, axis=1)) / np.sqrt(bound))
    eff_ekf = np.mean(np.sqrt(np.mean(e_ekf**2, axis=1)) / np.sqrt(bound))
    with capsys.disabled():
        print(f"\ngrowth model: RMSE PF {rmse_pf:.2f}, EKF {rmse_ekf:.2f}; efficiency "
              f"RMSE/√PCRLB PF {eff:.2f}, EKF {eff_ekf:.2f}")
    assert 0.8 < eff < eff_ekf


@pytest.mark.parametrize("opts", [{}, {"resampling": "stratified"},
                                  {"resampling": "residual", "regularise": True},
                                  {"tempering": True}])
def test_linear_gaussian_posterior_matches_the_kf(opts):
    N, M = 8, 4000
    Q, R, P0 = np.diag([0.01, 0.02]), np.diag([0.01, 0.02]), np.diag([0.04, 0.02])
    rng = np.random.default_rng(2)
    x = rng.multivariate_normal([0, 0], P0, N)
    pf = ParticleFilter(2, M, list(range(N)), **opts)
    pf.reset(np.zeros((N, 2)), np.broadcast_to(P0, (N, 2, 2)))
    xk, Pk = np.zeros((N, 2)), np.broadcast_to(P0, (N, 2, 2))
    ll_kf = np.zeros(N)
    for _k in range(6):
        x = x + rng.multivariate_normal([0, 0], Q, N)
        z = x + rng.multivariate_normal([0, 0], R, N)
        pf.predict_with(lambda X, w: X + w, Q)
        pf.update_with(lambda z=z: -0.5 * np.sum((z[:, None] - pf.particles) ** 2
                                                  / np.diag(R), axis=-1)
                       - 0.5 * np.log(np.linalg.det(2 * np.pi * R)))
        pr = kf_predict(xk, Pk, np.eye(2), Q)
        S = pr.P + R
        y = z - pr.x
        ll_kf += -0.5 * (np.einsum("ni,nij,nj->n", y, np.linalg.inv(S), y)
                         + np.log(np.linalg.det(2 * np.pi * S)))
        up = kf_update(pr.x, pr.P, z, np.eye(2), R)
        xk, Pk = up.x, up.P
    sd = np.sqrt(np.diagonal(Pk, axis1=1, axis2=2))
    assert np.all(np.abs(pf.x - xk) < 0.15 * sd + 1e-12)
    assert np.all(np.abs(np.sqrt(np.diagonal(pf.P, axis1=1, axis2=2)) / sd - 1) < 0.25)
    assert np.all(np.abs(pf.log_likelihood - ll_kf) < 0.5)
    assert pf.zero_weights.sum() == 0


@pytest.mark.parametrize("scheme", ["systematic", "stratified", "residual"])
def test_resampling_is_unbiased_and_keeps_its_invariants(scheme):
    rng = np.random.default_rng(0)
    M = 50
    w = rng.dirichlet(np.full(M, 0.3))
    counts = np.zeros((4000, M))
    for t in range(counts.shape[0]):
        idx = resample_indices(w, rng.random(M), scheme)
        counts[t] = np.bincount(idx, minlength=M)
    assert np.all(counts.sum(axis=1) == M)
    assert np.allclose(counts.mean(axis=0), M * w, atol=4 * np.sqrt(M * w / 4000) + 0.02)
    if scheme == "systematic":  # each particle is copied ⌊Mw⌋ or ⌈Mw⌉ times
        assert np.all((counts >= np.floor(M * w) - 1e-9) & (counts <= np.ceil(M * w) + 1e-9))
    if scheme == "residual":
        assert np.all(counts >= np.floor(M * w))


def test_degeneracy_is_counted_and_never_nan():
    N, M = 4, 300
    pf = ParticleFilter(2, M, [1, 2, 3, 4])
    pf.reset(np.zeros((N, 2)), np.broadcast_to(np.eye(2), (N, 2, 2)))
    # a near-singular measurement model: z = x₀ + x₁ with σ = 1e-12
    model = MeasurementModel("custom", 1, lambda X: X[..., :1] + X[..., 1:],
                             lambda Z: np.full(np.shape(Z), 1e-12), np.zeros(1, bool), math.inf)
    codes = pf.update(1, np.full((N, 1), 0.3), np.ones(N, bool), model)
    assert np.all(codes == 0) and np.all(pf.collapses == 1)
    assert np.all(np.isfinite(pf.x)) and np.all(np.isfinite(pf.P)) and np.all(pf.resamples == 1)
    assert np.all(np.abs(pf.P) < 1e-20)  # one ancestor left: the collapse the count reports
    # every likelihood zero (a reading no particle can explain), and NaN likelihoods
    before = pf.x.copy()
    ll = np.full((N, M), -np.inf)
    ll[1] = np.nan
    codes = pf.update_loglik(ll, np.array([True, True, True, False]))
    assert codes.tolist() == [3, 3, 3, 2]
    assert pf.zero_weights.tolist() == [1, 1, 1, 0]
    assert np.array_equal(pf.x, before) and np.all(np.isfinite(pf.logw[pf.logw > -np.inf]))
    assert np.all(np.isfinite(pf.log_likelihood))


def test_a_member_is_the_same_alone_and_in_a_batch():
    def run(seeds):
        pf = PoseParticleFilter(200, seeds, True, 0.0425, 0.02, regularise=True,
                                ess_threshold=0.9)
        pf.reset(np.zeros((len(seeds), 3)), np.broadcast_to(np.eye(3) * 1e-3, (len(seeds), 3, 3)))
        Q = np.diag([0.4, 0.4, 0.0025, 0.0025])
        for k in range(5):
            pf.predict(k, np.tile([2.0, 5.0], (len(seeds), 1)), Q, 0.1)
            pf.update_loglik(-0.5 * ((pf.particles[..., 2] - 0.05 * k) / 0.01) ** 2)
        return pf
    a, b = run([7, 8, 9]), run([8])
    assert np.array_equal(a.particles[1], b.particles[0]) and a.resamples[1] == b.resamples[0]
    assert isinstance(a, PoseEstimator)


def test_pose_prediction_moves_particles_through_the_loop_motion():
    from diffdrive.models import get_preset
    from diffdrive.models.kinematics import arc_step, wheels_to_body

    p = get_preset("ucla-pset")
    pf = PoseParticleFilter(2000, [3], True, p.l, p.r)
    x0 = np.array([[0.1, -0.05, 0.3]])
    pf.reset(x0, np.eye(3)[None] * 1e-12)
    pf.predict(0, [[1.0, 5.0]], np.zeros((1, 4, 4)), 0.1)  # no noise: the arc itself
    V = wheels_to_body(np.array([1.0, 5.0]), p)
    assert np.allclose(pf.x[0], arc_step(x0[0], V[0], V[1], 0.1), atol=1e-5)
    assert regularisation_bandwidth(2000, 3) == pytest.approx((4 / 5) ** (1 / 7) * 2000 ** (-1 / 7))


def test_pose_filter_pf_runs_in_the_loop():
    from diffdrive.scenario import ScenarioError, load_scenario
    from diffdrive.sim.engine import simulate
    from diffdrive.sim.noise import derive_seeds

    seeds = derive_seeds(5, 4)
    pf = simulate(load_scenario("pset-trial-5", ["estimation.pose_filter=pf",
                                                 "estimation.particles=500"]), seeds=seeds)
    ukf = simulate(load_scenario("pset-trial-5"), seeds=seeds)
    assert pf.engine == "compiled" and pf.engine_reason == ""
    assert np.array_equal(pf.status, ukf.status)  # open loop: the same truths
    e_pf, e_ukf = (r.metrics["rmse_estimation_position_m"] for r in (pf, ukf))
    assert np.all(np.isfinite(e_pf)) and e_pf.mean() < 2.0 * e_ukf.mean()
    with pytest.raises(ScenarioError, match="particles"):
        load_scenario("pset-trial-5", ["estimation.pose_filter=pf", "estimation.particles=0"])


def test_heading_proposal_is_the_same_posterior_as_the_bootstrap():
    """The locally optimal proposal for the heading and the bootstrap proposal weigh their
    particles to the same posterior and the same evidence p(z) (importance sampling is
    exact whatever the proposal), with far fewer particles lost."""
    N, M = 3, 40000
    Q = np.diag([0.68**2, 0.68**2, 0.05**2, 0.05**2])
    u = np.tile([4.0, 5.0], (N, 1))
    z = np.array([[0.012], [0.02], [-0.005]])
    heading = MeasurementModel("heading", 1, lambda X: X[..., 2:3],
                               lambda Z: np.full(np.shape(Z), 0.0017), np.ones(1, bool),
                               math.inf)
    out = []
    for proposal in ("bootstrap", "heading"):
        pf = PoseParticleFilter(M, [1, 2, 3], True, 0.0425, 0.02, ess_threshold=0.0)
        pf.reset(np.zeros((N, 3)), np.broadcast_to(np.diag([1e-6, 1e-6, 1e-5]), (N, 3, 3)))
        if proposal == "heading":
            pf.predict_with_heading(0, u, Q, 0.1, z, 0.0017)
        else:
            pf.predict(0, u, Q, 0.1)
            pf.update(1, z, np.ones(N, bool), heading)
        out.append((pf.x.copy(), np.sqrt(np.diagonal(pf.P, axis1=1, axis2=2)), pf.ess.copy(),
                    pf.log_likelihood.copy()))
    (xb, sb, eb, lb), (xh, sh, eh, lh) = out
    assert np.all(np.abs(xb - xh) < 0.1 * sb)  # ~4 MC errors of the bootstrap (ESS ~ M/20)
    assert np.all(np.abs(sb / sh - 1) < 0.05)
    assert np.all(np.abs(lb - lh) < 0.05)
    assert np.all(eh > 5 * eb)
