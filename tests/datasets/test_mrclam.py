"""The MRCLAM reader (diffdrive.datasets.mrclam) and the FilterPy peer's single step.

Only the committed excerpt (tests/data/mrclam/MRCLAM_Dataset6_excerpt: the first 120 s of
robot 1 of dataset 6, Leung et al., IJRR 30(8):969–974, 2011) is read.
"""

from __future__ import annotations

import dataclasses
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from diffdrive.datasets import MrclamError, MrclamRobotLog, read_mrclam
from diffdrive.datasets.mrclam import wrap_angle

EXCERPT = Path(__file__).resolve().parents[1] / "data" / "mrclam" / "MRCLAM_Dataset6_excerpt"
T0 = 1248444187.156  # robot 1's first odometry row

# what the excerpt holds (counted from the files themselves, see its README)
N_ODO, N_MEAS_LINES, N_TRUTH = 7645, 214, 8081
N_ROBOT_READINGS = 17 + 14  # barcode 14 (robot 2) and 41 (robot 3)


@pytest.fixture(scope="module")
def log() -> MrclamRobotLog:
    return read_mrclam(EXCERPT, 1)


@pytest.fixture()
def copy(tmp_path: Path) -> Path:
    """A writable copy of the excerpt, for damaging."""
    dst = tmp_path / "MRCLAM_Dataset6_excerpt"
    shutil.copytree(EXCERPT, dst)
    for f in dst.iterdir():
        f.chmod(0o644)
    return dst


def _lines(path: Path) -> list[str]:
    return path.read_text(encoding="utf-8").splitlines(keepends=True)


def _data_index(lines: list[str]) -> list[int]:
    return [i for i, ln in enumerate(lines) if ln.strip() and not ln.lstrip().startswith("#")]


# --- shapes and counts ---------------------------------------------------------------------

def test_shapes_and_counts(log: MrclamRobotLog) -> None:
    assert log.robot == 1
    assert log.t0 == T0 == log.t_odometry[0]
    assert log.t_odometry.shape == log.v.shape == log.omega.shape == (N_ODO,)
    m = N_MEAS_LINES - N_ROBOT_READINGS
    assert log.t_meas.shape == log.landmark_id.shape == log.range.shape == (m,)
    assert log.bearing.shape == (m,)
    assert log.t_truth.shape == (N_TRUTH,) and log.truth.shape == (N_TRUTH, 3)
    assert log.skipped == {"robot": N_ROBOT_READINGS, "unknown": 0, "nonfinite": 0,
                           "bearing": 0}
    assert all(a.dtype == np.float64 for a in (log.t_odometry, log.v, log.range, log.truth))
    assert log.landmark_id.dtype == np.int64
    assert np.all(np.diff(log.t_odometry) >= 0) and np.all(np.diff(log.t_truth) > 0)
    # first and last data rows as printed in the files
    assert (log.v[0], log.omega[0]) == (0.086, -0.398)
    assert log.t_truth[0] == 1248444175.103
    np.testing.assert_array_equal(log.truth[0], [1.41277290, -3.89107760, 2.26960000])


def test_landmark_map(log: MrclamRobotLog) -> None:
    assert sorted(log.landmarks) == list(range(6, 21))
    assert log.landmarks[6] == (0.58831396, -4.28264845, 0.00004570, 0.00027395)
    assert log.landmarks[20] == (1.24712229, 4.46500471, 0.00006426, 0.00018146)
    np.testing.assert_array_equal(log.landmark_xy([6, 20]),
                                  [[0.58831396, -4.28264845], [1.24712229, 4.46500471]])


def test_barcodes_mapped_to_subjects(log: MrclamRobotLog) -> None:
    # The first data lines: "189.599  14 ..." (robot 2, dropped), "189.599  90  6.758 -0.005"
    # (barcode 90 = subject 15), ...
    assert np.all((log.landmark_id >= 6) & (log.landmark_id <= 20))
    assert log.t_meas[0] == 1248444189.599
    assert (log.landmark_id[0], log.range[0], log.bearing[0]) == (15, 6.758, -0.005)
    # the barcodes in the excerpt: 16 → 17, 25 → 20, 36 → 16, 61 → 14, 72 → 19, 90 → 15
    ids, counts = np.unique(log.landmark_id, return_counts=True)
    assert dict(zip(ids.tolist(), counts.tolist(), strict=True)) == {
        14: 50, 15: 62, 16: 1, 17: 1, 19: 31, 20: 38}


def test_skipped_readings_counted(copy: Path) -> None:
    """Unknown barcode, non-finite range, bearing outside [−π, π]: one each, dropped."""
    f = copy / "Robot1_Measurement.dat"
    lines = _lines(f)
    landmark_rows = [i for i in _data_index(lines) if lines[i].split()[1] in ("90", "61")]
    a, b, c = landmark_rows[:3]
    for i, (col, val) in ((a, (1, "43")), (b, (2, "nan")), (c, (3, "4.0"))):
        parts = lines[i].split()
        parts[col] = val
        lines[i] = " ".join(parts) + "\n"
    f.write_text("".join(lines), encoding="utf-8")
    log = read_mrclam(copy, 1)
    assert log.skipped == {"robot": N_ROBOT_READINGS, "unknown": 1, "nonfinite": 1,
                           "bearing": 1}
    assert log.t_meas.size == N_MEAS_LINES - N_ROBOT_READINGS - 3


def test_window(log: MrclamRobotLog) -> None:
    w = read_mrclam(EXCERPT, 1, start=10.0, end=20.0)
    assert w.t0 == T0  # the window is measured from the file's first row, not moved by it
    assert w.t_odometry[0] - T0 >= 10.0 and w.t_odometry[-1] - T0 <= 20.0
    sel = (log.t_odometry >= T0 + 10.0) & (log.t_odometry <= T0 + 20.0)
    np.testing.assert_array_equal(w.t_odometry, log.t_odometry[sel])
    assert np.all((w.t_meas >= T0 + 10.0) & (w.t_meas <= T0 + 20.0))
    # Vicon: the samples inside plus one either side, so truth_at covers the window
    assert w.t_truth[0] < T0 + 10.0 <= w.t_truth[1]
    assert w.t_truth[-2] <= T0 + 20.0 < w.t_truth[-1]
    assert np.all(np.isfinite(w.truth_at(w.t_odometry)))


# --- truth interpolation -------------------------------------------------------------------

def test_truth_at_samples_exact_and_midpoints(log: MrclamRobotLog) -> None:
    k = np.arange(0, log.t_truth.size, 97)
    np.testing.assert_array_equal(log.truth_at(log.t_truth[k]), log.truth[k])
    mid = 0.5 * (log.t_truth[k] + log.t_truth[k + 1])
    got = log.truth_at(mid)
    np.testing.assert_allclose(got[:, :2], 0.5 * (log.truth[k, :2] + log.truth[k + 1, :2]),
                               rtol=0, atol=1e-6)  # t ~ 1.2e9 s: the midpoint rounds by ~1e-7
    np.testing.assert_allclose(got[:, 2], 0.5 * (log.truth[k, 2] + log.truth[k + 1, 2]),
                               rtol=0, atol=1e-6)
    assert np.all(np.isnan(log.truth_at([log.t_truth[0] - 0.01, log.t_truth[-1] + 0.01])))


def test_truth_at_wraps_the_short_way(log: MrclamRobotLog) -> None:
    """θ from 3.0 to −3.1 is 0.1832 rad the short way (through π), not 6.1 rad back."""
    t = np.array([0.0, 1.0, 2.0])
    pose = np.array([[0.0, 0.0, 3.0], [1.0, -2.0, -3.1], [2.0, 0.0, -3.1]])
    lg = dataclasses.replace(log, t_truth=t, truth=pose)
    step = 2.0 * math.pi - 6.1
    q = lg.truth_at([0.0, 0.25, 0.5, 0.9, 1.0, 1.5])
    expect_th = [3.0, 3.0 + 0.25 * step, 3.0 + 0.5 * step, 3.0 + 0.9 * step - 2.0 * math.pi,
                 -3.1, -3.1]
    assert expect_th[2] < math.pi < 3.0 + 0.9 * step  # the wrap happens between 0.5 and 0.9
    np.testing.assert_allclose(q[:, 2], expect_th, rtol=0, atol=1e-12)
    np.testing.assert_allclose(q[:, 0], [0.0, 0.25, 0.5, 0.9, 1.0, 1.5], rtol=0, atol=1e-12)
    np.testing.assert_allclose(q[:, 1], [0.0, -0.5, -1.0, -1.8, -2.0, -1.0], rtol=0,
                               atol=1e-12)
    assert q[4, 2] == -3.1  # a sample's own time: bit for bit


def test_wrap_angle_leaves_in_range_values_alone() -> None:
    a = np.array([0.1, -3.0, math.pi, -math.pi, 3 * math.pi, -2.5 * math.pi])
    w = wrap_angle(a)
    assert w[0] == 0.1 and w[1] == -3.0 and w[2] == math.pi
    np.testing.assert_allclose(w[3:], [math.pi, math.pi, -0.5 * math.pi], atol=1e-12)


# --- folders that are not MRCLAM datasets --------------------------------------------------

FILES = ["Robot1_Odometry.dat", "Robot1_Measurement.dat", "Robot1_Groundtruth.dat",
         "Barcodes.dat", "Landmark_Groundtruth.dat"]


def _raises(folder: Path, robot: int = 1, **kw: float) -> str:
    with pytest.raises(MrclamError) as e:
        read_mrclam(folder, robot, **kw)
    assert isinstance(e.value, ValueError)
    # one exception, no chained traceback (loadtxt's ValueError is raised "from None")
    assert e.value.__cause__ is None
    assert e.value.__suppress_context__ or e.value.__context__ is None
    return str(e.value)


def test_not_a_folder(tmp_path: Path) -> None:
    msg = _raises(tmp_path / "nowhere")
    assert "nowhere" in msg and "not a directory" in msg


@pytest.mark.parametrize("name", FILES)
def test_missing_file(copy: Path, name: str) -> None:
    (copy / name).unlink()
    msg = _raises(copy)
    assert name in msg and "not found" in msg


def test_robot_without_files(copy: Path) -> None:
    msg = _raises(copy, robot=2)
    assert "Robot2_Odometry.dat" in msg and "not found" in msg


@pytest.mark.parametrize("robot", [0, -1, True])
def test_bad_robot_number(robot: int) -> None:
    assert "robot" in _raises(EXCERPT, robot=robot)


@pytest.mark.parametrize("name,ncols", [("Robot1_Odometry.dat", 3),
                                        ("Robot1_Measurement.dat", 4),
                                        ("Robot1_Groundtruth.dat", 4), ("Barcodes.dat", 2),
                                        ("Landmark_Groundtruth.dat", 5)])
def test_wrong_column_count(copy: Path, name: str, ncols: int) -> None:
    f = copy / name
    lines = _lines(f)
    for i in _data_index(lines):
        lines[i] = lines[i].rstrip("\n") + " 0.5\n"
    f.write_text("".join(lines), encoding="utf-8")
    msg = _raises(copy)
    assert name in msg and f"{ncols + 1} columns found" in msg and f"expected {ncols}" in msg


def test_ragged_row(copy: Path) -> None:
    f = copy / "Robot1_Groundtruth.dat"
    lines = _lines(f)
    i = _data_index(lines)[10]
    lines[i] = lines[i].rstrip("\n") + " 7\n"
    f.write_text("".join(lines), encoding="utf-8")
    msg = _raises(copy)
    assert "Robot1_Groundtruth.dat" in msg and "expected 4 columns" in msg


def test_text_that_is_not_a_number(copy: Path) -> None:
    f = copy / "Barcodes.dat"
    f.write_text(f.read_text(encoding="utf-8").replace(" 63 ", " x63 "), encoding="utf-8")
    assert "Barcodes.dat" in _raises(copy)


def test_header_only(copy: Path) -> None:
    f = copy / "Robot1_Odometry.dat"
    f.write_text("".join(ln for ln in _lines(f) if ln.startswith("#")), encoding="utf-8")
    msg = _raises(copy)
    assert "Robot1_Odometry.dat" in msg and "no data lines" in msg


@pytest.mark.parametrize("name", ["Robot1_Odometry.dat", "Robot1_Measurement.dat",
                                  "Robot1_Groundtruth.dat"])
def test_time_running_backwards(copy: Path, name: str) -> None:
    f = copy / name
    lines = _lines(f)
    idx = _data_index(lines)
    # swap two rows whose times differ, 50 rows in: the second of them goes back in time
    k = next(k for k in range(50, len(idx) - 1)
             if lines[idx[k]].split()[0] != lines[idx[k + 1]].split()[0])
    lines[idx[k]], lines[idx[k + 1]] = lines[idx[k + 1]], lines[idx[k]]
    f.write_text("".join(lines), encoding="utf-8")
    msg = _raises(copy)
    assert name in msg and f"line {idx[k + 1] + 1}:" in msg and "previous row" in msg


def test_vicon_time_repeated(copy: Path) -> None:
    f = copy / "Robot1_Groundtruth.dat"
    lines = _lines(f)
    i = _data_index(lines)[20]
    lines.insert(i + 1, lines[i])
    f.write_text("".join(lines), encoding="utf-8")
    msg = _raises(copy)
    assert "Robot1_Groundtruth.dat" in msg and f"line {i + 2}:" in msg
    assert "strictly increasing" in msg


def test_nonfinite_odometry(copy: Path) -> None:
    f = copy / "Robot1_Odometry.dat"
    lines = _lines(f)
    i = _data_index(lines)[5]
    parts = lines[i].split()
    lines[i] = f"{parts[0]} nan {parts[2]}\n"
    f.write_text("".join(lines), encoding="utf-8")
    msg = _raises(copy)
    assert "Robot1_Odometry.dat" in msg and f"line {i + 1}:" in msg and "non-finite" in msg


def test_duplicate_barcode(copy: Path) -> None:
    f = copy / "Barcodes.dat"
    f.write_text(f.read_text(encoding="utf-8") + " 21 \t  90 \n", encoding="utf-8")
    msg = _raises(copy)
    assert "Barcodes.dat" in msg and "barcode 90 appears 2 times" in msg


def test_empty_window() -> None:
    assert "no odometry rows in the window" in _raises(EXCERPT, start=500.0, end=600.0)
    assert "end is before start" in _raises(EXCERPT, start=20.0, end=10.0)


# --- the FilterPy peer, one predict + update against a hand computation ---------------------

peer = pytest.importorskip("diffdrive.studies.mrclam_peer")


def test_peer_one_step_closed_form() -> None:
    """From (0, 0, 0), P = p I: Euler step v = 0.5 m/s, ω = 0, dt = 0.2 s, then a reading of
    a landmark at (3, 0) dead ahead. With θ = 0 the Jacobians are sparse enough to invert
    by hand: the range row only touches x, the bearing row only (y, θ)."""
    p, v, dt = 1e-4, 0.5, 0.2
    sv, sw, sr, sb = (peer.SIGMA[k] for k in ("v", "omega", "range", "bearing"))
    ekf = peer.make_ekf(np.zeros(3), p)
    peer.predict(ekf, v, 0.0, dt)
    # prior: x = (v dt, 0, 0); F = [[1,0,0],[0,1,v dt],[0,0,1]]; Q = diag(σv²dt², 0, σω²dt²)
    pxx, pyy, pyt, ptt = p + sv**2 * dt**2, p + (v * dt) ** 2 * p, v * dt * p, p + sw**2 * dt**2
    np.testing.assert_allclose(ekf.x[:, 0], [v * dt, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(ekf.P, [[pxx, 0, 0], [0, pyy, pyt], [0, pyt, ptt]], rtol=1e-12,
                               atol=1e-18)
    d = 3.0 - v * dt
    zr, zb = 2.8, 0.02
    ok, nis = peer.update(ekf, zr, zb, np.array([3.0, 0.0]))
    # H = [[-1, 0, 0], [0, -1/d, -1]], S diagonal
    s_rr = pxx + sr**2
    s_bb = pyy / d**2 + 2 * pyt / d + ptt + sb**2
    b = np.array([pyy / d + pyt, pyt / d + ptt])
    yr, yb = zr - d, zb
    assert ok
    assert nis == pytest.approx(yr**2 / s_rr + yb**2 / s_bb, rel=1e-12)
    expect_x = [v * dt - pxx / s_rr * yr, -b[0] / s_bb * yb, -b[1] / s_bb * yb]
    np.testing.assert_allclose(ekf.x[:, 0], expect_x, rtol=1e-12, atol=1e-16)
    expect_p = np.zeros((3, 3))
    expect_p[0, 0] = pxx - pxx**2 / s_rr
    expect_p[1:, 1:] = np.array([[pyy, pyt], [pyt, ptt]]) - np.outer(b, b) / s_bb
    np.testing.assert_allclose(ekf.P, expect_p, rtol=1e-9, atol=1e-16)


def test_peer_bearing_residual_wrapped_and_gate() -> None:
    ekf = peer.make_ekf(np.zeros(3), 1e-4)
    lm = np.array([-3.0, 0.0])  # behind: predicted bearing π
    y = peer.bearing_residual(np.array([[3.0], [-math.pi + 0.01]]),
                              peer.hx_range_bearing(ekf.x, lm))
    np.testing.assert_allclose(y[:, 0], [0.0, 0.01], atol=1e-12)
    x0, p0 = ekf.x.copy(), ekf.P.copy()
    ok, nis = peer.update(ekf, 3.0, -math.pi + 1.0, lm, gate=peer.CHI2_2_99)  # 1 rad off
    assert not ok and nis > peer.CHI2_2_99
    np.testing.assert_array_equal(ekf.x, x0)
    np.testing.assert_array_equal(ekf.P, p0)


def test_peer_holds_each_rows_velocity(log: MrclamRobotLog) -> None:
    """Straight line, no readings: x at row i is Σ v_k (t_{k+1} − t_k) over k < i with the
    row's v held until the next row (hold='start'), over k ≥ 1 up to i with 'end'."""
    t = 1000.0 + np.array([0.0, 0.5, 1.5, 1.5, 3.0])
    v = np.array([0.1, 0.2, 0.4, 0.3, 0.0])
    lg = dataclasses.replace(
        log, t_odometry=t, v=v, omega=np.zeros(5), t_meas=np.array([999.0, 1003.5]),
        landmark_id=np.array([6, 6]), range=np.ones(2), bearing=np.zeros(2),
        t_truth=np.array([999.0, 1004.0]), truth=np.zeros((2, 3)))
    x, _, info = peer.run_peer(lg)
    dtk = np.diff(t)
    np.testing.assert_allclose(x[:, 0], np.r_[0.0, np.cumsum(v[:-1] * dtk)], atol=1e-12)
    assert info["unused"] == 2 and info["applied"] == 0
    x_end, _, _ = peer.run_peer(lg, hold="end")
    np.testing.assert_allclose(x_end[:, 0], np.r_[0.0, np.cumsum(v[1:] * dtk)], atol=1e-12)


def test_peer_applies_a_reading_at_its_own_time_or_at_the_row(log: MrclamRobotLog) -> None:
    """Rows at 0 and 1 s (v = 0.5, ω = 0.3 held), a reading at 0.5 s: at='reading' predicts
    0.5 s, updates, predicts 0.5 s; at='row' predicts 1 s, then updates."""
    lm = np.array([3.0, 1.0])
    lg = dataclasses.replace(
        log, t_odometry=np.array([10.0, 11.0]), v=np.array([0.5, 0.0]),
        omega=np.array([0.3, 0.0]), t_meas=np.array([10.5]), landmark_id=np.array([6]),
        range=np.array([2.9]), bearing=np.array([0.4]), t_truth=np.array([9.0, 12.0]),
        truth=np.zeros((2, 3)), landmarks={6: (3.0, 1.0, 0.0, 0.0)})
    for at, pieces in (("reading", (0.5, 0.5)), ("row", (1.0, 0.0))):
        x, p, info = peer.run_peer(lg, at=at)
        ekf = peer.make_ekf(np.zeros(3))
        peer.predict(ekf, 0.5, 0.3, pieces[0])
        peer.update(ekf, 2.9, 0.4, lm)
        if pieces[1]:
            peer.predict(ekf, 0.5, 0.3, pieces[1])
        assert info["applied"] == 1
        np.testing.assert_allclose(x[1], ekf.x[:, 0], rtol=0, atol=1e-15)
        np.testing.assert_allclose(p[1], ekf.P, rtol=0, atol=1e-18)
        np.testing.assert_array_equal(x[0], 0.0)  # the row before the reading
