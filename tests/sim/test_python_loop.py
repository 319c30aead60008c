"""The step-by-step loop (``Batch.python_step``) and users' Python components in it.

Built-in components stepped from Python must equal the compiled loop bit for bit (the same
stage kernels). Users' components are checked against implementations written here from the
papers and from model.md, sharing no code with the package.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from diffdrive.components import Context, PlantStep
from diffdrive.scenario import load_scenario
from diffdrive.sim.engine import Batch, Result, simulate

SLIDING = "diffdrive.examples.sliding_mode:sliding_mode"
PURSUIT = "diffdrive.examples.pure_pursuit:pure_pursuit"
SHORT = ["duration=3"]


def stepped(s: Any, seeds: list[int]) -> Result:
    b = Batch(s, seeds)
    for k0 in range(0, b.T + 1, b.chunk):
        for kk in range(b.load_chunk(k0)):
            b.python_step(kk)
        b.close_chunk()
    return b.result()


def assert_same(a: Result, b: Result, tol: float = 0.0) -> None:
    for key in a.metrics:
        np.testing.assert_allclose(b.metrics[key], a.metrics[key], rtol=tol, atol=tol,
                                   err_msg=key)
    for key in a.trajectories:
        np.testing.assert_allclose(b.trajectories[key], a.trajectories[key], rtol=tol,
                                   atol=tol, err_msg=key)
    assert list(a.status) == list(b.status)


@pytest.mark.parametrize("name", ["paper-straight", "paper-straight-ukf", "pset-trial-5",
                                  "every-feature"])
def test_python_steps_are_the_compiled_loop(name: str) -> None:
    s = load_scenario(name, SHORT if name != "pset-trial-5" else [])
    assert_same(simulate(s, seeds=[3, 4]), stepped(s, [3, 4]))


@pytest.mark.parametrize("law", [SLIDING, PURSUIT])
@pytest.mark.parametrize("preset", ["paper-straight", "paper-straight-ukf"])
def test_compiled_and_python_forms_agree(law: str, preset: str) -> None:
    a = simulate(load_scenario(preset, SHORT + [f"controller.kinematic={law}"]), seeds=[1, 2])
    b = simulate(load_scenario(preset, SHORT + [f"controller.kinematic={law}_py"]),
                 seeds=[1, 2])
    assert a.engine == "compiled" and a.engine_reason == ""
    assert b.engine == "python" and "plain Python" in b.engine_reason
    assert b.member_metrics(0)["engine_reason"] == b.engine_reason
    assert_same(a, b, 1e-12)


KINEMATIC = ["robot.mode=kinematic", "controller.dynamic=none", "robot.integrator=exact"]


def sliding_mode_reference(eD: Any, eL: Any, eth: Any, v_d: float, Q1: float = 2.0,
                           Q2: float = 4.0, P1: float = 0.05, P2: float = 0.2, k0: float = 4.0,
                           phi: float = 0.05) -> tuple[Any, Any]:
    """Yang & Kim (1999) with the reaching law ṡ = −Q s − P sat(s/φ), ω_d = v̇_d = 0."""
    sat = lambda x: np.clip(x / phi, -1.0, 1.0)  # noqa: E731
    alpha = np.arctan(k0 * v_d * eL)
    dalpha = k0 * v_d / (1.0 + (k0 * v_d * eL) ** 2)
    s2 = eth + alpha
    den = 1.0 + dalpha * eD
    den = np.sign(den) * np.maximum(np.abs(den), 0.1)
    w = (dalpha * v_d * np.sin(eth) + Q2 * s2 + P2 * sat(s2)) / den
    return w * eL + v_d * np.cos(eth) + Q1 * eD + P1 * sat(eD), w


def test_sliding_mode_commands_its_formula_and_converges() -> None:
    s = load_scenario("paper-straight", KINEMATIC + [f"controller.kinematic={SLIDING}"])
    tr = simulate(s).member_trajectory(0)
    v, w = sliding_mode_reference(tr["e_D"], tr["e_L"], tr["e_theta"], 1.0)
    np.testing.assert_allclose(tr["v_cmd"], v, atol=1e-12)
    np.testing.assert_allclose(tr["omega_cmd"], w, atol=1e-12)
    s1 = tr["e_D"]
    s2 = tr["e_theta"] + np.arctan(4.0 * tr["e_L"])
    # on the kinematic plant the surfaces reach zero and stay there
    assert abs(s1[-1]) < 1e-6 and abs(s2[-1]) < 1e-6 and tr["position_error"][-1] < 1e-4


def test_pure_pursuit_commands_its_formula() -> None:
    s = load_scenario("paper-circle", KINEMATIC + [f"controller.kinematic={PURSUIT}",
                                                   "controller.params={lookahead = 0.3}"])
    tr = simulate(s).member_trajectory(0)
    gx = tr["e_D"] + 0.3 * np.cos(tr["e_theta"])
    gy = tr["e_L"] + 0.3 * np.sin(tr["e_theta"])
    v_d = 1.0 if s.reference.kind != "circle" else s.reference.speed
    v = v_d * np.cos(tr["e_theta"]) + tr["e_D"]
    np.testing.assert_allclose(tr["v_cmd"], v, atol=1e-12)
    np.testing.assert_allclose(tr["omega_cmd"], 2.0 * gy / (gx ** 2 + gy ** 2) * v, atol=1e-12)
    assert tr["position_error"][-1] < 0.1


# ---- a user's plant, reference and estimators, written here from model.md ------------------

class ArcPlant:
    """The kinematic plant with the exact arc step (model.md §2), noise-free, numpy."""

    kinematic = True

    def __init__(self, ctx: Context) -> None:
        self.l, self.r, self.dt = ctx.robot[2], ctx.robot[3], ctx.dt

    def reset(self, pose: Any, V: Any) -> None:
        self.pose = pose.copy()

    def step(self, k: int, cmd: Any, faults: Any, eps: Any) -> PlantStep:
        v, w = cmd[:, 0], cmd[:, 1]
        x, y, th = self.pose.T
        dt = self.dt
        small = np.abs(w * dt) < 1e-9
        ws = np.where(small, 1.0, w)
        xn = np.where(small, x + v * dt * np.cos(th + 0.5 * w * dt),
                      x + v / ws * (np.sin(th + w * dt) - np.sin(th)))
        yn = np.where(small, y + v * dt * np.sin(th + 0.5 * w * dt),
                      y - v / ws * (np.cos(th + w * dt) - np.cos(th)))
        self.pose = np.stack([xn, yn, th + w * dt], axis=1)
        V = np.stack([v, w], axis=1)
        u = np.stack([(v - self.l * w) / self.r, (v + self.l * w) / self.r], axis=1)
        return PlantStep(self.pose.copy(), V, V.copy(), u)


def test_a_python_plant_runs_in_the_loop() -> None:
    base = KINEMATIC + ["duration=5"]
    a = simulate(load_scenario("paper-circle", base))
    b = simulate(load_scenario("paper-circle", base), components={"plant": ArcPlant})
    assert b.engine == "python" and "plant" in b.engine_reason
    np.testing.assert_allclose(b.trajectories["x"], a.trajectories["x"], atol=1e-9)
    np.testing.assert_allclose(b.trajectories["theta"], a.trajectories["theta"], atol=1e-9)
    np.testing.assert_allclose(b.metrics["final_position_error_m"],
                               a.metrics["final_position_error_m"], atol=1e-9)


def line_reference(ctx: Context) -> Any:
    x0, y0 = ctx.params["x0"], ctx.params["y0"]

    def ref(t: Any) -> tuple[Any, ...]:
        z = np.zeros_like(t)
        return x0 + t, y0 + z, z, 1.0 + z, z, z, z
    return ref


def test_a_custom_reference_equals_the_built_in_line(tmp_path: Any, monkeypatch: Any) -> None:
    mod = tmp_path / "myrefs.py"
    mod.write_text("from tests_ref_impl import line_reference\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("DIFFDRIVE_ALLOW_CODE", "myrefs")  # the user's own module, allowed
    (tmp_path / "tests_ref_impl.py").write_text(
        "import numpy as np\n"
        "def line_reference(ctx):\n"
        "    x0, y0 = ctx.params['x0'], ctx.params['y0']\n"
        "    def ref(t):\n"
        "        z = np.zeros_like(t)\n"
        "        return x0 + t, y0 + z, z, 1.0 + z, z, z, z\n"
        "    return ref\n")
    a = simulate(load_scenario("paper-straight", SHORT))
    b = simulate(load_scenario("paper-straight", SHORT + [
        'reference={kind = "custom", function = "myrefs:line_reference", '
        "params = {x0 = 0.0, y0 = 4.0}}"]))
    assert b.engine == "compiled"  # a reference is sampled ahead: it needs no Python step
    assert_same(a, b, 1e-12)


class NumpyKF:
    """The KF on V of model.md §7 (F = I, B = dt M⁻¹B̄, encoders H = I), numpy."""

    def __init__(self, ctx: Context) -> None:
        s = ctx.scenario
        m, inertia, l, r = ctx.robot[:4]
        MB = np.array([[1 / (m * r), 1 / (m * r)], [l / (inertia * r), -l / (inertia * r)]])
        self.B = ctx.dt * MB
        q = s.robot.torque_noise_std ** 2
        self.Q = ctx.dt ** 2 * MB @ (q * np.eye(2)) @ MB.T + 1e-9 * np.eye(2)

    def reset(self, x0: Any, P0: Any) -> None:
        self.x, self.P = x0.copy(), P0.copy()

    def predict(self, k: int, tau: Any, dt: float) -> None:
        self.x = self.x + tau @ self.B.T
        self.P = self.P + self.Q

    def update(self, k: int, z: Any, ok: Any, model: Any) -> Any:
        assert model.kind == "encoders"
        R = np.einsum("ni,ij->nij", model.sigma(z) ** 2, np.eye(2))
        S = self.P + R
        K = self.P @ np.linalg.inv(S)
        x = self.x + np.einsum("nij,nj->ni", K, z - self.x)
        IK = np.eye(2) - K
        P = IK @ self.P @ IK.transpose(0, 2, 1) + K @ R @ K.transpose(0, 2, 1)
        self.x = np.where(ok[:, None], x, self.x)
        self.P = np.where(ok[:, None, None], P, self.P)
        return np.zeros(len(ok), dtype=np.int64)


class NumpyEKF:
    """The pose EKF of model.md §7 (Euler step of (v̂, ω̂), Q = G P_V Gᵀ + Q_p, pose sensor),
    numpy."""

    def __init__(self, ctx: Context) -> None:
        self.qp = np.diag(np.asarray(ctx.scenario.estimation.process_pose_std) ** 2)

    def reset(self, x0: Any, P0: Any) -> None:
        self.x, self.P = x0.copy(), P0.copy()

    def predict(self, k: int, u: Any, PV: Any, dt: float) -> None:
        th = self.x[:, 2]
        n = len(th)
        G = np.zeros((n, 3, 2))
        G[:, 0, 0], G[:, 1, 0], G[:, 2, 1] = dt * np.cos(th), dt * np.sin(th), dt
        F = np.tile(np.eye(3), (n, 1, 1))
        F[:, 0, 2], F[:, 1, 2] = -dt * u[:, 0] * np.sin(th), dt * u[:, 0] * np.cos(th)
        self.x = self.x + dt * np.stack([u[:, 0] * np.cos(th), u[:, 0] * np.sin(th), u[:, 1]],
                                        axis=1)
        Q = G @ PV @ G.transpose(0, 2, 1) + self.qp
        self.P = F @ self.P @ F.transpose(0, 2, 1) + Q

    def update(self, k: int, z: Any, ok: Any, model: Any) -> Any:
        assert model.kind == "pose"
        y = z - self.x
        y[:, 2] = (y[:, 2] + np.pi) % (2 * np.pi) - np.pi
        R = np.einsum("ni,ij->nij", model.sigma(z) ** 2, np.eye(3))
        K = self.P @ np.linalg.inv(self.P + R)
        IK = np.eye(3) - K
        x = self.x + np.einsum("nij,nj->ni", K, y)
        P = IK @ self.P @ IK.transpose(0, 2, 1) + K @ R @ K.transpose(0, 2, 1)
        self.x = np.where(ok[:, None], x, self.x)
        self.P = np.where(ok[:, None, None], P, self.P)
        return np.zeros(len(ok), dtype=np.int64)


def test_python_estimators_equal_the_built_in_kf_and_ekf() -> None:
    s = load_scenario("paper-straight-ukf", SHORT + ["estimation.pose_filter=ekf",
                                                     "estimation.velocity_input=posterior"])
    a = simulate(s, seeds=[5, 6])
    b = simulate(s, seeds=[5, 6], components={"velocity_estimator": NumpyKF,
                                              "pose_estimator": NumpyEKF})
    assert b.engine == "python"
    for key in ("x_hat", "theta_hat", "v_hat", "P_xx", "P_thth", "P_vv", "x"):
        np.testing.assert_allclose(b.trajectories[key], a.trajectories[key], atol=1e-9,
                                   err_msg=key)
    np.testing.assert_allclose(b.metrics["nees_mean"], a.metrics["nees_mean"], rtol=1e-8)
    assert np.all(b.metrics["filter_updates"] == a.metrics["filter_updates"])


class LidarArcPlant(ArcPlant):
    """ArcPlant with its own range finders: the closed-form distance to the walls of an
    axis-aligned rectangle, plus a bias."""

    def __init__(self, ctx: Context, bias: float = 0.0) -> None:
        super().__init__(ctx)
        a = ctx.scenario.arena
        cx, cy = a.center
        self.box = (cx - a.width / 2, cx + a.width / 2, cy - a.height / 2, cy + a.height / 2)
        self.bias = bias

    def ranges(self, beams: Any, max_range: float) -> Any:
        x0, x1, y0, y1 = self.box
        x, y, th = (self.pose[:, j:j + 1] for j in range(3))
        c, s = np.cos(th + beams), np.sin(th + beams)
        with np.errstate(divide="ignore"):
            tx = np.where(c > 0, (x1 - x) / c, np.where(c < 0, (x0 - x) / c, np.inf))
            ty = np.where(s > 0, (y1 - y) / s, np.where(s < 0, (y0 - y) / s, np.inf))
        return np.minimum(np.minimum(tx, ty) + self.bias, max_range)


@pytest.mark.parametrize("bias", [0.0, 0.03])
def test_a_plant_s_own_range_finders_feed_the_filter(bias: float) -> None:
    sets = ["robot.wheel_rate_noise_std=0", "robot.slip_std=0", "robot.integrator=exact",
            "duration=4"]
    s = load_scenario("pset-trial-5", sets)
    a = simulate(s, seeds=[2])
    b = simulate(s, seeds=[2], components={"plant": lambda ctx: LidarArcPlant(ctx, bias)})
    np.testing.assert_allclose(b.trajectories["x"], a.trajectories["x"], atol=1e-9)
    gap = np.abs(b.trajectories["x_hat"] - a.trajectories["x_hat"]).max()
    if bias == 0.0:  # the same ranges as the map's ray cast: the same estimates
        assert gap < 1e-9
    else:  # a biased lidar moves the estimate: the filter read the plant's ranges
        assert gap > 1e-3
