"""Logs of version 2: a time per row at any intervals, and velocity inputs (docs/logs.md).

The replay over a log's own intervals against a small numpy EKF written here (Euler on the held
(v, ω), Q = G diag(σ²) Gᵀ, pose updates), a constant (v, ω) against the exact arc, a log at one
step against its version-1 estimate, and the three formats' round trips."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2, multivariate_normal

from diffdrive.cli import main
from diffdrive.logs import from_arrays, read, write
from diffdrive.logs.estimate import estimate_log
from diffdrive.logs.format import Log, LogError, write_csv
from diffdrive.logs.offline import run_filter
from diffdrive.logs.record import record_log
from diffdrive.scenario import load_scenario
from diffdrive.scenario.schema import Scenario

# a kinematic model driven by logged (v, ω), its pose sensor the only reading
VELOCITY_MODEL = ["robot.inputs=velocity", "sensors.pose.enabled=true",
                  "sensors.heading.enabled=false", "sensors.ranges.enabled=false"]


def velocity_model(extra: list[str]) -> Scenario:
    return load_scenario("pset-trial-5", [*VELOCITY_MODEL, *extra])


def irregular_times(n: int, seed: int) -> np.ndarray:
    """Times from 0 at 5 … 20 ms intervals with a few 0.3 s gaps, in whole nanoseconds (what a
    ROS stamp holds, so a bag round trip keeps them)."""
    rng = np.random.default_rng(seed)
    d = rng.integers(5_000_000, 20_000_000, n - 1)
    d[rng.choice(n - 1, 3, replace=False)] = 300_000_000
    return np.concatenate([[0], np.cumsum(d)]).astype(np.float64) / 1e9


def wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def test_an_irregular_log_round_trips_through_csv_parquet_and_bag(tmp_path: Path) -> None:
    from diffdrive.logs.bag import read_bag, ros_representable, write_bag

    t = irregular_times(200, 1)
    rng = np.random.default_rng(2)
    U = np.column_stack([0.3 + 0.1 * np.sin(t), 0.4 * np.cos(0.7 * t)])
    tz = np.sort(rng.uniform(0.05, t[-1], 40))  # the pose sensor at times of its own
    z = np.column_stack([rng.normal(size=40), rng.normal(size=40), rng.uniform(-3, 3, 40)])
    log = ros_representable(from_arrays(t, U, {"pose": (tz, z)}))
    assert log.version == 2 and log.t.size == 240
    assert np.array_equal(ros_representable(log).t, log.t)  # a fixed point of the rounding

    def same(a: Log, b: Log) -> None:
        assert (a.version, a.mode, a.inputs_kind) == (b.version, b.mode, b.inputs_kind)
        assert np.array_equal(a.t, b.t) and np.array_equal(a.inputs, b.inputs)
        assert a.readings.keys() == b.readings.keys()
        for k in a.readings:
            assert np.array_equal(a.readings[k], b.readings[k], equal_nan=True), k

    same(log, read(write(log, tmp_path / "a.csv")))
    pytest.importorskip("pyarrow")
    same(log, read(write(log, tmp_path / "a.parquet")))
    pytest.importorskip("rosbags")
    same(log, read_bag(write_bag(log, tmp_path / "bag")))
    # the bag's stamps, not a grid: the pose readings sit at their own times
    assert np.isfinite(read_bag(tmp_path / "bag").readings["pose"][:, 0]).sum() == 40


@pytest.mark.parametrize("name", ["pset-trial-5", "paper-straight-ukf"])
def test_a_version_2_log_at_one_step_gives_the_version_1_estimate(name: str,
                                                                   tmp_path: Path) -> None:
    s = load_scenario(name, ["duration=2"])
    v1 = record_log(s, 3, ros=False)
    v2 = read(write_csv(dataclasses.replace(v1, version=2), tmp_path / "v2.csv"))
    assert v2.version == 2 and not np.all(np.diff(v2.t) == s.dt)  # times as decimals of k·dt
    a, b = estimate_log(v1, s), estimate_log(v2, s)
    for f in ("x", "P", "xs", "Ps"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    assert a.summary["log_likelihood"] == b.summary["log_likelihood"]


@pytest.mark.parametrize(("name", "dt", "rates"), [
    ("pset-trial-5", 2.0 ** -3, []),
    ("paper-straight-ukf", 2.0 ** -6, ["sensors.encoders.rate_hz=64", "sensors.pose.rate_hz=8"]),
])
def test_intervals_of_twice_the_step_replay_as_the_model_of_twice_the_step(
        name: str, dt: float, rates: list[str]) -> None:
    # every dt-dependent number rebuilt for the row's interval: a log at 2·dt through the model
    # of dt equals it through the model of 2·dt (Q_p per step of 2·dt: twice the variance).
    # Dyadic steps: the times k·dt and their intervals are exact (the UKF's α = 1e-3 would
    # amplify an interval's last bit ~1e7-fold)
    q = np.asarray(load_scenario(name).estimation.process_pose_std) + 1e-3
    coarse = load_scenario(name, [*rates, "duration=2", f"dt={dt}",
                                  f"estimation.process_pose_std={q.tolist()}"])
    fine = load_scenario(name, [*rates, f"dt={coarse.dt / 2}", "duration=2",
                                f"estimation.process_pose_std={(q / math.sqrt(2)).tolist()}"])
    log = record_log(coarse, 4, ros=False)
    a = estimate_log(log, coarse)
    b = estimate_log(dataclasses.replace(log, version=2), fine)
    for f in ("x", "P", "xs", "Ps"):
        np.testing.assert_allclose(getattr(b, f), getattr(a, f), rtol=1e-9, atol=1e-13,
                                   err_msg=f)
    assert b.summary["log_likelihood"] == pytest.approx(a.summary["log_likelihood"], rel=1e-9)


@pytest.mark.parametrize("flt", ["ekf", "ukf-additive", "ukf-augmented"])
def test_a_constant_velocity_follows_the_arc_within_euler_s_bound(flt: str) -> None:
    kind, _, noise = flt.partition("-")
    s = velocity_model([f"estimation.pose_filter={kind}", "robot.initial_pose_std=[0,0,0]",
                        "estimation.initial_variance_floor=1e-14",
                        "robot.velocity_noise.sigma_v=1e-7",
                        "robot.velocity_noise.sigma_omega=1e-7",
                        *([f"estimation.ukf_noise={noise}"] if noise else [])])
    t = irregular_times(600, 5)
    v, om = 0.2, 0.5
    log = from_arrays(t, np.tile([v, om], (t.size, 1)))
    x = run_filter(log, s).x[0]
    exact = np.column_stack([v / om * np.sin(om * t), v / om * (1.0 - np.cos(om * t))])
    err = np.hypot(*(x[:, :2] - exact).T)
    # Euler's heading is exact (ω constant); each interval's chord is off by at most
    # ½ v |ω| Δt² (|cos θ(s) − cos θ_k| ≤ |ω| (s − t_k)), and the errors add
    bound = np.concatenate([[0.0], np.cumsum(0.5 * v * om * np.diff(t) ** 2)])
    assert np.all(err <= bound * (1 + 1e-6) + 1e-12)
    assert err[-1] > 0.1 * bound[-1]  # Euler's, not the arc
    np.testing.assert_allclose(x[:, 2], [wrap(om * tk) for tk in t], atol=1e-9)


def numpy_ekf(log: Log, s: Scenario, x0: np.ndarray, P0: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, float]:
    """An EKF of its own: Euler on the held (v, ω) over each row's interval, F = ∂f/∂x and
    G = ∂f/∂(v, ω) at the prior, Q = G diag(var_v, var_ω) Gᵀ + Q_p Δt / dt (Thrun et al. 2005
    §5.4's α's added to the constant σ's), the pose sensor's updates (H = I, θ residual
    wrapped), and the innovation log-likelihood: with outliers (estimation.outlier_prob = ε)
    every reading's log[(1 − ε) N(y; 0, S) + ε N(y; 0, κ²S)] from scipy's densities, the gate
    deciding only what the update does; with estimation.soft_gate the update of a reading of
    inlier probability w = (1 − ε) N / ((1 − ε) N + ε N_out) is the two hypotheses' moments,
    x + w K y and w P⁺ + (1 − w) P + w(1 − w) K y (K y)ᵀ (rejected, for the recovery's count,
    where w < ½)."""
    vn = s.robot.velocity_noise
    e = s.estimation
    gate = math.inf if e.gate_prob is None else float(chi2.ppf(e.gate_prob, 3))
    eps, kappa = e.outlier_prob, e.outlier_scale
    streak = 0
    qp = np.asarray(s.estimation.process_pose_std) ** 2
    R = np.diag([s.sensors.pose.sigma_xy ** 2, s.sensors.pose.sigma_xy ** 2,
                 s.sensors.pose.sigma_theta ** 2])
    x, P = x0.copy(), P0.copy()
    xs, Ps, ll = [x.copy()], [P.copy()], 0.0
    for k in range(log.steps):
        dt = log.t[k + 1] - log.t[k]
        v, om = log.inputs[k]
        th = x[2]
        F = np.array([[1, 0, -dt * v * math.sin(th)], [0, 1, dt * v * math.cos(th)],
                      [0, 0, 1]])
        G = dt * np.array([[math.cos(th), 0], [math.sin(th), 0], [0, 1]])
        M = np.diag([vn.sigma_v ** 2 + vn.alpha1 * v ** 2 + vn.alpha2 * om ** 2,
                     vn.sigma_omega ** 2 + vn.alpha3 * v ** 2 + vn.alpha4 * om ** 2])
        if vn.form == "continuous":  # densities: the held value's variance over dt is q / dt
            M = M / dt
        x = x + dt * np.array([v * math.cos(th), v * math.sin(th), om])
        x[2] = wrap(x[2])
        P = F @ P @ F.T + G @ M @ G.T + np.diag(qp) * dt / s.dt
        z = log.readings["pose"][k + 1]
        if np.isfinite(z).all():
            y = z - x
            y[2] = wrap(y[2])
            S = P + R
            nis = float(y @ np.linalg.solve(S, y))
            l_in = float(multivariate_normal(cov=S).logpdf(y))
            w = 1.0
            if eps is not None:
                l_out = float(multivariate_normal(cov=kappa ** 2 * S).logpdf(y))
                ll += float(np.logaddexp(math.log1p(-eps) + l_in, math.log(eps) + l_out))
                w = float(np.exp(-np.logaddexp(0.0, math.log(eps) + l_out
                                                - math.log1p(-eps) - l_in)))
            elif nis <= gate:
                ll += l_in
            if e.soft_gate:
                K = P @ np.linalg.inv(S)
                A = np.eye(3) - K
                d = K @ y
                P = w * (A @ P @ A.T + K @ R @ K.T) + (1 - w) * P + w * (1 - w) * np.outer(d, d)
                x = x + w * d
                x[2] = wrap(x[2])
            if (nis > gate) if not e.soft_gate else (w < 0.5):  # rejected
                streak += 1  # a lock-out's recovery: P inflated after a run of rejections
                if e.recovery_after and streak >= e.recovery_after:
                    P = P * e.recovery_inflate
                    streak = 0
                xs.append(x.copy())
                Ps.append(P.copy())
                continue
            streak = 0
            if not e.soft_gate:
                K = P @ np.linalg.inv(S)
                x = x + K @ y
                x[2] = wrap(x[2])
                A = np.eye(3) - K
                P = A @ P @ A.T + K @ R @ K.T
        xs.append(x.copy())
        Ps.append(P.copy())
    return np.array(xs), np.array(Ps), ll


def curving_log(n: int, m: int, seed: int) -> Log:
    """n rows at irregular times, a curving (v, ω), and m pose readings at times of their own
    about the straight line x = 0.3 t (σ 0.05 m, 0.02 rad)."""
    t = irregular_times(n, seed)
    rng = np.random.default_rng(seed + 1)
    U = np.column_stack([0.3 + 0.1 * np.sin(t), 0.4 * np.cos(0.7 * t)])
    tz = np.sort(rng.uniform(0.0, t[-1], m))
    z = np.column_stack([0.3 * tz + rng.normal(0, 0.05, m), rng.normal(0, 0.05, m),
                         rng.normal(0, 0.02, m)])
    return from_arrays(t, U, {"pose": (tz, z)})


@pytest.mark.parametrize("form", ["discrete", "continuous"])
def test_the_replay_over_irregular_intervals_is_an_ekf_on_the_held_velocity(form: str) -> None:
    s = velocity_model(["estimation.pose_filter=ekf", "robot.velocity_noise.sigma_v=0.05",
                        f"robot.velocity_noise.form={form}",
                        "robot.velocity_noise.sigma_omega=0.1",
                        "robot.velocity_noise.alpha1=0.01", "robot.velocity_noise.alpha2=0.02",
                        "robot.velocity_noise.alpha3=0.03", "robot.velocity_noise.alpha4=0.04",
                        "estimation.process_pose_std=[0.001,0.002,0.003]",
                        "sensors.pose.sigma_xy=0.05", "sensors.pose.sigma_theta=0.02"])
    log = curving_log(400, 60, 7)
    assert not np.allclose(np.diff(log.t), np.diff(log.t)[0])  # irregular
    run = run_filter(log, s)
    assert run.plan is not None
    x, P, ll = numpy_ekf(log, s, run.plan.pose[0], run.plan.P0[0])
    np.testing.assert_allclose(run.x[0], x, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(run.P[0], P, rtol=1e-9, atol=1e-15)
    assert run.loglik[0] == pytest.approx(ll, rel=1e-9)


@pytest.mark.parametrize("form", ["discrete", "continuous"])
def test_continuous_noise_grows_with_the_time_driven_not_the_rows(form: str) -> None:
    """Straight along x (θ = 0, ω = 0), no readings: P_xx(T) − P_xx(0) is σ_v² T for white
    noise of density σ_v² whatever the rows' spacing, and σ_v² Σ Δt² (the textbook's held
    value) otherwise; P_θθ likewise with σ_ω. Closed forms, rows 10 ms and 50 ms apart."""
    s = velocity_model(["estimation.pose_filter=ekf", "sensors.pose.enabled=false",
                        "robot.initial_pose=[0,0,0]", f"robot.velocity_noise.form={form}",
                        "robot.velocity_noise.sigma_v=0.03",
                        "robot.velocity_noise.sigma_omega=0.02",
                        "estimation.process_pose_std=[0,0,0]"])
    for step in (0.01, 0.05):
        t = np.arange(0.0, 2.0 + step / 2, step)
        log = from_arrays(t, np.column_stack([np.full(t.size, 0.2), np.zeros(t.size)]))
        P = run_filter(log, s).P[0]
        grown = P[-1] - P[0]
        dts = np.diff(log.t)
        drive = 2.0 if form == "continuous" else float((dts ** 2).sum())
        assert grown[0, 0] == pytest.approx(0.03 ** 2 * drive, rel=1e-9)
        assert grown[2, 2] == pytest.approx(0.02 ** 2 * drive, rel=1e-9)


@pytest.mark.parametrize(("eps", "soft"), [(None, False), (0.02, False), (0.02, True)])
def test_a_gated_reading_adds_the_contaminated_normal_s_density(eps: float | None,
                                                                soft: bool) -> None:
    """Readings the 99 % gate rejects (a tenth of them moved by 1 m) add nothing to the
    likelihood without outliers; with estimation.outlier_prob = ε every reading adds its
    log[(1 − ε) N(y; 0, S) + ε N(y; 0, κ²S)], and with the soft gate instead of the hard one
    each update is weighted by the reading's inlier probability: against the numpy EKF's
    scipy densities."""
    extra = [] if eps is None else [f"estimation.outlier_prob={eps}",
                                    "estimation.outlier_scale=5"]
    gate = "estimation.soft_gate=true" if soft else "estimation.gate_prob=0.99"
    s = velocity_model(["estimation.pose_filter=ekf", gate, "sensors.pose.sigma_xy=0.05",
                        "sensors.pose.sigma_theta=0.02", *extra])
    log = curving_log(300, 80, 9)
    pose = log.readings["pose"]
    read = np.flatnonzero(np.isfinite(pose[:, 0]))
    pose[read[::10], 0] += 1.0
    run = run_filter(log, s)
    assert run.plan is not None and run.rejected is not None
    assert run.rejected[0] >= 8  # the moved readings at least
    x, P, ll = numpy_ekf(log, s, run.plan.pose[0], run.plan.P0[0])
    np.testing.assert_allclose(run.x[0], x, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(run.P[0], P, rtol=1e-9, atol=1e-15)
    assert run.loglik[0] == pytest.approx(ll, rel=1e-9)


@pytest.mark.parametrize(("after", "soft"), [(0, False), (5, False), (0, True), (5, True)])
def test_a_gate_lock_out_is_recovered_from_by_inflating_p(after: int, soft: bool) -> None:
    """The pose readings jump by 0.8 m half-way (the robot was moved) and stay there: the 99 %
    gate (or the soft gate, whose w is then about 0) then rejects every later reading for
    good, unless recovery_after rejections in a row inflate P (×4 each time) until one
    passes; against the numpy EKF with the same rule, and the estimate back on the readings
    at the end."""
    gate = (["estimation.soft_gate=true", "estimation.outlier_prob=0.02"] if soft
            else ["estimation.gate_prob=0.99"])
    s = velocity_model(["estimation.pose_filter=ekf", *gate,
                        f"estimation.recovery_after={after}", "estimation.recovery_inflate=4",
                        "robot.velocity_noise.sigma_v=0.01",
                        "robot.velocity_noise.sigma_omega=0.01",
                        "sensors.pose.sigma_xy=0.02", "sensors.pose.sigma_theta=0.01"])
    t = irregular_times(600, 11)
    rng = np.random.default_rng(12)
    U = np.column_stack([np.full(t.size, 0.3), np.zeros(t.size)])
    tz = np.sort(rng.uniform(0.0, t[-1], 200))
    z = np.column_stack([0.3 * tz + rng.normal(0, 0.02, 200), rng.normal(0, 0.02, 200),
                         rng.normal(0, 0.01, 200)])
    moved = tz > t[-1] / 2
    z[moved, 1] += 0.8
    log = from_arrays(t, U, {"pose": (tz, z)})
    run = run_filter(log, s)
    assert run.plan is not None and run.recoveries is not None and run.rejected is not None
    x, P, _ = numpy_ekf(log, s, run.plan.pose[0], run.plan.P0[0])
    np.testing.assert_allclose(run.x[0], x, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(run.P[0], P, rtol=1e-9, atol=1e-15)
    off = abs(run.x[0, -1, 1] - 0.8)
    if after:
        assert run.recoveries[0] >= 1 and off < 0.05
        assert run.rejected[0] < moved.sum() / 2  # not locked out
    else:
        assert run.recoveries[0] == 0 and off > 0.7  # locked out: still where it was
        assert run.rejected[0] >= moved.sum() - 2


def test_the_velocity_noise_is_fit_able() -> None:
    from diffdrive.logs.offline import NOISE_PARAMS, noise_values

    s = velocity_model(["estimation.pose_filter=ekf"])
    for k in ("sigma_v", "sigma_omega", "alpha1", "alpha2", "alpha3", "alpha4"):
        assert f"robot.velocity_noise.{k}" in NOISE_PARAMS
    t = irregular_times(100, 9)
    log = from_arrays(t, np.tile([0.2, 0.1], (t.size, 1)),
                      {"pose": (t[::10] + 1e-3, np.zeros((10, 3)))})
    vals = noise_values(s, {"robot.velocity_noise.alpha1": [0.1, 1.0]}, 2)
    assert vals == {"robot.velocity_noise.alpha1": [0.1, 1.0]}
    ll = run_filter(log, s, {"robot.velocity_noise.alpha1": [0.1, 1.0]}, 2, keep=False).loglik
    assert np.isfinite(ll).all() and ll[0] != ll[1]


def _v2_csv(path: Path, rows: list[str]) -> Path:
    path.write_text("\n".join(["# diffdrive-log 2 mode=kinematic inputs=velocity",
                               "t,v,omega,pose.x,pose.y,pose.theta", "s,m/s,rad/s,m,m,rad",
                               *rows]) + "\n")
    return path


def test_bad_version_2_logs_one_line_exit_2(tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    good = ["0.0,0.2,0.1,,,", "0.013,0.2,0.1,0.0,0.0,0.0", "0.02,0.2,0.1,,,", "0.05,,,,,"]
    cases = {
        "time": (_v2_csv(tmp_path / "t.csv", [*good[:2], "0.011,0.2,0.1,,,", good[3]]),
                 ["column 't', row 2", "0.011 after 0.013", "expected increasing time"]),
        "nan": (_v2_csv(tmp_path / "n.csv", [*good[:2], "0.02,nan,0.1,,,", good[3]]),
                ["column 'v', row 2", "NaN", "expected a finite number"]),
    }
    model = ["--model", "pset-trial-5", "--set", "robot.inputs=velocity"]
    for path, wants in cases.values():
        with pytest.raises(LogError):
            read(path)
        assert main(["estimate", str(path), *model, "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and str(path) in err, err
        assert all(w in err for w in wants), err
        assert not (tmp_path / "o").exists()
    ok = _v2_csv(tmp_path / "ok.csv", good)
    assert main(["estimate", str(ok), *model, "--no-figures", "--out",
                 str(tmp_path / "o")]) == 0
    # a velocity log needs a velocity model
    assert main(["estimate", str(ok), "--model", "pset-trial-5", "--out",
                 str(tmp_path / "o2")]) == 2
    assert "robot.inputs" in capsys.readouterr().err
