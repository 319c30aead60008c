"""Bad input, faults, numerical safety, determinism, long runs (issue: hardening)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from diffdrive.cli import main
from diffdrive.scenario import load_scenario
from diffdrive.sim.engine import simulate
from diffdrive.sim.noise import derive_seeds

BASE = """
duration = 2.0
dt = 0.01
[robot]
preset = "xu2020"
initial_pose = [0.0, 3.0, 0.0]
[reference]
kind = "line"
start = [0.0, 4.0]
speed = 1.0
"""

# (name, TOML text, a word the one-line message must contain)
MALFORMED = [
    ("dt-negative", BASE.replace("dt = 0.01", "dt = -0.01"), "dt"),
    ("dt-zero", BASE.replace("dt = 0.01", "dt = 0.0"), "dt"),
    ("dt-nan", BASE.replace("dt = 0.01", "dt = nan"), "dt"),
    ("duration-zero", BASE.replace("duration = 2.0", "duration = 0.0"), "duration"),
    ("duration-inf", BASE.replace("duration = 2.0", "duration = inf"), "duration"),
    ("duration-below-dt", BASE.replace("duration = 2.0", "duration = 0.001"), "duration"),
    ("duration-not-whole", BASE.replace("duration = 2.0", "duration = 2.005"), "duration"),
    ("seed-negative", "seed = -1\n" + BASE, "seed"),
    ("seed-float", "seed = 1.5\n" + BASE, "seed"),
    ("unknown-top", "durration = 3.0\n" + BASE, "did you mean 'duration'"),
    ("mass-negative", BASE.replace('preset = "xu2020"', 'preset = "xu2020"\nm = -1.0'),
     "robot.m"),
    ("inertia-zero", BASE.replace('preset = "xu2020"', 'preset = "xu2020"\nI = 0.0'), "robot.I"),
    ("radius-zero", BASE.replace('preset = "xu2020"', 'preset = "xu2020"\nr = 0.0'), "robot.r"),
    ("half-track-neg", BASE.replace('preset = "xu2020"', 'preset = "xu2020"\nl = -1.0'),
     "robot.l"),
    ("preset-unknown", BASE.replace('"xu2020"', '"roomba"'), "robot.preset"),
    ("mode-unknown", BASE.replace('preset = "xu2020"', 'preset = "xu2020"\nmode = "flying"'),
     "robot.mode"),
    ("pose-short", BASE.replace("[0.0, 3.0, 0.0]", "[0.0, 3.0]"), "robot.initial_pose"),
    ("pose-type", BASE.replace("[0.0, 3.0, 0.0]", '"origin"'), "robot.initial_pose"),
    ("torque-noise-neg", BASE.replace('preset = "xu2020"',
                                      'preset = "xu2020"\ntorque_noise_std = -1.0'),
     "robot.torque_noise_std"),
    ("mass-key-typo", BASE.replace('preset = "xu2020"', 'preset = "xu2020"\nmass = 3.0'),
     "did you mean 'robot.m'"),
    ("ref-kind", BASE.replace('kind = "line"', 'kind = "spiral"'), "reference"),
    ("ref-speed-zero", BASE.replace("speed = 1.0", "speed = 0.0"), "reference.speed"),
    ("ref-speed-negative", BASE.replace("speed = 1.0", "speed = -1.0"), "reference.speed"),
    ("circle-radius-zero", BASE.replace('kind = "line"\nstart = [0.0, 4.0]',
                                        'kind = "circle"\nradius = 0.0'), "reference.radius"),
    ("waypoints-one", BASE.replace('kind = "line"\nstart = [0.0, 4.0]',
                                   'kind = "waypoints"\npoints = [[0.0, 0.0]]'),
     "reference.points"),
    ("waypoints-repeat", BASE.replace('kind = "line"\nstart = [0.0, 4.0]',
                                      'kind = "waypoints"\npoints = [[0, 0], [0, 0], [1, 1]]'),
     "waypoints must differ"),
    ("law-unknown", BASE + '[controller]\nkinematic = "pid"\n', "controller.kinematic"),
    ("law-key-typo", BASE + '[controller]\nkinematik = "bioinspired"\n',
     "did you mean 'controller.kinematic'"),
    ("C2-zero", BASE + "[controller]\nC2 = 0.0\n", "C2"),
    ("A-negative", BASE + "[controller]\nA = -1.0\n", "controller.A"),
    ("C4-string", BASE + '[controller]\nC4 = "five"\n', "controller.C4"),
    ("kinematic-with-torque", BASE.replace('preset = "xu2020"',
                                           'preset = "xu2020"\nmode = "kinematic"'),
     "controller.dynamic"),
    ("pose-rate-odd", BASE + "[sensors.pose]\nrate_hz = 3.0\n", "sensors.pose.rate_hz"),
    ("pose-sigma-neg", BASE + "[sensors.pose]\nsigma_xy = -0.1\n", "sensors.pose.sigma_xy"),
    ("encoder-rate-zero", BASE + "[sensors.encoders]\nrate_hz = 0.0\n",
     "sensors.encoders.rate_hz"),
    ("gate-prob", BASE + "[estimation]\ngate_prob = 1.5\n", "estimation.gate_prob"),
    ("P0-floor-zero", BASE + "[estimation]\ninitial_variance_floor = 0.0\n",
     "estimation.initial_variance_floor"),
    ("dropout-prob", BASE + "[sensors.pose.faults]\ndropout_prob = 2.0\n",
     "sensors.pose.faults.dropout_prob"),
    ("stuck-window", BASE + '[[robot.faults.stuck]]\nwheel = "left"\nt_start = 2.0\n'
     "t_end = 1.0\n", "t_end"),
    ("arena-polygon", BASE + '[arena]\nkind = "polygon"\n', "vertices"),
    ("toml-syntax", BASE + "[controller\nC2 = 1\n", "not valid TOML"),
    ("table-as-value", "duration = 1.0\nrobot = 3\n", "robot"),
]


@pytest.mark.parametrize(("name", "text", "word"), MALFORMED, ids=[m[0] for m in MALFORMED])
def test_malformed_scenario_is_one_line_and_exit_2(tmp_path, capsys, name, text, word):
    f = tmp_path / f"{name}.toml"
    f.write_text(text)
    out = tmp_path / "out"
    assert main(["run", str(f), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert word in err, err
    assert str(f) in err and "Traceback" not in err
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]


def test_each_malformed_case_changes_a_valid_scenario():
    """A ``BASE.replace`` that matches nothing leaves BASE, which loads: such a case would test
    nothing. BASE itself is valid, and every case is its own text."""
    import tomllib

    from diffdrive.scenario import validate

    validate(tomllib.loads(BASE), "BASE")
    names, texts = [m[0] for m in MALFORMED], [m[1] for m in MALFORMED]
    assert BASE not in texts
    assert len(set(names)) == len(names) and len(set(texts)) == len(texts)


def test_theory_warnings_do_not_stop_the_run(tmp_path, capsys):
    assert main(["run", "paper-straight", "--set", "controller.B=4", "--set", "duration=1",
                 "--out", str(tmp_path / "o"), "--quiet", "--no-figures"]) == 0
    err = capsys.readouterr().err
    assert "warning" in err and "B = D" in err


def _fault_sets(gate: bool) -> list[str]:
    sets = ["sensors.pose.faults.dropout_prob=0.1", "sensors.pose.faults.outlier_prob=0.01",
            "sensors.pose.faults.outlier_size=1.0"]
    return [*sets, "estimation.gate_prob=0.999"] if gate else sets


def test_dropouts_and_outliers_with_and_without_gating():
    seeds = derive_seeds(11, 20)
    gated = simulate(load_scenario("paper-straight-ukf", _fault_sets(True)), seeds=seeds, keep=0)
    plain = simulate(load_scenario("paper-straight-ukf", _fault_sets(False)), seeds=seeds,
                     keep=0)
    assert (gated.status == "ok").all()
    assert gated.metrics["final_position_error_m"].max() < 0.10
    # the same faults hit both (their own random stream): about 10 % and 1 % of 100 fixes
    np.testing.assert_array_equal(gated.metrics["dropouts"], plain.metrics["dropouts"])
    assert 5 < gated.metrics["dropouts"].mean() < 15
    assert gated.metrics["outliers_injected"].sum() > 5
    assert gated.metrics["gate_rejections"].sum() >= gated.metrics["outliers_injected"].sum()
    assert plain.metrics["gate_rejections"].sum() == 0
    # without the gate, 1 m spikes pull the estimate away in the runs they hit
    hit = gated.metrics["outliers_injected"] > 0
    assert hit.sum() >= 5
    assert (plain.metrics["max_estimation_position_error_m"][hit].mean()
            > 1.5 * gated.metrics["max_estimation_position_error_m"][hit].mean())
    assert (plain.metrics["rmse_estimation_position_m"].mean()
            > gated.metrics["rmse_estimation_position_m"].mean())


def test_faults_leave_the_ordinary_noise_unchanged():
    # the fault stream is separate: faults that are switched on (so the fault stream is drawn
    # every step) but harmless leave the run bit-identical. A zero-size outlier on every pose
    # fix, and bursts on the heading sensor, which is off in this preset.
    base = ["duration=1"]
    harmless = ["sensors.pose.faults.outlier_prob=1.0", "sensors.pose.faults.outlier_size=0.0",
                "sensors.heading.enabled=false", "sensors.heading.faults.burst_prob=0.5"]
    a = simulate(load_scenario("paper-straight-ukf", base))
    b = simulate(load_scenario("paper-straight-ukf", [*base, *harmless]))
    assert a.metrics["outliers_injected"][0] == 0
    assert b.metrics["outliers_injected"][0] == 10  # every one of the 10 pose fixes
    for k, v in a.trajectories.items():
        np.testing.assert_array_equal(v, b.trajectories[k], err_msg=k)
    # and the comparison can fail: a 0.1 m outlier on every fix moves the estimate
    c = simulate(load_scenario("paper-straight-ukf", [*base, *harmless[:1],
                                                      "sensors.pose.faults.outlier_size=0.1"]))
    assert not np.array_equal(a.trajectories["x_hat"], c.trajectories["x_hat"])
    np.testing.assert_array_equal(a.trajectories["x_ref"], c.trajectories["x_ref"])


def test_dropout_bursts_have_the_configured_length():
    s = load_scenario("paper-straight-ukf", ["sensors.pose.rate_hz=100",
                                             "sensors.pose.faults.burst_prob=0.01",
                                             "sensors.pose.faults.burst_mean_steps=20"])
    r = simulate(s, seeds=derive_seeds(2, 50), keep=0)
    # stationary share in bursts: p / (p + 1/L) = 0.01 / 0.06 ≈ 17 % of 1000 fixes
    share = r.metrics["dropouts"].mean() / 1000
    assert 0.10 < share < 0.25


def test_stuck_wheel_and_slip_episode():
    tr = simulate(load_scenario("paper-straight", [
        'robot.faults.stuck=[{wheel="left", t_start=2.0, t_end=3.0}]'])).member_trajectory(0)
    left = tr["v"] - 1.0 * tr["omega"]  # (v − l ω) / r with l = r = 1
    inside = (tr["t"] > 2.0 + 1e-9) & (tr["t"] < 3.0 - 1e-9)
    assert np.abs(left[inside]).max() < 1e-12 and np.abs(left[~inside]).max() > 0.1
    clean = simulate(load_scenario("paper-straight", ["duration=6"])).member_trajectory(0)
    slip = simulate(load_scenario("paper-straight", [
        "duration=6", 'robot.faults.slip=[{t_start=2.0, t_end=4.0, fraction=0.5}]'])
    ).member_trajectory(0)
    k = np.searchsorted(clean["t"], 3.0)
    assert slip["x"][k] < clean["x"][k] - 0.2  # half the ground speed for a second


def test_one_diverged_member_does_not_stop_the_others():
    s = load_scenario("paper-straight", ["duration=1"])
    poses = np.array([[0.0, 3.0, 0.0], [2e6, 3.0, 0.0], [0.5, 3.5, 0.1]])
    r = simulate(s, seeds=[0, 1, 2], initial_poses=poses, keep=3)
    assert list(r.status) == ["ok", "diverged", "ok"]
    assert "at step 1" in r.reasons[1]
    for v in r.trajectories.values():
        assert np.isfinite(v).all()
    for i in range(3):
        m = r.member_metrics(i)
        assert all(x is None or np.isfinite(x) for x in m.values() if not isinstance(x, str))


def test_no_nan_reaches_the_files_of_a_diverged_run(tmp_path):
    out = tmp_path / "d"
    assert main(["run", "paper-straight", "--set", "robot.initial_pose=[3e6, 0, 0]",
                 "--set", "duration=1", "--out", str(out), "--quiet", "--no-figures"]) == 0
    text = (out / "metrics.json").read_text()
    assert '"diverged"' in text and "NaN" not in text and "Infinity" not in text
    assert "nan" not in (out / "trajectory.csv").read_text().lower()


def test_determinism_bit_identical_files(tmp_path):
    files = []
    for i in range(2):
        out = tmp_path / f"r{i}"
        assert main(["run", "paper-straight-ukf", "--set", "duration=3", "--out", str(out),
                     "--quiet", "--no-figures"]) == 0
        files.append({n: (out / n).read_bytes() for n in ("metrics.json", "trajectory.csv")})
    assert files[0] == files[1]


def test_ukf_fuzz_no_exception_no_nan():
    """10⁵ filter steps (100 members × 1000) with random valid inputs, near-singular included."""
    from diffdrive.estimation import (
        CovarianceError,
        MerweScaledSigmaPoints,
        angle_residual,
        circular_mean,
        ukf_predict,
        ukf_update,
    )

    rng = np.random.default_rng(0)
    n_mem, steps = 100, 1000
    pts = MerweScaledSigmaPoints(3, 1e-3, 2.0, 0.0)
    res, mean = angle_residual(2), circular_mean(2)
    x = rng.normal(size=(n_mem, 3))
    A = rng.normal(size=(n_mem, 3, 3))
    # scales from 1e-12 up to a heading spread of about a radian: beyond that a wrapped angle
    # has no Gaussian meaning at all
    P = A @ np.swapaxes(A, 1, 2) * 10.0 ** rng.uniform(-12, -1, (n_mem, 1, 1))

    def fx(s, dt, u):
        return np.stack([s[..., 0] + dt * u[:, None, 0] * np.cos(s[..., 2]),
                         s[..., 1] + dt * u[:, None, 0] * np.sin(s[..., 2]),
                         s[..., 2] + dt * u[:, None, 1]], axis=-1)

    for k in range(steps):
        u = rng.normal(size=(n_mem, 2)) * 3
        scale = 10.0 ** rng.uniform(-14, -1, (n_mem, 1, 1))
        B = rng.normal(size=(n_mem, 3, 3))
        Q = B @ np.swapaxes(B, 1, 2) * scale  # near-singular for many members
        R = np.eye(3) * 10.0 ** rng.uniform(-14, 0, (n_mem, 1, 1))
        try:
            p = ukf_predict(x, P, fx, pts, 0.1, Q, fx_args={"u": u}, x_mean_fn=mean,
                            residual_x=res, step=k)
            z = p.x + rng.normal(size=(n_mem, 3)) * 0.1
            up = ukf_update(p.x, p.P, z, lambda s: s, pts, R, z_mean_fn=mean, residual_x=res,
                            residual_z=res, step=k)
        except CovarianceError as exc:  # typed, names the step: allowed, never NaN
            assert exc.step == k
            continue
        x, P = up.x, up.P
        assert np.isfinite(x).all() and np.isfinite(P).all()
        # symmetric positive definite after every step: exactly symmetric, and LAPACK's
        # Cholesky (the test of definiteness that holds in floating point) succeeds
        np.testing.assert_array_equal(P, np.swapaxes(P, 1, 2))
        np.linalg.cholesky(P)


def test_ctrl_c_leaves_previous_results(tmp_path):
    out = tmp_path / "r"
    assert main(["run", "paper-straight", "--set", "duration=1", "--out", str(out), "--quiet",
                 "--no-figures"]) == 0
    before = (out / "metrics.json").read_bytes()
    # a run long enough (minutes) that the interrupt lands while it runs on any machine: a
    # 600 s one finished within the second this test waited on a warm cache
    p = subprocess.Popen([sys.executable, "-m", "diffdrive.cli", "run", "paper-straight",
                          "--set", "duration=20000", "--out", str(out), "--overwrite",
                          "--quiet", "--no-figures"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, cwd=tmp_path)
    deadline = time.time() + 60
    while time.time() < deadline and not list(tmp_path.glob(".r.tmp-*")):
        time.sleep(0.1)
    time.sleep(0.3)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    assert b"interrupted" in err and b"Traceback" not in err
    assert (out / "metrics.json").read_bytes() == before
    assert not list(tmp_path.glob(".r.*"))


@pytest.mark.slow
def test_long_run_streams_with_flat_memory(tmp_path):
    """A run 20 % past the length from which the CLI streams (above STREAM_ROWS rows the
    trajectory goes to disk as it runs, and a copy decimated to about FIGURE_ROWS rows stays
    for the figures): 1200 s at 100 Hz, 120 001 rows, every one in the CSV, while the
    process's peak memory grows by less than the trajectory's own float64 arrays would take
    (rows × columns × 8 B, 19 MB). The warm-up before the measurement is a run of FIGURE_ROWS
    rows, same noise, with its figures, so that the peak already holds what drawing such a
    trace takes (matplotlib's rasteriser: some 25 MB for a noisy 20 000-point trace, which a
    1 s warm-up left to the measured run); what remains is what the length costs. Measured:
    +6 to 7 MB streamed at 1200 s (+14 MB at 3600 s, the hour this test ran before); a 900 s
    run, held in memory, +76 MB."""
    from diffdrive.cli import FIGURE_ROWS, STREAM_ROWS

    warm, long = FIGURE_ROWS // 100, int(1.2 * STREAM_ROWS) // 100  # seconds at dt = 0.01
    script = tmp_path / "long.py"
    script.write_text(
        "import resource, sys\n"
        "from diffdrive.cli import main\n"
        f"main(['run', 'paper-straight', '--set', 'duration={warm}', '--set',"
        " 'robot.torque_noise_std=0.2', '--out', sys.argv[1] + '0', '--quiet'])\n"
        "r0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        f"code = main(['run', 'paper-straight', '--set', 'duration={long}', '--set',"
        " 'robot.torque_noise_std=0.2', '--out', sys.argv[1], '--quiet'])\n"
        "r1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        "print(code, (r1 - r0) / 1024)\n")
    out = tmp_path / "long"
    p = subprocess.run([sys.executable, str(script), str(out)], capture_output=True, text=True,
                       timeout=600, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert p.returncode == 0, p.stderr[-2000:]
    code, growth_mb = p.stdout.split()[-2:]
    assert code == "0"
    rows = long * 100 + 1
    assert rows > STREAM_ROWS  # the run streamed
    with (out / "trajectory.csv").open() as fh:
        columns = len(next(fh).split(","))
        n = 1 + sum(1 for _ in fh)
    assert n == rows + 1  # header and t = 0 … 1200 s
    assert float(growth_mb) < rows * columns * 8 / 2**20, (growth_mb, columns)
    assert Path(out / "figures" / "path.png").exists()


def test_a_diverging_member_stops_alone():
    """Member 1 starts 3e6 m away, beyond the divergence bound: it stops as diverged at step 1,
    and members 0 and 2 equal their own single runs bit for bit (estimation on)."""
    s = load_scenario("paper-straight-ukf", ["duration=1"])
    seeds = [1, 2, 3]
    poses = np.array([s.robot.initial_pose, (3e6, 0.0, 0.0), s.robot.initial_pose])
    r = simulate(s, seeds=seeds, initial_poses=poses, keep=3)
    assert list(r.status) == ["ok", "diverged", "ok"]
    assert "step 1" in r.reasons[1]
    for i in (0, 2):
        alone = simulate(s, seeds=[seeds[i]], keep=1)
        for k in ("x", "x_hat", "P_xx"):
            np.testing.assert_array_equal(r.trajectories[k][:, i], alone.trajectories[k][:, 0])
