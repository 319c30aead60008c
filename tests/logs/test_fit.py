"""fit's maximum likelihood against an independent one: statsmodels' state-space MLE on a
linear-Gaussian constant-velocity model with the position measured."""

import numpy as np
import pytest

from diffdrive.estimation import KalmanFilter
from diffdrive.logs.fit import fit_core, hessian_from, hessian_stencil

sm = pytest.importorskip("statsmodels.tsa.statespace.mlemodel")

DT = 1.0
F = np.array([[1.0, DT], [0.0, 1.0]])
QC = np.array([[DT ** 3 / 3, DT ** 2 / 2], [DT ** 2 / 2, DT]])  # white-acceleration CV
H = np.array([[1.0, 0.0]])
P0 = np.diag([4.0, 1.0])


def _data(T: int = 400, q: float = 0.05, r: float = 0.8) -> np.ndarray:
    g = np.random.default_rng(3)
    x, z = np.zeros(2), np.empty(T)
    for k in range(T):
        z[k] = x[0] + np.sqrt(r) * g.standard_normal()
        x = F @ x + np.linalg.cholesky(q * QC) @ g.standard_normal(2)
    return z


def _loglik(z: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """The batched KF's innovation log-likelihood for M candidates θ = log(q, r)."""
    M = theta.shape[0]
    q, r = np.exp(theta[:, 0]), np.exp(theta[:, 1])
    kf = KalmanFilter(2, 1, batch=M)
    kf.F, kf.H, kf.P = F, H, P0
    kf.Q = q[:, None, None] * QC
    kf.R = r[:, None, None] * np.ones((1, 1))
    total = np.zeros(M)
    for k in range(z.size):
        if k:
            kf.predict()
        kf.update(np.full((M, 1), z[k]))
        total += kf.log_likelihood
    return total


class _CV(sm.MLEModel):
    def __init__(self, endog: np.ndarray) -> None:
        super().__init__(endog, k_states=2, k_posdef=2)
        self.initialize_known(np.zeros(2), P0)
        self["design"] = H
        self["transition"] = F
        self["selection"] = np.eye(2)

    @property
    def start_params(self) -> np.ndarray:
        return np.array([1.0, 1.0])

    def transform_params(self, unconstrained: np.ndarray) -> np.ndarray:
        return np.exp(unconstrained)

    def untransform_params(self, constrained: np.ndarray) -> np.ndarray:
        return np.log(constrained)

    def update(self, params: np.ndarray, **kwargs: object) -> None:
        params = super().update(params, **kwargs)
        self["state_cov"] = params[0] * QC
        self["obs_cov", 0, 0] = params[1]


def test_fit_matches_statsmodels_mle() -> None:
    z = _data()
    ours = fit_core(lambda th: _loglik(z, th), ["q", "r"], np.array([0.5, 8.0]))
    res = _CV(z).fit(method="lbfgs", maxiter=1000, disp=False, pgtol=1e-10, factr=10.0)
    assert res.mle_retvals["converged"]
    np.testing.assert_allclose(ours.value, res.params, rtol=1e-3)
    # the same likelihood at the same point: the filters agree, not only the optimisers
    np.testing.assert_allclose(ours.loglik, res.llf, rtol=1e-9)
    assert np.all(ours.lower < ours.value) and np.all(ours.value < ours.upper)


def test_hessian_stencil_is_exact_on_a_quadratic() -> None:
    A = np.array([[2.0, 0.3, -0.1], [0.3, 1.0, 0.2], [-0.1, 0.2, 3.0]])
    th = np.array([0.1, -0.2, 0.3])
    pts = hessian_stencil(th, 1e-2)
    f = 0.5 * np.einsum("mi,ij,mj->m", pts, A, pts) + pts @ np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(hessian_from(f, 3, 1e-2), A, rtol=1e-6)


def test_hessian_stencil_errs_by_h_squared_off_a_quadratic() -> None:
    """f(θ) = exp(θ₀ + 2θ₁) + sin(θ₁ θ₂) + θ₀³θ₂: the stencil's gradient and Hessian against
    the closed forms, their error falling 100-fold as h does 10-fold (O(h²), the mixed terms
    included)."""
    th = np.array([0.3, -0.4, 0.7])

    def f(P: np.ndarray) -> np.ndarray:
        a, b, c = P.T
        return np.exp(a + 2 * b) + np.sin(b * c) + a ** 3 * c

    a, b, c = th
    e = np.exp(a + 2 * b)
    H = np.array([[e + 6 * a * c, 2 * e, 3 * a ** 2],
                  [2 * e, 4 * e - c * c * np.sin(b * c), np.cos(b * c) - b * c * np.sin(b * c)],
                  [3 * a ** 2, np.cos(b * c) - b * c * np.sin(b * c), -b * b * np.sin(b * c)]])
    err = []
    for h in (1e-2, 1e-3):
        pts = hessian_stencil(th, h)
        assert pts.shape == (1 + 2 * 3 + 3 * 2, 3)
        err.append(np.max(np.abs(hessian_from(f(pts), 3, h) - H)))
    assert err[1] < 2e-5 and err[0] / err[1] > 50, err


def test_fit_recovers_the_range_finders_sigma_on_pset_logs(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Simulated pset-trial-5 logs with known σ_rel = 0.03: from 10× off, the fit of two logs
    jointly lands within 20 % and its interval covers the truth; the CLI writes a fitted
    scenario that loads."""
    from diffdrive.cli import main
    from diffdrive.logs import write_csv
    from diffdrive.logs.fit import fit_noise
    from diffdrive.logs.record import record_log
    from diffdrive.scenario import load_scenario

    s = load_scenario("pset-trial-5", ["duration=5.0"])
    logs = [record_log(s, seed) for seed in (21, 22)]
    f = fit_noise(logs, s, ["sensors.ranges.sigma_rel"], {"sensors.ranges.sigma_rel": 0.3})
    assert abs(f.value[0] / 0.03 - 1) < 0.2, f.table()
    assert f.lower[0] <= 0.03 <= f.upper[0], f.table()
    paths = [str(write_csv(lg, tmp_path / f"l{i}.csv")) for i, lg in enumerate(logs)]
    assert main(["fit", *paths, "--model", "pset-trial-5", "--set", "duration=5.0",
                 "--params", "sensors.ranges.sigma_rel,sensors.ranges.sigma_abs",
                 "--start-scale", "3", "--grid", "4", "--out", str(tmp_path / "fit")]) == 0
    fitted = load_scenario(str(tmp_path / "fit" / "fitted.toml"))
    assert abs(fitted.sensors.ranges.sigma_rel / 0.03 - 1) < 0.2
    assert fitted.robot.slip_std == s.robot.slip_std  # the rest of the model unchanged
    for name in ("summary.json", "likelihood_surface.png", "report.html", "path.png"):
        assert (tmp_path / "fit" / name).is_file(), name


def test_fit_rejects_an_unknown_parameter(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    from diffdrive.cli import main
    from diffdrive.logs import write_csv
    from diffdrive.logs.record import record_log
    from diffdrive.scenario import load_scenario

    log = record_log(load_scenario("pset-trial-5", ["duration=1.0"]))
    path = write_csv(log, tmp_path / "l.csv")
    assert main(["fit", str(path), "--model", "pset-trial-5", "--params", "robot.mass",
                 "--out", str(tmp_path / "o")]) == 2
    assert "--params 'robot.mass': expected one of" in capsys.readouterr().err


def test_newton_agrees_with_lbfgs_on_the_oracle() -> None:
    z = _data(T=200)
    a = fit_core(lambda th: _loglik(z, th), ["q", "r"], np.array([0.5, 8.0]))
    b = fit_core(lambda th: _loglik(z, th), ["q", "r"], np.array([0.5, 8.0]), method="newton")
    np.testing.assert_allclose(b.value, a.value, rtol=1e-4)
    np.testing.assert_allclose(b.upper, a.upper, rtol=1e-3)
    assert b.extra["hessian_negative_definite"] and b.evaluations < a.evaluations * 2


def _iid_loglik(n: int, S: float, a: float = 0.0):  # type: ignore[no-untyped-def]
    """ℓ of n iid N(0, a + σ²) samples with Σz² = S, over θ = log σ: (M, 1) → (M,)."""
    def f(th: np.ndarray) -> np.ndarray:
        v = a + np.exp(2 * th[:, 0])
        return -0.5 * n * np.log(v) - 0.5 * S / v
    return f


def test_profile_interval_is_the_likelihood_ratio_one_in_closed_form() -> None:
    """One variance, n iid samples: the 95 % LR interval solves
    (n/2)(log r + 1/r − 1) = χ²₁(0.95)/2 for r = σ²/σ̂² (a root of a closed form, by brentq),
    and is asymmetric about σ̂, which the curvature's interval is not."""
    from scipy.optimize import brentq
    from scipy.stats import chi2

    n, S = 25, 25 * 0.3 ** 2
    f = fit_core(_iid_loglik(n, S), ["s"], np.array([3.0]))
    s2 = S / n
    c = chi2.ppf(0.95, 1) / 2
    drop = lambda r: 0.5 * n * (np.log(r) + 1 / r - 1) - c  # noqa: E731
    lo, hi = np.sqrt(s2 * brentq(drop, 1e-3, 1.0)), np.sqrt(s2 * brentq(drop, 1.0, 1e3))
    np.testing.assert_allclose(f.value, [0.3], rtol=1e-3)  # Newton stops within 0.005 sd
    np.testing.assert_allclose([f.lower[0], f.upper[0]], [lo, hi], rtol=5e-4)
    g = fit_core(_iid_loglik(n, S), ["s"], np.array([3.0]), intervals="curvature")
    # the LR interval is longer on the high side, in log σ; the curvature's is symmetric
    assert np.log(hi / 0.3) - np.log(0.3 / lo) > 0.05
    np.testing.assert_allclose(np.log(g.upper / g.value), np.log(g.value / g.lower), rtol=1e-9)


def test_profile_interval_of_a_quadratic_is_the_curvature_one() -> None:
    """ℓ = −½ ΔᵀAΔ with correlated parameters: the profile interval of each is θ̂ ± 1.96 √(A⁻¹)_jj
    (the others following their conditional optimum)."""
    A = np.array([[4.0, 1.5], [1.5, 1.0]])
    c = np.array([0.2, -0.4])
    f = fit_core(lambda th: -0.5 * np.einsum("mi,ij,mj->m", th - c, A, th - c), ["a", "b"],
                 np.exp(c + 1.0))
    sd = np.sqrt(np.diag(np.linalg.inv(A)))
    np.testing.assert_allclose(np.log(f.lower), c - 1.959964 * sd, atol=1e-5)
    np.testing.assert_allclose(np.log(f.upper), c + 1.959964 * sd, atol=1e-5)
    assert f.extra["interval_open"] == ["", ""]


def test_a_side_the_data_do_not_bound_stays_open() -> None:
    """Samples of variance a + σ² with a known a ≫ σ̂²: nothing bounds σ from below, so the
    interval's low end is open (reaching far below), while the curvature's is not flagged."""
    n, a = 50, 1.0
    f = fit_core(_iid_loglik(n, n * 1.05, a), ["s"], np.array([0.5]))
    assert f.extra["interval_open"] == ["low"]
    assert f.lower[0] < 1e-3 * f.value[0] and f.upper[0] > f.value[0]


def test_fit_recovers_the_initial_covariance_from_logs_jointly(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Twelve short logs, each starting from its own draw of the initial pose (σ 0.05 m and
    0.05 rad about the nominal one): the initial σ's fitted jointly from 3× off land within
    30 % with intervals covering; the fitted scenario's P0 is the fitted one (not floored)."""
    from diffdrive.logs.fit import fit_noise, fitted_overrides
    from diffdrive.logs.record import record_log
    from diffdrive.scenario import load_scenario

    s = load_scenario("pset-trial-5", ["robot.initial_pose_std=[0.05, 0.05, 0.05]",
                                       "duration=3.0"])
    logs = [record_log(s, 300 + i) for i in range(12)]
    names = ["robot.initial_pose_std.xy", "robot.initial_pose_std.theta"]
    f = fit_noise(logs, s, names, dict.fromkeys(names, 0.15))
    assert np.all(np.abs(f.value / 0.05 - 1) < 0.3), f.table()
    assert np.all((f.lower <= 0.05) & (0.05 <= f.upper)), f.table()
    over = fitted_overrides(f, s)
    assert over["robot.initial_pose_std"] == [f.value[0], f.value[0], f.value[1]]
    assert over["estimation.initial_variance_floor"] <= min(f.value) ** 2


def test_written_values_take_the_upper_end_of_an_open_interval() -> None:
    from diffdrive.logs.fit import written_values

    n, a = 50, 1.0
    f = fit_core(_iid_loglik(n, n * 1.05, a), ["s"], np.array([0.5]))
    np.testing.assert_array_equal(written_values(f), f.upper)
    # with the model's own value: kept where the interval holds it, else clipped to it
    np.testing.assert_array_equal(written_values(f, {"s": 0.01}), [0.01])
    np.testing.assert_array_equal(written_values(f, {"s": 1e6}), f.upper)
    g = fit_core(_iid_loglik(25, 25 * 0.09), ["s"], np.array([3.0]))
    np.testing.assert_array_equal(written_values(g), g.value)  # bounded: the estimate


def test_fit_warns_of_a_parameter_the_logs_do_not_bound(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    """pset-trial-5's 0.1° heading sensor is far below the 1.3° of heading noise its motors
    add per step: one log cannot bound its σ from below. The CLI says so, and fitted.toml
    keeps the model's value (inside the interval), so the fitted filter stays consistent."""
    import json

    from diffdrive.cli import main
    from diffdrive.logs import write_csv
    from diffdrive.logs.estimate import estimate_log
    from diffdrive.logs.record import record_log
    from diffdrive.scenario import load_scenario

    s = load_scenario("pset-trial-5", ["duration=5.0"])
    log = record_log(s, 3)
    path = write_csv(log, tmp_path / "l.csv")
    assert main(["fit", str(path), "--model", "pset-trial-5", "--set", "duration=5.0",
                 "--params", "sensors.heading.sigma,sensors.ranges.sigma_rel",
                 "--start-scale", "10", "--out", str(tmp_path / "fit")]) == 0
    out = capsys.readouterr().out
    assert "warning: sensors.heading.sigma is not bounded below by these logs" in out
    doc = json.loads((tmp_path / "fit" / "summary.json").read_text())
    hi = doc["params"]["sensors.heading.sigma"]["ci95_high"]
    model = s.sensors.heading.sigma
    assert doc["params"]["sensors.heading.sigma"]["ci95_low"] < model < hi
    assert "fitted.toml keeps the model's 0.00175" in out
    assert doc["fitted_toml_values"]["sensors.heading.sigma"] == model
    assert doc["fitted_toml_values"]["sensors.heading.sigma"] != \
        doc["params"]["sensors.heading.sigma"]["value"]
    fitted = load_scenario(str(tmp_path / "fit" / "fitted.toml"))
    assert fitted.sensors.heading.sigma == model
    assert estimate_log(log, fitted).summary["nees_mean_filter"] < 9.0


def test_cmaes_reaches_the_statsmodels_optimum() -> None:
    """--method cmaes (a population per batch, then Newton) lands on statsmodels' MLE too."""
    pytest.importorskip("cmaes")
    z = _data()
    ours = fit_core(lambda th: _loglik(z, th), ["q", "r"], np.array([0.5, 8.0]), method="cmaes")
    res = _CV(z).fit(method="lbfgs", maxiter=1000, disp=False, pgtol=1e-10, factr=10.0)
    np.testing.assert_allclose(ours.value, res.params, rtol=1e-3)
    assert ours.message.startswith("CMA-ES: ")


def test_newton_stops_on_a_flat_direction_and_keeps_the_identified_parameter() -> None:
    """ℓ = −½·100(θ₀ − 0.2)² − 5 e^{2θ₁} plus 1e-5 of evaluation noise (a filter's rounding):
    θ₁ rises ever more slowly towards its lower bound, its curvature under the stencil's noise.
    Newton stops within a bounded number of iterations on the gain rule; θ₀ keeps its value
    and its curvature interval, and θ₁'s interval is open below."""
    def f(th: np.ndarray) -> np.ndarray:
        noise = 1e-5 * np.sin(1e6 * th[:, 0] + 3.7e6 * th[:, 1])
        return -50.0 * (th[:, 0] - 0.2) ** 2 - 5.0 * np.exp(2 * th[:, 1]) + noise

    r = fit_core(f, ["a", "b"], np.exp(np.array([1.2, 0.5])))
    iterations = int(r.message.split("converged in ")[1].split(" ")[0])
    assert iterations <= 20 and "L-BFGS-B" not in r.message, r.message
    np.testing.assert_allclose(np.log(r.value[0]), 0.2, atol=1e-3)  # 0.01 sd
    np.testing.assert_allclose(np.log([r.lower[0], r.upper[0]]), 0.2 + np.array([-1, 1]) * 0.196,
                               atol=3e-3)
    assert r.extra["interval_open"] == ["", "low"]
    assert r.evaluations < 20 * 13 + 100


def _record_csvs(tmp_path):  # type: ignore[no-untyped-def]
    """A pset-trial-5 log as three CSVs: the clean one with one range cell blank, and the same
    cell at 1e308 m and at −1 m."""
    from diffdrive.logs import write_csv
    from diffdrive.logs.record import record_log
    from diffdrive.scenario import load_scenario

    log = record_log(load_scenario("pset-trial-5", ["duration=5.0"]), 3)
    z = log.readings["ranges"]
    k = int(np.flatnonzero(np.isfinite(z[:, 0]))[3])
    paths = {}
    for name, value in (("blank", np.nan), ("huge", 1e308), ("negative", -1.0)):
        log.readings["ranges"] = z.copy()
        log.readings["ranges"][k, 0] = value
        paths[name] = write_csv(log, tmp_path / f"{name}.csv")
    return paths


def test_a_non_physical_range_is_skipped_and_the_fit_is_the_clean_logs(
        tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    """One range cell of 1e308 (finite, but its σ_rel·r overflows) or of −1 m: the reader
    skips it with one warning line, and fit writes exactly what it writes for the log with
    that cell blank (before: sensors.heading.sigma 0.222, sensors.ranges.sigma_rel 0.247)."""
    import json

    from diffdrive.cli import main

    paths = _record_csvs(tmp_path)
    toml, skipped = {}, {}
    for name, path in paths.items():
        assert main(["fit", str(path), "--model", "pset-trial-5", "--set", "duration=5.0",
                     "--params", "sensors.heading.sigma,sensors.ranges.sigma_rel",
                     "--start-scale", "10", "--grid", "3", "--out",
                     str(tmp_path / f"fit-{name}")]) == 0
        err = [ln for ln in capsys.readouterr().err.splitlines() if ln]
        assert len(err) == (name != "blank"), err
        if err:
            assert err[0].startswith(f"diffdrive: warning: {path}: column 'ranges.0': 1 "
                                     "reading skipped"), err
        toml[name] = (tmp_path / f"fit-{name}" / "fitted.toml").read_text()
        skipped[name] = json.loads((tmp_path / f"fit-{name}" / "summary.json").read_text()
                                   )["skipped_readings"]
    assert toml["huge"] == toml["blank"] and toml["negative"] == toml["blank"]
    assert skipped == {"blank": {}, "huge": {str(paths["huge"]): {"ranges.0": 1}},
                       "negative": {str(paths["negative"]): {"ranges.0": 1}}}


def test_fit_writes_nothing_from_a_likelihood_that_is_not_finite(
        tmp_path, capsys, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """At the start (nothing to climb) and at the end: one line, exit 2, no fitted.toml."""
    import diffdrive.logs.fit as fitmod
    from diffdrive.cli import main

    path = _record_csvs(tmp_path)["blank"]
    argv = ["fit", str(path), "--model", "pset-trial-5", "--set", "duration=5.0",
            "--params", "sensors.ranges.sigma_rel", "--out", str(tmp_path / "fit")]
    real = fitmod.log_likelihood
    monkeypatch.setattr(fitmod, "log_likelihood",
                        lambda *a: np.full(np.atleast_2d(a[3]).shape[0], np.nan))
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"diffdrive: error: {path}: the log-likelihood at the start σ's is nan, "
                   "expected a finite number: an input or reading the model cannot explain; "
                   "nothing fitted"]
    assert not (tmp_path / "fit").exists()
    monkeypatch.setattr(fitmod, "log_likelihood", real)
    fit_noise = fitmod.fit_noise

    def diverged(*a, **k):  # type: ignore[no-untyped-def]
        f = fit_noise(*a, **k)
        f.loglik = -np.inf
        return f
    monkeypatch.setattr(fitmod, "fit_noise", diverged)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the log-likelihood at the end is -inf" in err[0], err
    assert "no fitted.toml written" in err[0]
    assert not (tmp_path / "fit").exists()


MRCLAM_CASES = {
    "wheel-rates": ([], {"robot.wheel_rate_noise_std": 0.2}),
    "velocity-inputs": (["robot.inputs=velocity", "robot.velocity_noise.sigma_v=0.02",
                         "robot.velocity_noise.sigma_omega=0.05"],
                        {"robot.velocity_noise.sigma_v": 0.02,
                         "robot.velocity_noise.sigma_omega": 0.05}),
}


@pytest.mark.slow
@pytest.mark.parametrize("case", sorted(MRCLAM_CASES))
def test_fit_recovers_the_landmark_camera_and_motion_sigmas_of_a_simulated_mrclam_robot(
        case: str) -> None:
    """The mrclam-like preset (σ_r 0.1 m, σ_b 0.03 rad; the motion's noise: the wheel rates'
    σ, or the odometry's σ_v, σ_ω with velocity inputs), recorded on two seeds: the σ's fitted
    jointly from 2× off land within 20 % of the truth, each interval covering it (the fit
    checked where the truth is known)."""
    from diffdrive.logs.fit import fit_noise
    from diffdrive.logs.record import record_log
    from diffdrive.scenario import load_scenario

    extra, motion = MRCLAM_CASES[case]
    s = load_scenario("mrclam-like", ["duration=40", *extra])
    logs = [record_log(s, seed) for seed in (31, 32)]
    truth = {"sensors.landmarks.sigma_range": 0.1, "sensors.landmarks.sigma_bearing": 0.03,
             **motion}
    names = list(truth)
    true = np.array([truth[n] for n in names])
    f = fit_noise(logs, s, names, dict(zip(names, 2 * true, strict=True)))
    assert np.all(np.abs(f.value / true - 1) < 0.2), f.table()
    assert np.all((f.lower <= true) & (true <= f.upper)), f.table()
