"""The compiled fast path (diffdrive.sim.fast) against the numpy engine, member by member.

The numpy engine is the reference. Every comparison runs a batch of N = 8 members with
different seeds and initial poses through both engines and compares statuses, stop reasons,
every metric and every kept trajectory channel.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from diffdrive.scenario.loader import read_scenario_data, validate
from diffdrive.scenario.schema import Scenario
from diffdrive.sim import fast
from diffdrive.sim.engine import Result, simulate
from diffdrive.sim.noise import derive_seeds

pytestmark = pytest.mark.skipif(not fast.HAVE_NUMBA, reason="numba is not installed")

N = 8
SEEDS = derive_seeds(11, N)


def scenario(name: str, duration: float | None = None, **changes: Any) -> Scenario:
    """A preset with dotted-key changes, e.g. ``scenario("paper-straight", robot__mode=...)``.

    A value of None deletes the key (to switch a table to another kind).
    """
    data, _ = read_scenario_data(name)
    if duration is not None:
        data["duration"] = duration
    for key, value in changes.items():
        *path, last = key.split("__")
        node = data
        for part in path:
            node = node.setdefault(part, {})
        if value is None:
            node.pop(last, None)
        else:
            node[last] = value
    return validate(data, name)


def poses(s: Scenario, spread: float = 0.3) -> np.ndarray:
    """(N, 3) initial poses spread deterministically about the scenario's."""
    k = np.arange(N) - (N - 1) / 2
    return np.asarray(s.robot.initial_pose) + spread * np.column_stack([k, -0.5 * k, 0.1 * k])


def both(s: Scenario, seeds: list[int] = SEEDS, initial: np.ndarray | None = None,
         **kw: Any) -> tuple[Result, Result]:
    initial = poses(s) if initial is None else initial
    rf = fast.simulate_fast(s, seeds=seeds, initial_poses=initial, **kw)
    rn = simulate(s, seeds=seeds, initial_poses=initial, engine="numpy", **kw)
    return rf, rn


def assert_same_shape(rf: Result, rn: Result) -> None:
    """Statuses, reasons, kept members, names (in order) and integer metrics identical."""
    assert rf.status.tolist() == rn.status.tolist()
    assert rf.reasons == rn.reasons
    np.testing.assert_array_equal(rf.kept, rn.kept)
    assert list(rf.metrics) == list(rn.metrics)
    assert list(rf.trajectories) == list(rn.trajectories)
    assert set(rf.extras) == set(rn.extras)
    for k, v in rn.metrics.items():
        assert rf.metrics[k].dtype == v.dtype, k
        if np.issubdtype(v.dtype, np.integer):
            np.testing.assert_array_equal(rf.metrics[k], v, err_msg=k)


def assert_close(rf: Result, rn: Result, tol: float, nees_tol: float | None = None) -> None:
    """Everything identical in shape, every float within tol·(1 + |reference|) (the NEES,
    a difference of nearly equal poses weighted by P⁻¹ ~ 10⁴, within nees_tol)."""
    assert_same_shape(rf, rn)
    pairs = [(f"metric {k}", rf.metrics[k], v) for k, v in rn.metrics.items()]
    pairs += [(f"channel {k}", rf.trajectories[k], v) for k, v in rn.trajectories.items()]
    for k in ("envelope", "t"):
        if k in rn.extras:
            pairs.append((k, rf.extras[k], rn.extras[k]))
    if "consistency" in rn.extras:
        cf, cn = rf.extras["consistency"], rn.extras["consistency"]
        assert {k: cf[k] for k in ("runs", "nees_dof", "nis_dof")} == {
            k: cn[k] for k in ("runs", "nees_dof", "nis_dof")}
        pairs += [(f"consistency {k}", cf[k], cn[k]) for k in ("nees_avg", "nis_avg")]
    for what, a, b in pairs:
        t = nees_tol if nees_tol is not None and "nees" in what else tol
        np.testing.assert_allclose(a, b, rtol=t, atol=t, equal_nan=True, err_msg=what)


# ---------------------------------------------------------------------- true-state feedback
TRUE_STATE = {
    "kinematic": dict(robot__mode="kinematic", controller__dynamic="none"),
    "kinematic-rk4": dict(robot__mode="kinematic", controller__dynamic="none",
                          robot__integrator="rk4"),
    "dynamic-exact": dict(robot__integrator="exact"),
    "backstepping": dict(controller__kinematic="backstepping"),
    "saturation": dict(controller__v_max=0.8, controller__omega_max=1.0, robot__tau_max=5.0),
    "slip-torque-noise": dict(robot__torque_noise_std=0.3, robot__slip_std=0.02),
    "wheel-rate-limit": dict(robot__wheel_rate_max=1.2),
    "kinematic-slip-limit": dict(robot__mode="kinematic", controller__dynamic="none",
                                 robot__slip_std=0.05, robot__wheel_rate_max=1.5),
}


@pytest.mark.parametrize("name", ["paper-straight", "paper-circle", "figure8", "speed-jump"])
def test_true_state_presets_agree(name: str) -> None:
    """True-state loops: the same arithmetic in the same order, so agreement to rounding."""
    s = scenario(name, duration=4.0)
    assert fast.supports(s)
    assert_close(*both(s), tol=1e-12)


@pytest.mark.parametrize("variant", sorted(TRUE_STATE))
def test_true_state_variants_agree(variant: str) -> None:
    s = scenario("paper-circle", duration=3.0, **TRUE_STATE[variant])
    assert_close(*both(s), tol=1e-12)


def test_waypoint_reference_and_envelope_agree() -> None:
    s = scenario("paper-straight", duration=3.0, reference__kind="waypoints",
                 reference__start=None, reference__heading=None,
                 reference__points=[[0.0, 4.0], [2.0, 4.5], [4.0, 4.0]])
    rf, rn = both(s, envelope=True, keep=[3, 1, 3])  # kept twice: both columns filled
    assert_close(rf, rn, tol=1e-12)


def test_members_that_leave_the_arena_stop_at_the_same_step() -> None:
    """The members converge onto the reference and run out through x = 3.5 at slightly
    different steps; one starts outside and is stopped after its first step."""
    s = scenario("paper-straight", duration=3.65,
                 arena={"kind": "rectangle", "width": 5.0, "height": 3.0, "center": [1.0, 3.5]})
    initial = poses(s, spread=0.4)
    initial[0, 0] = -2.0
    rf, rn = both(s, initial=initial, envelope=True)
    assert (rn.status == "left_arena").sum() >= 3 and (rn.status == "ok").any()
    assert rn.reasons[0] == "robot outside the arena at step 1"
    assert_close(rf, rn, tol=1e-12)


def test_diverging_members_stop_with_the_same_reason() -> None:
    """One member 300 km behind the reference under the conventional law (v_r = C1 e_D):
    it blows up at its second step. Then a batch started past the velocity bound."""
    s = scenario("speed-jump", duration=1.0, controller__kinematic="backstepping")
    initial = poses(s)
    initial[2, 0] = -3e5
    rf, rn = both(s, initial=initial)
    assert rn.status[2] == "diverged" and rn.reasons[2].startswith(
        "state not finite or unbounded at step ")
    assert_close(rf, rn, tol=1e-12)
    s2 = scenario("paper-straight", duration=0.5, robot__initial_velocity=[2e6, 0.0])
    rf, rn = both(s2)
    assert (rn.status == "diverged").all()
    assert_close(rf, rn, tol=1e-12)


# --------------------------------------------------------------------- estimated feedback
ESTIMATED = {
    "straight": ("paper-straight-ukf", {}),
    "circle": ("paper-circle-ukf", {}),
    "heading-sensor": ("paper-straight-ukf", dict(sensors__heading={"enabled": True})),
    "pose-every-step": ("paper-straight-ukf", dict(sensors__pose__rate_hz=None)),
    "pose-10Hz-encoders-50Hz": ("paper-circle-ukf", dict(sensors__pose__rate_hz=10.0,
                                                         sensors__encoders__rate_hz=50.0)),
    "posterior-input": ("paper-straight-ukf", dict(estimation__velocity_input="posterior")),
    "ekf-heading": ("paper-circle-ukf", dict(estimation__pose_filter="ekf",
                                             sensors__heading={"enabled": True})),
    "no-pose-sensor": ("paper-straight-ukf", dict(sensors__pose__enabled=False,
                                                  sensors__heading={"enabled": True})),
}


def _estimated(variant: str, duration: float, **more: Any) -> Scenario:
    name, changes = ESTIMATED[variant]
    return scenario(name, duration=duration, **{**changes, **more})


def _reference_spread(s: Scenario, rn: Result, initial: np.ndarray) -> dict[str, np.ndarray]:
    """How far the numpy engine's own N = 8 batch is from its N = 1 runs, per channel."""
    singles = [simulate(s, seeds=[SEEDS[i]], initial_poses=initial[i:i + 1], engine="numpy")
               for i in range(N)]
    return {f"channel {k}": np.abs(v - np.column_stack([r.trajectories[k][:, 0]
                                                        for r in singles]))
            for k, v in rn.trajectories.items()}


def assert_close_as_reference(rf: Result, rn: Result, spread: dict[str, np.ndarray],
                              tol: float) -> None:
    """Per trajectory channel, with differences relative to 1 + |numpy|: the worst
    |fast − numpy| is at most 4 × the worst of the numpy engine's own N = 8 vs N = 1 spread,
    plus tol. (Not per metric: a peak or a final value is one sample of the run, and the two
    spreads at one sample need not be alike.)"""
    assert_same_shape(rf, rn)
    for k, b in rn.trajectories.items():
        a = rf.trajectories[k]
        assert not (np.isnan(a) ^ np.isnan(b)).any(), k
        ok = ~np.isnan(b)
        scale = 1.0 + np.abs(b)
        worst = float(np.max(np.abs(a - b) / scale, where=ok, initial=0.0))
        own = float(np.max(spread[f"channel {k}"] / scale, where=ok, initial=0.0))
        assert worst <= 4.0 * own + tol, (
            f"{k}: worst relative |fast - numpy| = {worst:.3g}, numpy's own spread {own:.3g}")


@pytest.mark.parametrize("variant", sorted(ESTIMATED))
def test_estimated_single_step_agrees(variant: str) -> None:
    """One closed-loop step (duration = dt) from identical initial states: the KF, the UKF
    (or EKF) and the controller on their output agree with the numpy filters to 1e-12."""
    s = _estimated(variant, 0.01)
    assert fast.supports(s)
    assert_close(*both(s), tol=1e-12)


@pytest.mark.parametrize("variant", sorted(ESTIMATED))
def test_estimated_well_conditioned_weights_agree_to_rounding(variant: str) -> None:
    """Full runs with α = 1 (W0 = 0, Wᵢ = 1/6): nothing amplifies rounding, so the two
    engines agree to 1e-12 over the run (the NEES, which weights a difference of nearly
    equal poses by P⁻¹, to 1e-10)."""
    s = _estimated(variant, 2.0, estimation__alpha=1.0)
    assert_close(*both(s), tol=1e-12, nees_tol=1e-10)


@pytest.mark.parametrize("variant", ["straight", "heading-sensor", "ekf-heading"])
def test_estimated_full_runs_agree(variant: str) -> None:
    """Full runs with the presets' α = 1e-3.

    With α = 1e-3, κ = 0 the Merwe weights are W0 = λ/(n + λ) ≈ −1·10⁶ and
    Wᵢ = 1/(2(n + λ)) ≈ +1.7·10⁵ (they sum to 1). The UKF's means are sums centred on the
    first point, so their summation order no longer matters (one step agrees to 1e-12), but
    mean and covariance still weight the sigma points' deviations from the centre by
    1.7·10⁵: a last-bit difference in a propagated point (numpy's SIMD exp against libm's,
    BLAS's summation order and fused multiply-adds in numpy's small matrix products) comes
    out 10⁵ times larger in x̂, and the closed loop carries it along. The differences stay
    bounded because the loop is stable: ~1e-9 on poses and estimates, ~2e-8 on torques and
    commands (relative to 1 + |value|) after 3 s, ~1e-6 on the NEES. The numpy engine is no
    closer to itself across batch sizes (its N = 1 and N = 8 runs of one member), which is
    what the first check asserts; the second bounds the levels."""
    s = _estimated(variant, 3.0)
    initial = poses(s)
    rf, rn = both(s, initial=initial)
    assert_close_as_reference(rf, rn, _reference_spread(s, rn, initial), tol=1e-12)
    tight = {"x", "y", "theta", "x_hat", "y_hat", "theta_hat", "position_error"}
    for what, got, ref in (("channel", rf.trajectories, rn.trajectories),
                           ("metric", rf.metrics, rn.metrics)):
        for k, v in ref.items():
            t = 1e-5 if "nees" in k else (1e-8 if k in tight else 1e-7)
            np.testing.assert_allclose(got[k], v, rtol=t, atol=t, equal_nan=True,
                                       err_msg=f"{what} {k}")


def test_estimated_member_diverges_by_its_state() -> None:
    s = _estimated("straight", 0.5, controller__kinematic="backstepping")
    initial = poses(s)
    initial[5, 0] = -3e5
    rf, rn = both(s, initial=initial)
    assert rn.status[5] == "diverged" and (rn.status != "diverged").sum() == N - 1
    assert_close_as_reference(rf, rn, _reference_spread(s, rn, initial), tol=1e-12)


# ------------------------------------------------------- plant faults, decimation, streaming
PLANT_FAULTS = {"slip": [{"t_start": 0.5, "t_end": 1.2, "fraction": 0.3, "wheel": "left"},
                         {"t_start": 1.0, "t_end": 1.5, "fraction": 0.2}],
                "stuck": [{"wheel": "right", "t_start": 1.6, "t_end": 1.9}]}


@pytest.mark.parametrize("name", ["paper-circle", "paper-circle-ukf"])
def test_plant_faults_agree(name: str) -> None:
    """Slip episodes (overlapping, one wheel and both) and a stuck wheel."""
    s = scenario(name, duration=2.5, robot__faults=PLANT_FAULTS,
                 **({"estimation__alpha": 1.0} if name.endswith("ukf") else {}))
    assert fast.supports(s)
    assert_close(*both(s), tol=1e-12, nees_tol=1e-10)


def test_kinematic_stuck_wheel_agrees() -> None:
    s = scenario("paper-straight", duration=2.0, robot__mode="kinematic",
                 controller__dynamic="none", robot__faults={"stuck": PLANT_FAULTS["stuck"]})
    assert_close(*both(s), tol=1e-12)


@pytest.mark.parametrize("name", ["paper-straight", "paper-straight-ukf"])
def test_decimated_and_streamed_trajectories_agree(name: str, tmp_path: Any) -> None:
    s = scenario(name, duration=1.03, **({"estimation__alpha": 1.0} if "ukf" in name else {}))
    paths = {e: tmp_path / f"{e}.csv" for e in ("fast", "numpy")}
    rf = simulate(s, seeds=SEEDS, keep=[2, 5], decimate=10, stream_to=paths["fast"],
                  engine="fast")
    rn = simulate(s, seeds=SEEDS, keep=[2, 5], decimate=10, stream_to=paths["numpy"],
                  engine="numpy")
    assert rn.trajectories["t"].shape == (12, 2)
    assert_close(rf, rn, tol=1e-12, nees_tol=1e-10)
    lines = {e: p.read_text().splitlines() for e, p in paths.items()}
    assert len(lines["fast"]) == len(lines["numpy"]) == s.steps + 2
    assert lines["fast"][0] == lines["numpy"][0]
    got = np.genfromtxt(paths["fast"], delimiter=",", skip_header=1)
    ref = np.genfromtxt(paths["numpy"], delimiter=",", skip_header=1)
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-12)


# ----------------------------------------------------------------------- covariance repair
@pytest.fixture(scope="module")
def repair() -> Any:
    """The kernel's repair helpers on one matrix: (code, repaired matrix, factor/inverse)."""
    import numba

    @numba.njit(error_model="numpy")
    def run(A: np.ndarray, inverse: bool) -> tuple[int, np.ndarray]:
        n = A.shape[0]
        wk = np.zeros(fast.SCRATCH)
        for i in range(n):
            for j in range(n):
                wk[fast._OA + 3 * i + j] = A[i, j]
        if inverse:
            r = fast._inv_repair(wk, fast._OA, fast._OSI, fast._OL, n)
        else:
            r = fast._chol_repair(wk, fast._OA, fast._OL, n, False)
        out = np.zeros((2, n, n))
        for i in range(n):
            for j in range(n):
                out[0, i, j] = wk[fast._OA + 3 * i + j]
                out[1, i, j] = wk[(fast._OSI if inverse else fast._OL) + 3 * i + j]
        return r, out

    return run


def _spd_like(eigs: list[float], seed: int) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).standard_normal((len(eigs), len(eigs))))
    return (q * np.asarray(eigs)) @ q.T


@pytest.mark.parametrize("eigs", [[1.0, 0.5, -0.1], [1e-4, 1e-12, -1e-9], [2.0, 0.0, 0.0],
                                  [1.0, -1e-17], [3.0, 1e-3], [-1.0]])
def test_covariance_repair_matches_the_numpy_filters(repair: Any, eigs: list[float]) -> None:
    """Symmetrise, clip the eigenvalues to max(1e-12, 64 ε max|λ|) (raised until Cholesky
    succeeds) and count the repair, as ``_tcore.chol_repair`` / ``inv_repair`` do; the
    kernel's eigen-decomposition is Jacobi's, LAPACK's in numpy, so to rounding."""
    from diffdrive.estimation import _tcore as tc

    A = _spd_like(eigs, len(eigs))
    A[0, -1] += 1e-13  # not exactly symmetric
    code, (fixed, L) = repair(A, False)
    As, Lr, bad = tc.chol_repair(A[:, :, None].copy())
    assert code == int(bad[0])
    scale = np.abs(A).max()
    np.testing.assert_allclose(fixed, As[:, :, 0], rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(L, Lr[:, :, 0], rtol=0, atol=1e-9 * np.sqrt(scale))
    S = 0.5 * (A + A.T)
    code, (fixed, _) = repair(S, True)  # (its inverse: condition number ~1e12, not compared)
    Ss, _, bad = tc.inv_repair(S[:, :, None].copy(), symmetric=True)
    assert code == int(bad[0])
    np.testing.assert_allclose(fixed, Ss[:, :, 0], rtol=0, atol=1e-12 * scale)


def test_non_finite_covariance_is_irreparable(repair: Any) -> None:
    A = np.eye(3)
    A[1, 1] = np.nan
    assert repair(A, False)[0] == -1 and repair(A, True)[0] == -1


# ----------------------------------------------------------------------- batch invariance
@pytest.mark.parametrize("name", ["paper-straight-ukf", "paper-circle"])
def test_batch_size_does_not_change_a_member(name: str) -> None:
    """N = 64 (threads) and N = 1 (serial) give bit-identical members."""
    s = scenario(name, duration=2.0)
    seeds = derive_seeds(3, 64)
    big = fast.simulate_fast(s, seeds=seeds, keep=[0, 17, 63])
    for j, i in enumerate((0, 17, 63)):
        one = fast.simulate_fast(s, seeds=[seeds[i]])
        assert big.status[i] == one.status[0] and big.reasons[i] == one.reasons[0]
        for k, v in one.metrics.items():
            np.testing.assert_array_equal(big.metrics[k][i], v[0], err_msg=k)
        for k, v in one.trajectories.items():
            np.testing.assert_array_equal(big.trajectories[k][:, j], v[:, 0], err_msg=k)


# ------------------------------------------------------------------- coverage and the hook
def test_polygon_arena_is_not_supported_and_falls_back() -> None:
    s = scenario("paper-straight", duration=1.0,
                 arena={"kind": "polygon", "vertices": [[-1, 2], [6, 2], [6, 6], [-1, 6]]})
    assert not fast.supports(s)
    with pytest.raises(ValueError):
        fast.simulate_fast(s)
    with pytest.raises(ValueError):
        simulate(s, engine="fast")
    auto, ref = simulate(s), simulate(s, engine="numpy")
    for k, v in ref.trajectories.items():
        np.testing.assert_array_equal(auto.trajectories[k], v, err_msg=k)


@pytest.mark.parametrize("changes", [
    {"sensors__pose__faults": {"dropout_prob": 0.2}},
    {"sensors__encoders__faults": {"outlier_prob": 0.1}},
    {"estimation__gate_prob": 0.99},
])
def test_sensor_faults_and_gating_fall_back(changes: dict[str, Any]) -> None:
    s = scenario("paper-straight-ukf", duration=0.5, **changes)
    assert not fast.supports(s)
    auto, ref = simulate(s, seeds=SEEDS[:2]), simulate(s, seeds=SEEDS[:2], engine="numpy")
    for k, v in ref.metrics.items():
        np.testing.assert_array_equal(auto.metrics[k], v, err_msg=k)


def test_without_numba_nothing_is_supported(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(fast, "HAVE_NUMBA", False)
    assert not fast.supports(scenario("paper-straight"))


def test_auto_engine_takes_the_fast_path(monkeypatch: pytest.MonkeyPatch) -> None:
    s = scenario("paper-straight", duration=0.5)
    calls = []
    real = fast.simulate_fast

    def spy(*a: Any, **kw: Any) -> Result:
        calls.append(kw)
        return real(*a, **kw)

    monkeypatch.setattr(fast, "simulate_fast", spy)
    simulate(s, seeds=[1, 2])
    simulate(s, seeds=[1, 2], engine="fast")
    simulate(s, seeds=[1, 2], engine="numpy")
    assert len(calls) == 2
    with pytest.raises(ValueError):
        simulate(s, engine="cuda")


def test_progress_is_reported_at_the_same_steps() -> None:
    s = scenario("paper-straight", duration=3.0)
    seen: dict[str, list[int]] = {"fast": [], "numpy": []}
    for engine in seen:
        simulate(s, engine=engine, progress=seen[engine].append)
    assert seen["fast"] == seen["numpy"] == [0, 100, 200, 300]
