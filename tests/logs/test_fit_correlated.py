"""`fit` with correlated readings (logs.fit.decorrelated): a reading σ scaled by √τ, τ the
integrated autocorrelation time of its innovations. Checked against the truth a simulated log
carries: on white readings τ ≈ 1 and nothing changes; with a persistent common error on the
ranges the maximum-likelihood σ leaves the filter far outside its NEES band, the scaled σ brings
it inside."""

from __future__ import annotations

import dataclasses
import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from diffdrive.cli import main
from diffdrive.logs import write
from diffdrive.logs.estimate import estimate_log
from diffdrive.logs.fit import decorrelated, fit_noise
from diffdrive.logs.format import Log
from diffdrive.logs.record import record_log
from diffdrive.logs.toml_out import to_toml
from diffdrive.scenario import load_scenario
from diffdrive.scenario.schema import Scenario

PARAMS = ["sensors.landmarks.sigma_range", "sensors.landmarks.sigma_bearing"]
RANGE, BEARING = PARAMS
# a camera range error common to every landmark, first-order Gauss–Markov: σ_c and T_c
SIGMA_C, T_C = 0.15, 5.0


def _common_range_error(log: Log, seed: int) -> Log:
    """``log`` with c(t) added to every landmark range, c exactly discretised on the rows'
    times: c_k = φ c_k−1 + √(1 − φ²) σ_c w_k, φ = exp(−Δt/T_c)."""
    rng = np.random.default_rng(seed)
    c = np.zeros(log.t.size)
    for k in range(1, c.size):
        phi = np.exp(-(log.t[k] - log.t[k - 1]) / T_C)
        c[k] = phi * c[k - 1] + np.sqrt(1.0 - phi * phi) * SIGMA_C * rng.standard_normal()
    Z = log.readings["landmarks"].copy()
    Z[:, 1::3] += c[:, None]  # (id, range, bearing) per slot
    return dataclasses.replace(log, readings={**log.readings, "landmarks": Z})


@pytest.fixture(scope="module")
def logs() -> tuple[Scenario, Log, Log]:
    s = load_scenario("mrclam-like", ["duration=120"])
    white = record_log(s, 3)
    return s, white, _common_range_error(white, 0)


def _nees(log: Log, s: Scenario, values: np.ndarray) -> tuple[float, tuple[float, float]]:
    summary = estimate_log(log, s, dict(zip(PARAMS, values.tolist(), strict=True))).summary
    return summary["nees_mean_filter"], tuple(summary["nees_band_95"])


def test_white_readings_keep_their_fitted_sigmas(logs: tuple) -> None:
    s, white, _ = logs
    fit = fit_noise([white], s, PARAMS)
    dec = decorrelated(fit, [white], s)
    tau = dec.extra["correlation_factor"]
    assert 1.0 <= tau[RANGE] < 1.15 and 1.0 <= tau[BEARING] < 1.15, tau
    np.testing.assert_allclose(dec.value, fit.value, rtol=0.08)
    np.testing.assert_allclose(dec.extra["ml_value"], fit.value, rtol=0)
    nees, (lo, hi) = _nees(white, s, dec.value)
    assert lo <= nees <= hi, (nees, lo, hi)


def test_a_persistent_range_error_is_scaled_out_of_the_filter(logs: tuple) -> None:
    s, _, bad = logs
    fit = fit_noise([bad], s, PARAMS)
    dec = decorrelated(fit, [bad], s)
    tau = dec.extra["correlation_factor"]
    assert tau[RANGE] > 10.0 and tau[BEARING] < 1.15, tau  # only the ranges are correlated
    np.testing.assert_allclose(dec.value, fit.value * np.sqrt([tau[RANGE], tau[BEARING]]),
                               rtol=1e-12)
    ml_nees, (lo, hi) = _nees(bad, s, fit.value)
    dec_nees, (lo2, hi2) = _nees(bad, s, dec.value)
    assert ml_nees > 5.0 * hi, (ml_nees, hi)  # the ML σ: one reading's, taken as independent
    assert lo2 <= dec_nees <= hi2, (dec_nees, lo2, hi2)


def test_the_scaling_is_the_filter_that_runs_own(logs: tuple) -> None:
    """The fixed point σ = σ̂ √τ(σ): the τ's the scaled filter's own innovations give are the
    ones it was scaled by (within the iteration's 1 %, squared), and a few passes get there."""
    from diffdrive.logs.fit import correlation_factors

    s, _, bad = logs
    dec = decorrelated(fit_noise([bad], s, PARAMS), [bad], s)
    tau = dec.extra["correlation_factor"]
    again = correlation_factors([bad], s, PARAMS, dec.value)
    for n in PARAMS:
        assert again[n] == pytest.approx(tau[n], rel=0.03), (n, again[n], tau[n])
    assert 1 <= dec.extra["correlation_passes"] <= 12


def test_fit_cli_scales_the_written_sigmas(logs: tuple, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    s, _, bad = logs
    log_path = tmp_path / "bad.csv"
    write(bad, log_path)
    model = s.model_dump(mode="json")
    model["fit"] = {"params": PARAMS, "correlated_readings": True}
    scn = tmp_path / "model.toml"
    scn.write_text(to_toml(model))
    runs = {}
    for tag, extra in (("on", []), ("off", ["--no-correlated-readings"])):
        out = tmp_path / tag
        assert main(["fit", str(log_path), "--model", str(scn), "--out", str(out),
                     "--grid", "3", *extra]) == 0
        runs[tag] = (json.loads((out / "summary.json").read_text()),
                     tomllib.loads((out / "fitted_params.toml").read_text()))
    on, on_params = runs["on"]
    off, off_params = runs["off"]
    assert "correlation_factor" not in off
    tau = on["correlation_factor"][RANGE]
    assert tau > 10.0
    ml = dict(zip(PARAMS, on["ml_value"], strict=True))
    written = on_params["sensors"]["landmarks"]["sigma_range"]
    assert written == pytest.approx(ml[RANGE] * np.sqrt(tau), rel=1e-9)
    assert off_params["sensors"]["landmarks"]["sigma_range"] == pytest.approx(ml[RANGE],
                                                                             rel=1e-6)
    assert "for correlated readings" in capsys.readouterr().out


def test_a_bad_correlated_readings_value_is_one_line(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]
                                                      ) -> None:
    scn = tmp_path / "m.toml"
    scn.write_text('[fit]\nparams = ["sensors.heading.sigma"]\ncorrelated_readings = "often"\n')
    assert main(["run", str(scn), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "correlated_readings" in err and "m.toml" in err
    assert not (tmp_path / "o").exists()
