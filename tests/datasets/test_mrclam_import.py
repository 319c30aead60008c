"""`diffdrive import mrclam` (diffdrive.datasets.mrclam_import) on the committed excerpt
(tests/data/mrclam/MRCLAM_Dataset6_excerpt: the first 120 s of robot 1 of dataset 6, Leung et
al., IJRR 30(8):969–974, 2011), checked against the files parsed line by line here."""

from __future__ import annotations

import json
import math
import shutil
import tomllib
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from diffdrive.cli import main
from diffdrive.datasets.mrclam import MrclamError
from diffdrive.datasets.mrclam_import import FIT_PARAMS, RECOVERY_AFTER, START_NOISE, import_mrclam
from diffdrive.logs.arrays import LANDMARKS

EXCERPT = Path(__file__).resolve().parents[1] / "data" / "mrclam" / "MRCLAM_Dataset6_excerpt"


def _table(path: Path) -> list[list[float]]:
    rows = []
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            rows.append([float(c) for c in line.split()])
    return rows


@pytest.fixture()
def copy(tmp_path: Path) -> Path:
    dst = tmp_path / "MRCLAM_Dataset6_excerpt"
    shutil.copytree(EXCERPT, dst)
    for f in dst.iterdir():
        f.chmod(0o644)
    return dst


def _edit(path: Path, fn: object) -> None:
    """Apply fn(rows of [text cells]) → rows to the data lines of ``path``, comments kept."""
    head, data = [], []
    for line in path.read_text().splitlines():
        (head if line.lstrip().startswith("#") or not line.strip() else data).append(line)
    rows = fn([ln.split() for ln in data])  # type: ignore[operator]
    path.write_text("\n".join(head + ["\t".join(r) for r in rows]) + "\n")


def test_the_log_holds_every_odometry_row_and_landmark_reading() -> None:
    imp = import_mrclam(EXCERPT, 1)
    log = imp.log
    odo = _table(EXCERPT / "Robot1_Odometry.dat")
    meas = _table(EXCERPT / "Robot1_Measurement.dat")
    subject = {int(b): int(s) for s, b in _table(EXCERPT / "Barcodes.dat")}
    landmarks = {int(r[0]) for r in _table(EXCERPT / "Landmark_Groundtruth.dat")}
    assert log.version == 2 and log.inputs_kind == "velocity" and log.mode == "kinematic"
    # odometry: every row's (v, ω) on the first row of its time (the excerpt has no repeats)
    first = {}
    for k, tk in enumerate(log.t.tolist()):
        first.setdefault(tk, k)
    for t, v, w in odo:
        assert log.inputs[first[t]].tolist() == [v, w]
    assert imp.odometry_rows == len(odo)
    # every other row holds the previous odometry row's input
    t_odo = np.array([r[0] for r in odo])
    for k in range(log.t.size):
        j = int(np.searchsorted(t_odo, log.t[k], side="right")) - 1
        assert log.inputs[k].tolist() == odo[j][1:]
    # readings: each landmark's (subject, range, bearing) at a row of its time, in order
    want: dict[float, list[list[float]]] = defaultdict(list)
    for t, b, r, br in meas:
        if subject.get(int(b)) in landmarks:
            want[t].append([float(subject[int(b)]), r, br])
    lm = log.readings[LANDMARKS]
    got: dict[float, list[list[float]]] = defaultdict(list)
    for k in range(log.t.size):
        for s in range(lm.shape[1] // 3):
            if np.isfinite(lm[k, 3 * s]):
                got[float(log.t[k])].append(lm[k, 3 * s:3 * s + 3].tolist())
    assert got == want
    robots = sum(1 for _, b, _, _ in meas if subject.get(int(b)) not in landmarks)
    assert imp.skipped["robot"] == robots == 31
    assert sorted(set(log.t.tolist())) == sorted(set(t_odo.tolist()) | set(want))
    assert "skipped: 31 readings of other robots' barcodes" == imp.skip_line()


def test_truth_is_vicon_interpolated_on_the_circle() -> None:
    imp = import_mrclam(EXCERPT, 1)
    log = imp.log
    gt = np.array(_table(EXCERPT / "Robot1_Groundtruth.dat"))
    assert log.truth is not None
    th = np.unwrap(gt[:, 3])
    x = np.interp(log.t, gt[:, 0], gt[:, 1])
    y = np.interp(log.t, gt[:, 0], gt[:, 2])
    a = np.interp(log.t, gt[:, 0], th)
    np.testing.assert_allclose(log.truth[:, 0], x, atol=1e-9)
    np.testing.assert_allclose(log.truth[:, 1], y, atol=1e-9)
    d = np.angle(np.exp(1j * (log.truth[:, 2] - a)))
    assert np.max(np.abs(d)) < 1e-9
    assert np.isnan(log.truth[:, 3:]).all()


def test_the_scenario_is_the_robot_its_map_its_start_and_what_to_fit() -> None:
    imp = import_mrclam(EXCERPT, 1, start=10.0, end=70.0)
    doc = tomllib.loads(imp.scenario)
    lm = _table(EXCERPT / "Landmark_Groundtruth.dat")
    s = doc["sensors"]["landmarks"]
    assert s["map"] == [[int(r[0]), r[1], r[2]] for r in lm]
    assert s["enabled"] is True
    assert (s["sigma_range"], s["sigma_range_rel"], s["sigma_bearing"]) == (0.05, 0.03, 0.02)
    rb = doc["robot"]
    assert (rb["inputs"], rb["mode"]) == ("velocity", "kinematic")
    vn = rb["velocity_noise"]
    assert (vn["form"], vn["sigma_v"], vn["sigma_omega"]) == ("continuous", 0.02, 0.03)
    gt = np.array(_table(EXCERPT / "Robot1_Groundtruth.dat"))
    t0 = _table(EXCERPT / "Robot1_Odometry.dat")[0][0]
    t_first = float(imp.log.t[0])
    assert t0 + 10.0 <= t_first < t0 + 10.1
    np.testing.assert_allclose(rb["initial_pose"][:2],
                               [np.interp(t_first, gt[:, 0], gt[:, c]) for c in (1, 2)],
                               atol=1e-9)
    est = doc["estimation"]
    assert est["enabled"] and est["pose_filter"] == "ekf" and est["soft_gate"]
    assert "gate_prob" not in est and 0 < est["outlier_prob"] < 0.5
    assert est["recovery_after"] == RECOVERY_AFTER > 0
    assert doc["fit"]["params"] == list(FIT_PARAMS) == list(START_NOISE)
    assert {"robot.velocity_noise.sigma_v", "sensors.landmarks.sigma_bearing"} <= set(FIT_PARAMS)
    assert math.isclose(doc["duration"], round(imp.log.t[-1] - imp.log.t[0], 2), abs_tol=0.011)


def test_bad_readings_are_counted_and_skipped(copy: Path) -> None:
    def damage(rows: list[list[str]]) -> list[list[str]]:
        landmark_rows = [i for i, r in enumerate(rows) if r[1] in ("61", "90", "72")]
        rows[landmark_rows[0]][1] = "99"           # a barcode in no table
        rows[landmark_rows[1]][2] = "nan"          # a NaN range
        rows[landmark_rows[2]][3] = "4.0"          # a bearing outside [−π, π]
        rows[landmark_rows[3]][3] = "-3.5"
        return rows

    base = import_mrclam(EXCERPT, 1)
    _edit(copy / "Robot1_Measurement.dat", damage)
    imp = import_mrclam(copy, 1)
    assert imp.skipped["unknown"] == base.skipped["unknown"] + 1
    assert imp.skipped["nonfinite"] == 1 and imp.skipped["bearing"] == 2
    n = int(np.isfinite(imp.log.readings[LANDMARKS][:, ::3]).sum())
    assert n == int(np.isfinite(base.log.readings[LANDMARKS][:, ::3]).sum()) - 4
    assert imp.skip_line() == ("skipped: 31 readings of other robots' barcodes, 1 of barcodes "
                               "in no table, 1 with a non-finite barcode, range or bearing, "
                               "2 with a bearing outside [−π, π]")


def test_a_repeated_odometry_time_keeps_the_later_row(copy: Path) -> None:
    def repeat(rows: list[list[str]]) -> list[list[str]]:
        rows.insert(101, [rows[100][0], "0.5", "0.25"])  # a second row at row 100's time
        return rows

    _edit(copy / "Robot1_Odometry.dat", repeat)
    imp = import_mrclam(copy, 1)
    t = float(_table(copy / "Robot1_Odometry.dat")[100][0])
    k = int(np.flatnonzero(imp.log.t == t)[0])
    assert imp.log.inputs[k].tolist() == [0.5, 0.25]
    assert imp.skipped["odometry_repeated"] == 1
    assert "1 odometry rows at a time already seen (the later kept)" in imp.skip_line()


def test_odometry_outside_the_vicon_span_is_cut_or_kept(copy: Path) -> None:
    gt = _table(copy / "Robot1_Groundtruth.dat")
    t_end = gt[-1][0]
    _edit(copy / "Robot1_Groundtruth.dat", lambda rows: rows[:-2000])  # Vicon ends earlier
    imp = import_mrclam(copy, 1)
    vicon_end = _table(copy / "Robot1_Groundtruth.dat")[-1][0]
    odo = np.array(_table(copy / "Robot1_Odometry.dat"))
    cut = int((odo[:, 0] > vicon_end).sum())
    assert cut > 0 and t_end > vicon_end
    assert imp.skipped["odometry_no_truth"] == cut and imp.log.t[-1] <= vicon_end
    assert imp.log.truth is not None and np.isfinite(imp.log.truth[:, :3]).all()
    kept = import_mrclam(copy, 1, truth=False)
    assert kept.log.truth is None and kept.log.t[-1] == odo[-1, 0]
    assert kept.skipped["odometry_no_truth"] == 0


def test_a_gap_in_the_odometry_is_refused_with_the_way_round_it(copy: Path) -> None:
    odo = _table(copy / "Robot1_Odometry.dat")
    t0 = odo[0][0]
    _edit(copy / "Robot1_Odometry.dat",
          lambda rows: [r for r in rows if not t0 + 20.0 < float(r[0]) < t0 + 50.0])
    with pytest.raises(MrclamError, match=r"Robot1_Odometry.dat: 30\.\d+ s without odometry "
                       r"from t0\+19\.\d+ s to t0\+50\.\d+ s.*--max-gap 5 s.*--end 19\.\d+ and "
                       r"--start 50\.\d+, or pass --max-gap 31"):
        import_mrclam(copy, 1)
    assert import_mrclam(copy, 1, max_gap=31.0).log.t.size > 0
    assert import_mrclam(copy, 1, end=19.0).log.t[-1] <= t0 + 19.0


def _cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    code = main(args)
    return code, capsys.readouterr().err


def test_a_folder_that_is_not_a_dataset_is_one_line(copy: Path, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    (copy / "Barcodes.dat").unlink()
    (copy / "Robot1_Groundtruth.dat").unlink()
    out = tmp_path / "imp"
    code, err = _cli(["import", "mrclam", str(copy), "--robot", "1", "--out", str(out)], capsys)
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err
    assert "not an MRCLAM dataset folder for robot 1: missing Barcodes.dat, " \
           "Robot1_Groundtruth.dat" in err
    assert not out.exists()
    code, err = _cli(["import", "mrclam", str(EXCERPT), "--robot", "4", "--out", str(out)],
                     capsys)
    assert code == 2 and "missing Robot4_Odometry.dat, Robot4_Measurement.dat, " \
        "Robot4_Groundtruth.dat (robots here: 1)" in err
    code, err = _cli(["import", "mrclam", str(tmp_path / "none"), "--robot", "1", "--out",
                      str(out)], capsys)
    assert code == 2 and "not a directory" in err and err.count("\n") == 1
    assert not out.exists()


def test_time_running_backwards_is_one_line(copy: Path, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    def swap(rows: list[list[str]]) -> list[list[str]]:
        rows[50], rows[51] = rows[51], rows[50]
        return rows

    _edit(copy / "Robot1_Odometry.dat", swap)
    code, err = _cli(["import", "mrclam", str(copy), "--robot", "1", "--out",
                      str(tmp_path / "imp")], capsys)
    assert code == 2 and err.count("\n") == 1
    assert "Robot1_Odometry.dat: line" in err and "non-decreasing" in err
    assert not (tmp_path / "imp").exists()


def test_import_then_estimate_and_fit(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                      ) -> None:
    from diffdrive.logs import read
    from diffdrive.scenario import load_scenario

    out = tmp_path / "imp"
    assert main(["import", "mrclam", str(EXCERPT), "--robot", "1", "--end", "60", "--out",
                 str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["skipped"]["robot"] > 0 and doc["truth"] is True
    imp = import_mrclam(EXCERPT, 1, end=60.0)
    back = read(out / "log.parquet")
    assert np.array_equal(back.t, imp.log.t)
    assert np.array_equal(back.inputs, imp.log.inputs, equal_nan=True)
    assert np.array_equal(back.readings[LANDMARKS], imp.log.readings[LANDMARKS],
                          equal_nan=True)
    scn = load_scenario(str(out / "scenario.toml"))
    assert scn.fit is not None and scn.fit.params == list(FIT_PARAMS)
    assert main(["estimate", str(out / "log.parquet"), "--model", str(out / "scenario.toml"),
                 "--out", str(tmp_path / "est"), "--no-figures", "--quiet"]) == 0
    s = json.loads((tmp_path / "est" / "summary.json").read_text())
    assert 0.0 < s["rmse_position_filter_m"] < 1.0
    assert (tmp_path / "est" / "filter.tum").is_file()
