"""The wheel model and the Euler step are written once: every other form calls that one."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from diffdrive.estimation import unicycle_step, wheel_step
from diffdrive.models import RobotParams, wheels_to_body

SRC = Path(__file__).resolve().parents[2] / "src" / "diffdrive"


def _definitions(name: str) -> list[str]:
    pat = re.compile(rf"^\s*def {name}\(", re.MULTILINE)
    return sorted(str(p.relative_to(SRC)) for p in SRC.rglob("*.py") if pat.search(p.read_text()))


def test_wheels_to_body_is_defined_once() -> None:
    assert _definitions("wheels_to_body") == ["models/kernels.py", "models/kinematics.py"]
    # the batched one is the kernel broadcast, not a second formula
    text = (SRC / "models" / "kinematics.py").read_text()
    body = text.split("def wheels_to_body(", 1)[1].split("\ndef ", 1)[0]
    assert "_to_body(" in body and "p.r" in body


def test_wheels_to_body_is_the_closed_form() -> None:
    rng = np.random.default_rng(0)
    p = RobotParams(m=1.0, I=1.0, l=float(rng.uniform(0.01, 2)), r=float(rng.uniform(0.01, 1)))
    phi = rng.uniform(-20, 20, (50, 2))  # (φ̇_L, φ̇_R)
    V = wheels_to_body(phi, p)
    np.testing.assert_allclose(V[:, 0], p.r / 2 * (phi[:, 1] + phi[:, 0]), rtol=1e-14)
    np.testing.assert_allclose(V[:, 1], p.r / (2 * p.l) * (phi[:, 1] - phi[:, 0]), rtol=1e-14)
    np.testing.assert_allclose(wheels_to_body(phi[0], p), V[0])  # unbatched in, unbatched out


def test_the_euler_step_is_the_closed_form() -> None:
    rng = np.random.default_rng(1)
    P, V, dt = rng.uniform(-3, 3, (40, 3)), rng.uniform(-2, 2, (40, 2)), rng.uniform(0, 1, 40)
    th = P[:, 2]
    want = P + dt[:, None] * np.stack([V[:, 0] * np.cos(th), V[:, 0] * np.sin(th), V[:, 1]], 1)
    np.testing.assert_allclose(unicycle_step(P, V, dt), want, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(unicycle_step(P[3], V[3], dt[3]), want[3], rtol=1e-14)
    p = RobotParams(m=1.0, I=1.0, l=0.0425, r=0.02)
    phi = rng.uniform(-5, 5, (40, 2))
    np.testing.assert_allclose(wheel_step(P, phi, dt, p),
                               unicycle_step(P, wheels_to_body(phi, p), dt), rtol=1e-15)


def _files_with(pattern: str) -> list[str]:
    pat = re.compile(pattern, re.MULTILINE)
    return sorted(str(p.relative_to(SRC)) for p in SRC.rglob("*.py") if pat.search(p.read_text()))


def test_the_filters_model_is_written_once() -> None:
    """Q_V, the kinematic and dynamic pose Q, the R floor and P0 each have one home; the log
    replay, the fit and the studies reach them through the plan (sim/plan.py)."""
    # Q_V = dt² M⁻¹B̄ diag(σ_τ²) (M⁻¹B̄)ᵀ + 1e-9 I: the input matrix is used in setup only
    assert _files_with(r"\binput_matrix\(") == ["models/dynamics.py", "sim/build.py"]
    # the pose filter's Q (G P_V Gᵀ + Q_p, or G_w Q_w G_wᵀ + Q_p): one function of the loop
    loop_src = (SRC / "sim" / "loop.py").read_text()
    q_body = loop_src.split("def _process_noise(", 1)[1].split("\n@", 1)[0]
    calls = re.findall(r"^\s+_gqg\(", loop_src, re.MULTILINE)
    assert len(calls) == 2 and q_body.count("_gqg(") == 2
    # the R floor: one constant, no literal floors of a σ elsewhere
    assert _files_with(r"^MIN_STD\s*=") == ["sensors/kernels.py"]
    assert _files_with(r"max\([^()]*,\s*1e-6\)") == []
    # P0 = diag(initial_pose_std² + initial_error_std²), floored: sim.plan.start_of
    # (fit.py writes a fitted floor into fitted.toml; it computes no P0)
    assert _files_with(r"\.initial_variance_floor\b") == ["logs/fit.py", "sim/plan.py"]
    assert "initial_variance_floor" in (SRC / "sim" / "plan.py").read_text().split(
        "def start_of(", 1)[1].split("\ndef ", 1)[0]
