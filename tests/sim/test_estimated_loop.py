"""Seed 1's estimated-feedback loop and seed 2's range-finder study (issue: estimation)."""

from __future__ import annotations

import numpy as np
import pytest

from diffdrive.angles import wrap_angle
from diffdrive.scenario import load_scenario
from diffdrive.sim.build import noise_dim
from diffdrive.sim.engine import simulate
from diffdrive.sim.noise import NoiseStream, derive_seeds


def test_paper_straight_ukf_converges_over_20_seeds():
    s = load_scenario("paper-straight-ukf")
    r = simulate(s, seeds=derive_seeds(0, 20), keep=0)
    assert (r.status == "ok").all()
    assert r.metrics["final_position_error_m"].max() < 0.05
    # the estimate itself is good to about a centimetre
    assert r.metrics["rmse_estimation_position_m"].max() < 0.03
    assert (r.metrics["covariance_repairs"] == 0).all()


def test_paper_circle_ukf_converges():
    r = simulate(load_scenario("paper-circle-ukf"), seeds=derive_seeds(1, 10), keep=0)
    assert (r.status == "ok").all()
    assert r.metrics["final_position_error_m"].max() < 0.08


def test_estimated_loop_matches_filterpy_baseline_on_identical_noise():
    """The batched KF + UKF loop against an independent FilterPy implementation.

    Both loops see the same standard normals. They agree to 5e-8 after 1000 closed-loop steps
    (measured: 1.6e-8 on ω, 1e-8 on x̂), asserted at that 5e-8:
    with α = 1e-3 the centre weight W0 ≈ −3·10⁵, so different but equivalent orderings of
    the sigma-point sums differ by ~1e-11 per step, and the closed loop carries that forward.
    """
    from benchmarks.baseline_filterpy import run_baseline

    s = load_scenario("paper-straight", ["estimation.enabled=true", "robot.torque_noise_std=0.5",
                                         "sensors.pose.sigma_theta=0.02",
                                         "estimation.velocity_input=posterior"])
    # docs/step.md's row layout: τ_d in columns 0-1, the encoders in 6-7, the pose in 11-13
    ns = NoiseStream([s.seed], noise_dim(s), s.steps + 1)
    rows = np.array([ns.step()[0] for _ in range(s.steps + 1)])
    normals = np.column_stack([rows[:, 0:2], rows[:, 6:8], rows[:, 11:14]])
    base = run_baseline(use_filters=True, noise=True, normals=normals)
    tr = simulate(s).member_trajectory(0)
    for k in ("x", "y", "theta", "v", "omega", "x_hat", "y_hat", "theta_hat", "v_hat",
              "omega_hat"):
        np.testing.assert_allclose(tr[k], np.asarray(base[k]), atol=5e-8, rtol=0, err_msg=k)


def test_estimation_columns_and_metrics():
    """The online metrics are those of the recorded columns, recomputed here with numpy: the
    errors of (x̂, ŷ, θ̂) and the NEES eᵀP⁻¹e from the six covariance columns, every row."""
    r = simulate(load_scenario("paper-straight-ukf", ["duration=1"]))
    tr = r.member_trajectory(0)
    for k in ("x_hat", "y_hat", "theta_hat", "v_hat", "omega_hat", "P_xx", "P_yy", "P_thth"):
        assert k in tr and np.isfinite(tr[k]).all()
    m = r.member_metrics(0)
    e = np.stack([tr["x_hat"] - tr["x"], tr["y_hat"] - tr["y"],
                  wrap_angle(tr["theta_hat"] - tr["theta"])], axis=-1)
    d = np.hypot(e[:, 0], e[:, 1])
    assert m["rmse_estimation_position_m"] == pytest.approx(np.sqrt(np.mean(d**2)), rel=1e-12)
    assert m["max_estimation_position_error_m"] == pytest.approx(d.max(), rel=1e-12)
    assert m["rmse_estimation_heading_rad"] == pytest.approx(np.sqrt(np.mean(e[:, 2] ** 2)),
                                                             rel=1e-12)
    P = np.empty((len(d), 3, 3))
    for (a, b), k in {(0, 0): "P_xx", (1, 1): "P_yy", (2, 2): "P_thth", (0, 1): "P_xy",
                      (0, 2): "P_xtheta", (1, 2): "P_ytheta"}.items():
        P[:, a, b] = P[:, b, a] = tr[k]
    nees = np.einsum("ki,ki->k", e, np.linalg.solve(P, e[..., None])[..., 0])
    np.testing.assert_allclose(tr["nees"], nees, rtol=1e-9)
    assert m["nees_mean"] == pytest.approx(nees.mean(), rel=1e-9)


def test_pose_sensor_rate_shows_in_the_covariance():
    # a 10 Hz pose sensor beside 100 Hz encoders: P_xx drops only on every 10th step
    tr = simulate(load_scenario("paper-straight-ukf", ["duration=1"])).member_trajectory(0)
    drops = np.flatnonzero(np.diff(tr["P_xx"]) < 0) + 1
    assert len(drops) == 10 and np.all(drops % 10 == 0)


def test_ekf_variant_runs_and_matches_ukf_closely():
    s = ["duration=5"]
    u = simulate(load_scenario("paper-straight-ukf", s), seeds=[3])
    e = simulate(load_scenario("paper-straight-ukf", [*s, "estimation.pose_filter=ekf"]),
                 seeds=[3])
    assert e.status[0] == "ok"
    # the pose model is mildly nonlinear at this noise: both filters land together
    np.testing.assert_allclose(e.metrics["rmse_estimation_position_m"],
                               u.metrics["rmse_estimation_position_m"], rtol=0.2)


def test_midpoint_velocity_input_removes_the_lag():
    s = ["duration=4", "robot.slip_std=0", "sensors.pose.rate_hz=100"]
    seeds = derive_seeds(5, 30)
    mid = simulate(load_scenario("paper-straight-ukf", s), seeds=seeds, keep=0)
    posterior = load_scenario("paper-straight-ukf", [*s, "estimation.velocity_input=posterior"])
    post = simulate(posterior, seeds=seeds, keep=0)
    assert mid.metrics["nees_mean"].mean() < post.metrics["nees_mean"].mean() - 0.5


def test_nees_is_consistent_when_the_noise_model_matches():
    # torque noise only, known to the KF; pose sensor every step: ANEES over 50 runs
    from scipy.stats import chi2

    s = load_scenario("paper-straight-ukf", ["duration=4", "robot.slip_std=0",
                                             "estimation.process_pose_std=[1e-4,1e-4,1e-4]",
                                             "sensors.pose.rate_hz=100"])
    n = 50
    r = simulate(s, seeds=derive_seeds(5, n), keep=0)
    anees = r.metrics["nees_mean"].mean()
    # per step the run-average of a χ²(3) lies in this band 95 % of the time; the time
    # average is tighter still, so a consistent filter sits well inside it
    lo, hi = chi2.ppf([0.025, 0.975], 3 * n) / n
    assert lo < anees < hi, anees


@pytest.mark.parametrize("trial", [1, 2, 3, 4, 5])
def test_pset_trials_headline_and_consistency(trial):
    """The presets pset-trial-1..5 through simulate, 40 runs each on the presets' seeds."""
    from diffdrive.studies.pset import filter_summary, nees_bounds, run_trial

    tr = run_trial(trial, 40, particles=0)  # the checks read the UKF's results only
    ukf = filter_summary(tr, "ukf")
    # the write-up's headline: every run under 20 mm from t = 1 s on (a correct UKF: ~10 mm)
    assert ukf["max_position_error_after_1s_m"] < 0.020
    assert ukf["covariance_repairs"] == 0
    lo, hi = ukf["pose"]["nees_bounds_95"]
    assert (lo, hi) == pytest.approx(nees_bounds(3, int(tr.alive[-1].sum())))
    if trial == 5:  # matched noise model: consistent
        assert lo < ukf["pose"]["nees_mean"] < hi
    if trial in (1, 2):  # the filter assumes sensor noise that is absent: conservative
        assert ukf["pose"]["nees_mean"] < lo


def test_pset_cli_writes_summary_and_figures(tmp_path):
    import json

    from diffdrive.cli import main

    out = tmp_path / "pset"
    # the files are what is checked: the reference PF on 200 particles, not the default 2000
    # (half the study's time; README's command runs the default, the demo 500)
    assert main(["study", "pset-trials", "--runs", "10", "--particles", "200", "--out", str(out),
                 "--quiet"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert set(s["trials"]) == {"1", "2", "3", "4", "5"}
    for t in s["trials"].values():
        assert "pf" in t  # the reference particle filter ran, through --particles
        for f in ("ukf", "ekf"):
            for c in ("x", "y", "theta"):
                assert {"rmse", "max_abs", "nees_mean", "nees_bounds_95"} <= set(t[f][c])
            assert "covariance_repairs" in t[f]
    assert (out / "table.md").exists() and (out / "report.html").exists()
    assert {p.name for p in (out / "figures").iterdir()} >= {"paths_trial5.png",
                                                             "errors_trial5.png", "nees.png"}
