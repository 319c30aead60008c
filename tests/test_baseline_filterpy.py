"""Tests of the FilterPy baseline loop (benchmarks/baseline_filterpy.py)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("filterpy")

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks.baseline_filterpy import (  # noqa: E402
    GAINS,
    PARAMS,
    final_position_error,
    run_baseline,
    wrap_angle,
)


@pytest.fixture(scope="module")
def noise_free_true_state() -> dict[str, np.ndarray]:
    """Noise-free run on true-state feedback, bioinspired law, 10 s."""
    return run_baseline(steps=1000, dt=0.01, use_filters=False, noise=False)


def test_wrap_angle_half_open() -> None:
    assert wrap_angle(math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap_angle(0.25) == 0.25


def test_noise_free_true_state_converges(noise_free_true_state: dict[str, np.ndarray]) -> None:
    out = noise_free_true_state
    assert out["t"][-1] == pytest.approx(10.0)
    err = final_position_error(out)
    assert err < 5e-3, f"final position error {err:.3e} m"


def test_neuron_state_bounded(noise_free_true_state: dict[str, np.ndarray]) -> None:
    v_s = noise_free_true_state["v_s"]
    assert np.all(v_s >= -GAINS["D"])
    assert np.all(v_s <= GAINS["B"])


def test_torque_law_nominal(noise_free_true_state: dict[str, np.ndarray]) -> None:
    out = noise_free_true_state
    m, inertia, l, r = PARAMS["m"], PARAMS["I"], PARAMS["l"], PARAMS["r"]
    v_acc = (out["tau_R"] + out["tau_L"]) / (m * r)
    w_acc = l * (out["tau_R"] - out["tau_L"]) / (inertia * r)
    e_v = out["v_cmd"] - out["v"]
    e_w = out["omega_cmd"] - out["omega"]
    np.testing.assert_allclose(v_acc - out["vdot_cmd"], GAINS["C4"] * e_v, rtol=0, atol=1e-12)
    np.testing.assert_allclose(w_acc - out["omegadot_cmd"], GAINS["C5"] * e_w, rtol=0, atol=1e-12)


def test_velocity_errors_decay_at_c4_c5() -> None:
    """One step of the nominal loop: e_{k+1} ≈ (1 − dt·C) e_k, up to the curvature of V_r.

    This checks the analytic v̇_r, ω̇_r against the loop's own evolution: a wrong derivative
    would leave a residual of order dt·|v̇_r| (up to 3e-3 here) or dt·|ω̇_r| (up to 0.11).
    """
    dt = 0.01
    out = run_baseline(steps=200, dt=dt, use_filters=False, noise=False)
    e_v = out["v_cmd"] - out["v"]
    e_w = out["omega_cmd"] - out["omega"]
    res_v = e_v[1:] - e_v[:-1] * (1 - dt * GAINS["C4"])
    res_w = e_w[1:] - e_w[:-1] * (1 - dt * GAINS["C5"])
    assert np.max(np.abs(res_v)) < 1e-3
    assert np.max(np.abs(res_w)) < 5e-3


def test_filtered_runs_converge() -> None:
    errs = [final_position_error(run_baseline(seed=s)) for s in range(5)]
    assert max(errs) < 0.1, f"final position errors {errs}"


def test_noise_free_filtered_matches_true_state(
    noise_free_true_state: dict[str, np.ndarray],
) -> None:
    out = run_baseline(use_filters=True, noise=False)
    for key in ("x_hat", "y_hat", "theta_hat", "v_hat", "omega_hat"):
        assert np.all(np.isfinite(out[key]))
    assert final_position_error(out) < 5e-3
    np.testing.assert_allclose(out["x"], noise_free_true_state["x"], atol=1e-3)
    np.testing.assert_allclose(out["y"], noise_free_true_state["y"], atol=1e-3)


def test_conventional_law_runs() -> None:
    out = run_baseline(use_filters=False, noise=False, kinematic="conventional")
    assert np.all(out["v_s"] == 0.0)
    assert final_position_error(out) < 5e-3


def test_seed_reproducible() -> None:
    a = run_baseline(steps=50, seed=3)
    b = run_baseline(steps=50, seed=3)
    for key in a:
        np.testing.assert_array_equal(a[key], b[key])


def test_bad_arguments() -> None:
    with pytest.raises(ValueError):
        run_baseline(steps=1, kinematic="pid")
    with pytest.raises(TypeError):
        run_baseline(steps=1, sigma_gps=1.0)
