"""Monte Carlo, comparisons, the studies, the report in a real browser, and the demo."""

from __future__ import annotations

import json

import numpy as np
import pytest

from diffdrive.cli import main
from diffdrive.scenario import load_scenario
from diffdrive.sim.engine import simulate
from diffdrive.sim.noise import derive_seeds
from diffdrive.studies.montecarlo import run_montecarlo
from tests.report.browser import SKIP_REASON, check_report_in_browser, find_chromium


def test_montecarlo_200_equals_200_single_runs():
    """Run i of a batch equals a single run with derived seed i, to 1e-12.

    The default engine is the compiled kernel: every member's arithmetic is the same scalar
    code whatever the batch, so the numbers are bit-identical.
    """
    sets = ["duration=1", "robot.initial_pose_std=[0.3, 0.3, 0.2]"]
    scn = load_scenario("paper-straight-ukf", sets)
    mc = run_montecarlo(scn, 200, seed=7, keep=5)
    seeds = derive_seeds(7, 200)
    assert mc.result.seeds == seeds
    for i in range(200):
        one = simulate(load_scenario("paper-straight-ukf", [*sets, f"seed={seeds[i]}"]))
        for k, v in one.metrics.items():
            np.testing.assert_allclose(mc.result.metrics[k][i], v[0], rtol=0, atol=1e-12,
                                       err_msg=f"run {i}: {k}")
        assert mc.result.status[i] == one.status[0]


def test_batch_of_every_size_and_thread_count_equals_single_runs_bit_for_bit():
    """A member's arithmetic is the same whatever the batch (N = 1, 20 or 70, the last split
    over threads) and whatever the thread count: bit-identical metrics and trajectories."""
    import numba

    sets = ["duration=1", "robot.initial_pose_std=[0.3, 0.3, 0.2]", "estimation.gate_prob=0.99",
            "sensors.pose.faults.dropout_prob=0.2"]
    scn = load_scenario("paper-straight-ukf", sets)
    seeds = derive_seeds(7, 70)
    big = simulate(scn, seeds=seeds, keep=[0, 33, 69])
    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        serial = simulate(scn, seeds=seeds, keep=[0, 33, 69])
    finally:
        numba.set_num_threads(threads)
    small = simulate(scn, seeds=seeds[:20], keep=0)
    for j, i in enumerate((0, 33, 69)):
        one = simulate(scn, seeds=[seeds[i]])
        for k, v in one.metrics.items():
            assert np.array_equal(big.metrics[k][i], v[0], equal_nan=True), (i, k)
            assert np.array_equal(serial.metrics[k][i], v[0], equal_nan=True), (i, k)
            if i < 20:
                assert np.array_equal(small.metrics[k][i], v[0], equal_nan=True), (i, k)
        for k, v in one.trajectories.items():
            assert np.array_equal(big.trajectories[k][:, j], v[:, 0], equal_nan=True), (i, k)


def test_derived_seeds_prefix_is_stable_and_distinct():
    a, b = derive_seeds(3, 10), derive_seeds(3, 1000)
    assert a == b[:10] and len(set(b)) == 1000
    assert derive_seeds(4, 10) != a


def test_montecarlo_cli_outputs(tmp_path, capsys):
    out = tmp_path / "mc"
    assert main(["montecarlo", "paper-straight-ukf", "--runs", "30", "--set", "duration=2",
                 "--out", str(out), "--quiet", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    s = json.loads((out / "summary.json").read_text())
    assert doc["summary"]["runs"] == s["runs"] == 30 and s["failed"] == 0
    for m in ("final_position_error_m", "rmse_position_error_m", "max_abs_v_cmd",
              "max_abs_omega_cmd", "max_abs_torque", "lyapunov_max_increase"):
        assert set(s["metrics"][m]) == {"mean", "std", "p5", "p50", "p95", "max"}
        d = s["metrics"][m]
        assert d["p5"] <= d["p50"] <= d["p95"] <= d["max"]
    assert s["status_counts"] == {"ok": 30}
    lo, hi = s["consistency"]["nees"]["band_95"]
    assert lo < 3 < hi
    rows = (out / "runs.csv").read_text().splitlines()
    assert len(rows) == 31 and rows[0].startswith("run,seed,status")
    assert {p.name for p in (out / "figures").iterdir()} >= {"spaghetti.png",
                                                             "error_envelope.png",
                                                             "consistency.png"}


def test_compare_variants_share_common_random_numbers():
    """Two different variants see the same disturbances, run for run, and their outputs differ.

    Visible at t = 0 (the drawn initial poses and initial estimates), in the dropouts (the fault
    stream), and in the paired differences: variant a minus variant b on the same seeds varies
    far less than a minus b on other seeds, because the noise cancels.
    """
    from diffdrive.studies.compare import build_variants, run_compare

    sets = ["duration=2", "robot.initial_pose_std=[0.2, 0.2, 0.1]",
            "estimation.initial_error_std=[0.05, 0.05, 0.02]", "robot.torque_noise_std=0.5",
            "sensors.pose.faults.dropout_prob=0.3"]
    vs = build_variants("paper-straight-ukf", ["controller.C3=2,3"], sets)
    runs = 8
    (_, a), (_, b) = run_compare(vs, runs, 0)
    ((_, other),) = run_compare(vs[1:], runs, 1)  # variant b on other seeds
    assert a.result.seeds == b.result.seeds != other.result.seeds
    start = ("x", "y", "theta", "x_hat", "y_hat", "theta_hat")
    t0_a = np.array([[a.result.member_trajectory(i)[k][0] for k in start] for i in range(runs)])
    t0_b = np.array([[b.result.member_trajectory(i)[k][0] for k in start] for i in range(runs)])
    t0_o = np.array([[other.result.member_trajectory(i)[k][0] for k in start]
                     for i in range(runs)])
    np.testing.assert_array_equal(t0_a, t0_b)
    assert (t0_a.std(axis=0) > 0.01).all()  # they were drawn: the runs differ
    assert not np.allclose(t0_a, t0_o)
    ma, mb, mo = a.result.metrics, b.result.metrics, other.result.metrics
    np.testing.assert_array_equal(ma["dropouts"], mb["dropouts"])
    assert len(set(ma["dropouts"].tolist())) > 1 and not np.array_equal(ma["dropouts"],
                                                                        mo["dropouts"])
    # the variants really differ
    for i in range(runs):
        w_a = a.result.member_trajectory(i)["omega_cmd"]
        w_b = b.result.member_trajectory(i)["omega_cmd"]
        assert np.abs(w_a - w_b).max() > 1e-3
    assert not np.array_equal(ma["rmse_position_error_m"], mb["rmse_position_error_m"])
    # paired differences: the shared noise cancels
    for m in ("rmse_position_error_m", "max_abs_torque", "rmse_estimation_position_m"):
        paired, unpaired = np.std(ma[m] - mb[m]), np.std(ma[m] - mo[m])
        assert paired < 0.2 * unpaired, (m, paired, unpaired)


def test_compare_cli_table(tmp_path, capsys):
    out = tmp_path / "cmp"
    assert main(["compare", "paper-straight", "--vary",
                 "controller.kinematic=backstepping,bioinspired", "--runs", "3",
                 "--set", "duration=3", "--out", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    # the variants by what ran, and the paired differences first
    assert "paired against backstepping" in text
    assert text.index("paired against") < text.index("runs  failed")
    lines = text.splitlines()
    assert any(ln.startswith("backstepping ") for ln in lines)
    assert any(ln.startswith("bioinspired ") for ln in lines)
    md = (out / "table.md").read_text()
    assert md.count("\n") == 4 and "| variant |" in md
    assert (out / "table.csv").exists() and (out / "report.html").exists()
    assert main(["compare", "paper-straight", "--vary", "controller.kinematic=pid,bioinspired",
                 "--out", str(tmp_path / "bad")]) == 2
    assert not (tmp_path / "bad").exists()


def test_speed_jump_study_claims():
    from diffdrive.studies.speed_jump import run_speed_jump

    sj = run_speed_jump(duration=4.0)
    c = sj.scenario.controller
    bound = c.B + sj.scenario.reference.speed
    bio = sj.results["bioinspired"].metrics["max_abs_v_cmd"]
    conv = sj.results["backstepping"].metrics["max_abs_v_cmd"]
    assert sj.errors.min() == pytest.approx(0.1) and sj.errors.max() == pytest.approx(20.0)
    assert np.all(bio <= bound)
    # roughly linear growth: slope ≈ C1, and a straight line explains it
    slope, icpt = np.polyfit(sj.errors, conv, 1)
    assert slope == pytest.approx(c.C1, rel=0.1)
    resid = conv - (slope * sj.errors + icpt)
    assert 1 - resid.var() / conv.var() > 0.99


def _browser_or_skip():
    if find_chromium() is None:
        pytest.skip(SKIP_REASON)


def _assert_page_ok(html):
    r = check_report_in_browser(html)
    assert r["console_errors"] == [] and r["external_requests"] == []
    assert r["images_total"] > 0
    assert r["images_loaded"] == r["images_visible"] == r["images_total"]
    assert r["screenshot_nonblank"]


def test_report_from_run_in_browser(tmp_path):
    _browser_or_skip()
    out = tmp_path / "run"
    assert main(["run", "paper-straight-ukf", "--set", "duration=2", "--out", str(out),
                 "--quiet", "--animate"]) == 0
    _assert_page_ok(out / "report.html")


def test_report_from_compare_in_browser(tmp_path):
    _browser_or_skip()
    out = tmp_path / "cmp"
    assert main(["compare", "paper-straight-ukf", "--vary", "estimation.pose_filter=ukf,ekf",
                 "--runs", "4", "--set", "duration=2", "--out", str(out), "--quiet"]) == 0
    _assert_page_ok(out / "report.html")


@pytest.mark.slow
def test_demo_from_the_console_script(demo_folder):
    out, p = demo_folder
    assert p.returncode == 0, p.stderr[-2000:]
    assert f"report: {(out / 'report.html').resolve()}" in p.stdout
    for sub in ("paper", "pset-trials", "speed-jump", "run-paper-straight-ukf"):
        assert (out / sub).is_dir()
    # it says what the robot and the task are, first, and never "the seeds' experiments"
    import html

    from diffdrive.cli import DEMO_INTRO, DEMO_TITLE

    assert p.stdout.startswith(DEMO_INTRO + "\n")
    page = html.unescape((out / "report.html").read_text(encoding="utf-8"))
    assert f"<title>{DEMO_TITLE}</title>" in page
    assert page.index(f'<p class="intro">{DEMO_INTRO}</p>') < page.index('id="findings"')
    assert "seeds' experiment" not in page and "Seed 1's experiment" not in page
    if find_chromium() is not None:
        _assert_page_ok(out / "report.html")
