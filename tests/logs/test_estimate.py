"""estimate: the smoother helps, CSV → estimate equals the in-memory log's, outputs."""

import json
from pathlib import Path

import numpy as np
import pytest

from diffdrive.cli import main
from diffdrive.logs import read_csv, write_csv
from diffdrive.logs.estimate import estimate_log
from diffdrive.logs.record import record_log
from diffdrive.scenario import load_scenario


@pytest.mark.parametrize("name,seeds", [("pset-trial-5", (5, 6, 7, 8, 9)),
                                        ("paper-straight-ukf", (0,))])
def test_smoother_rmse_at_most_0_7_of_the_filter(name: str, seeds: tuple[int, ...]) -> None:
    """Position RMSE pooled over the logs (per log the pset's ratio ranges 0.36 … 0.77)."""
    s = load_scenario(name)
    sq_f, sq_s = [], []
    for seed in seeds:
        e = estimate_log(record_log(s, seed), s).summary
        sq_f.append(e["rmse_position_filter_m"] ** 2)
        sq_s.append(e["rmse_position_smoother_m"] ** 2)
    assert np.sqrt(np.mean(sq_s)) <= 0.7 * np.sqrt(np.mean(sq_f)), (sq_s, sq_f)


def test_extended_rts_after_the_ekf_helps_on_pset_logs() -> None:
    """pose_filter = "ekf": the extended RTS smoother's pooled position RMSE ≤ 0.7 × the EKF's,
    and consistent: the smoothed NEES averages near its 3 dof (2.65 measured)."""
    s = load_scenario("pset-trial-5", ['estimation.pose_filter="ekf"'])
    ests = [estimate_log(record_log(s, seed), s) for seed in (5, 6, 7, 8, 9)]
    f = np.sqrt(np.mean([e.summary["rmse_position_filter_m"] ** 2 for e in ests]))
    sm = np.sqrt(np.mean([e.summary["rmse_position_smoother_m"] ** 2 for e in ests]))
    assert sm <= 0.7 * f, (sm, f)
    nees_s = float(np.mean([np.nanmean(e.nees_s) for e in ests]))
    assert 1.5 < nees_s < 4.5, nees_s


def test_filter_is_consistent_on_pset_logs() -> None:
    """Over 5 logs the filter's NEES lies in its 95 % band (the known truth of the logs)."""
    s = load_scenario("pset-trial-5")
    nees = [estimate_log(record_log(s, 10 + i), s).nees[1:] for i in range(5)]
    m = float(np.mean(nees))
    assert 2.4 < m < 3.8, m


def test_csv_estimate_identical_and_outputs(tmp_path: Path) -> None:
    s = load_scenario("pset-trial-5", ["duration=3.0"])
    log = record_log(s)
    path = write_csv(log, tmp_path / "l.csv")
    a, b = estimate_log(log, s), estimate_log(read_csv(path), s)
    np.testing.assert_array_equal(a.xs, b.xs)
    np.testing.assert_array_equal(a.P, b.P)
    assert main(["estimate", str(path), "--model", "pset-trial-5", "--set", "duration=3.0",
                 "--out", str(tmp_path / "e"), "--quiet"]) == 0
    out = tmp_path / "e"
    for f in ("estimates.csv", "summary.json", "path.png", "innovations.png", "report.html"):
        assert (out / f).is_file(), f
    summ = json.loads((out / "summary.json").read_text())
    assert set(summ["nis"]) == {"heading", "ranges"}
    assert summ["max_position_error_filter_m"] >= summ["rmse_position_filter_m"] > 0.0


def test_innovations_are_stored_per_step() -> None:
    """The innovation of row k is the reading minus the prediction at row k."""
    s = load_scenario("paper-straight-ukf", ["duration=1.0"])
    log = record_log(s)
    run = estimate_log(log, s).run
    pose_rows = np.flatnonzero(np.isfinite(log.readings["pose"][:, 0]))
    np.testing.assert_array_equal(np.flatnonzero(np.isfinite(run.y["pose"][0, :, 0])),
                                  pose_rows)
    assert np.all(np.isfinite(run.sd["pose"][0, pose_rows]))
    # a consistent filter's innovations: most within ±2√S
    enc = run.y["encoders"][0, 1:]
    assert np.mean(np.abs(enc) <= 2 * run.sd["encoders"][0, 1:]) > 0.85


def test_offline_filter_agrees_with_the_loops_filter_on_pset() -> None:
    """The loop's augmented UKF (simulate's metric) and the offline additive UKF over the
    recorded log of the same run: the position RMSE within 0.5 % (measured 2e-4)."""
    from diffdrive.sim.engine import simulate

    s = load_scenario("pset-trial-5")
    for seed in (5, 6):
        m = simulate(s, [seed]).member_metrics(0)
        e = estimate_log(record_log(s, seed), s).summary
        assert abs(e["rmse_position_filter_m"] / m["rmse_estimation_position_m"] - 1) < 5e-3
        assert abs(e["nees_mean_filter"] / m["nees_mean"] - 1) < 1e-2


def test_velocity_kf_is_rts_smoothed_in_dynamic_mode(tmp_path: Path) -> None:
    from diffdrive.logs.estimate import write_estimate

    s = load_scenario("paper-straight-ukf", ["duration=4.0"])
    log = record_log(s, 3)
    e = estimate_log(log, s)
    assert e.Vs is not None and e.V is not None
    assert e.summary["rmse_v_smoother_mps"] < 0.9 * e.summary["rmse_v_filter_mps"]
    np.testing.assert_array_equal(e.Vs[-1], e.V[-1])  # the last step is the filter's
    write_estimate(e, log, tmp_path, figures=False)
    head = (tmp_path / "estimates.csv").read_text().splitlines()[0].split(",")
    assert {"filter.v", "smoother.v", "smoother.omega", "nees.smoother"} <= set(head)


def test_offline_ekf_is_the_loops_ekf_on_pset() -> None:
    """pose_filter = "ekf": the offline EKF (estimation.ekf_* with models.arc_jacobians and
    WallMap's ray-cast Jacobian) against the loop's compiled EKF on the same run: position
    RMSE and NEES to 1e-5 relative (measured 6e-8, 2e-6)."""
    from diffdrive.sim.engine import simulate

    s = load_scenario("pset-trial-5", ['estimation.pose_filter="ekf"'])
    m = simulate(s, [6]).member_metrics(0)
    e = estimate_log(record_log(s, 6), s).summary
    assert abs(e["rmse_position_filter_m"] / m["rmse_estimation_position_m"] - 1) < 1e-5
    assert abs(e["nees_mean_filter"] / m["nees_mean"] - 1) < 1e-5


def test_a_log_without_truth_and_the_json_output(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """A real robot's log has no truth: estimates, NIS and figures still, NEES absent."""
    s = load_scenario("pset-trial-5", ["duration=2.0"])
    log = record_log(s)
    log.truth = None
    path = write_csv(log, tmp_path / "real.csv")
    assert "truth" not in path.read_text().splitlines()[1]
    assert main(["estimate", str(path), "--model", "pset-trial-5", "--set", "duration=2.0",
                 "--out", str(tmp_path / "e"), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["summary"]["nees_mean_filter"] is None
    assert doc["summary"]["nis"]["ranges"]["updates"] > 0
    head = (tmp_path / "e" / "estimates.csv").read_text().splitlines()[0]
    assert "nees" not in head and "smoother.P22" in head
    assert (tmp_path / "e" / "path.png").is_file()


def test_ranges_of_sigma_points_outside_the_arena_are_the_loops() -> None:
    """A pose outside the walls is ranged as the loop ranges it (from the nearest wall point
    moved inward), not inf: a wide prior's sigma points must not make the filter NaN. The
    replay calls the loop's own range kernel, checked here on the plan's walls."""
    from diffdrive.sensors.kernels import ranges_all
    from diffdrive.sim.plan import make_plan

    plan = make_plan(load_scenario("pset-trial-5"), [1], replay=True)
    cs, rp = plan.cs, plan.lp.rng
    r = np.zeros((2, cs.beams.size))
    ranges_all(np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]), cs.cb, cs.sb, cs.starts, cs.ends,
               cs.lengths, rp, r)
    np.testing.assert_allclose(r[0], [0.25, 0.375])  # the 0.5 × 0.75 arena's centre
    assert np.isfinite(r).all() and r[1, 0] < 1e-6  # outside, facing the wall: ≈ 0


def test_a_landmark_reading_of_an_id_not_in_the_map_is_skipped_and_counted() -> None:
    """Three readings renamed to ids the map lacks (99, a NaN id is an empty slot instead):
    the estimate counts exactly those as unknown and offers the filter three readings fewer."""
    from diffdrive.logs.record import record_log
    from diffdrive.scenario import load_scenario

    s = load_scenario("mrclam-like", ["duration=6"])
    log = record_log(s, 3, ros=False)
    base = estimate_log(log, s).summary
    z = log.readings["landmarks"]
    rows = np.flatnonzero(np.isfinite(z[:, 0]))[:3]
    z[rows, 0] = 99.0
    est = estimate_log(log, s).summary
    assert base["unknown_landmark_readings"] == 0
    assert est["unknown_landmark_readings"] == 3
    assert est["filter_updates"] == base["filter_updates"] - 3


def test_a_log_with_more_landmark_slots_than_a_row_takes_is_one_line() -> None:
    from diffdrive.logs.arrays import from_arrays
    from diffdrive.logs.format import LogError
    from diffdrive.sensors.kernels import LANDMARK_SLOTS

    s = load_scenario("mrclam-like", ["robot.inputs=velocity"])
    t = np.arange(4) * 0.05
    z = np.full((4, 3 * (LANDMARK_SLOTS + 1)), np.nan)
    z[1, :3] = 6, 4.0, 0.1
    log = from_arrays(t, np.full((4, 2), 0.05), {"landmarks": z})
    with pytest.raises(LogError, match="9 slots, expected at most 8"):
        estimate_log(log, s)
