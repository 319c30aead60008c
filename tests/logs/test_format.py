"""The CSV log: round trip, the recorder's readings are the loop's, bad logs get one line and
exit 2."""

from pathlib import Path

import numpy as np
import pytest

from diffdrive.cli import main
from diffdrive.logs import LogError, read_csv, write_csv
from diffdrive.logs.record import record_log
from diffdrive.scenario import load_scenario
from diffdrive.sim.engine import simulate


@pytest.fixture(scope="module")
def pset_log():  # type: ignore[no-untyped-def]
    return record_log(load_scenario("pset-trial-5", ["duration=3.0"]))


def test_round_trip_is_exact(pset_log, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    back = read_csv(write_csv(pset_log, tmp_path / "a.csv"))
    np.testing.assert_array_equal(back.t, pset_log.t)
    np.testing.assert_array_equal(back.inputs, pset_log.inputs)
    np.testing.assert_array_equal(back.truth, pset_log.truth)
    assert back.readings.keys() == pset_log.readings.keys()
    for k, z in pset_log.readings.items():
        np.testing.assert_array_equal(back.readings[k], z)


def test_recorded_truth_is_the_compiled_loops_run(pset_log) -> None:  # type: ignore[no-untyped-def]
    """record steps through Batch.python_step; simulate runs the compiled loop. The recorded
    angles are the ones a bag carries (wrapped, ≤ 1 ulp); ros=False keeps the loop's."""
    from diffdrive.logs.bag import ros_angle

    res = simulate(load_scenario("pset-trial-5", ["duration=3.0"]))
    tr = res.member_trajectory(0)
    np.testing.assert_array_equal(pset_log.truth[:, 0], tr["x"])
    np.testing.assert_array_equal(pset_log.truth[:, 3], tr["v"])
    np.testing.assert_array_equal(pset_log.truth[:, 2], [ros_angle(a) for a in tr["theta"]])
    raw = record_log(load_scenario("pset-trial-5", ["duration=3.0"]), ros=False)
    np.testing.assert_array_equal(raw.truth[:, 2], tr["theta"])
    # heading at every step after 0; ranges where not saturated
    assert np.isfinite(pset_log.readings["heading"][1:]).all()
    assert np.isnan(pset_log.readings["heading"][0]).all()


def test_sensor_at_its_own_rate(tmp_path: Path) -> None:
    log = record_log(load_scenario("paper-straight-ukf", ["duration=0.5"]))
    pose, enc = log.readings["pose"][:, 0], log.readings["encoders"][:, 0]
    assert np.flatnonzero(np.isfinite(pose)).tolist() == list(range(10, 51, 10))
    assert np.isfinite(enc[1:]).all()
    text = write_csv(log, tmp_path / "p.csv").read_text().splitlines()
    assert text[0].startswith("# diffdrive-log 1 mode=dynamic")
    assert text[1].split(",")[1:3] == ["tau_right", "tau_left"]
    assert ",," in text[5]  # blank where the pose sensor was not sampled


def _corrupt(src: Path, dst: Path, line: int, old: str, new: str) -> Path:
    lines = src.read_text().splitlines()
    assert old in lines[line]
    lines[line] = lines[line].replace(old, new, 1)
    dst.write_text("\n".join(lines) + "\n")
    return dst


def test_bad_logs_one_line_exit_2(pset_log, tmp_path: Path,  # type: ignore[no-untyped-def]
                                  capsys: pytest.CaptureFixture[str]) -> None:
    good = write_csv(pset_log, tmp_path / "good.csv")
    t5 = good.read_text().splitlines()[8].split(",")[0]
    t4 = good.read_text().splitlines()[7].split(",")[0]
    cases = {
        "time": (_corrupt(good, tmp_path / "t.csv", 8, t5 + ",", t4 + ","),
                 "column 't', row 5", "expected increasing time"),
        "unit": (_corrupt(good, tmp_path / "u.csv", 2, "rad/s", "rpm"),
                 "column 'u_left': unit 'rpm'", "expected 'rad/s'"),
        "version": (_corrupt(good, tmp_path / "v.csv", 0, "log 1", "log 7"),
                    "log version '7'", "expected 1"),
    }
    for path, where, what in cases.values():
        with pytest.raises(LogError):
            read_csv(path)
        assert main(["estimate", str(path), "--model", "pset-trial-5",
                     "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and str(path) in err
        assert where in err and what in err, err
        assert not (tmp_path / "o").exists()


def test_log_model_mismatch(pset_log, tmp_path: Path,  # type: ignore[no-untyped-def]
                            capsys: pytest.CaptureFixture[str]) -> None:
    good = write_csv(pset_log, tmp_path / "good.csv")
    assert main(["estimate", str(good), "--model", "paper-straight-ukf",
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "mode=kinematic, expected the model paper-straight-ukf's mode=dynamic" in err


def test_record_is_budgeted_and_needs_estimation(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "l.csv"
    assert main(["record", "pset-trial-5", "--set", "duration=1e9", "--out", str(out)]) == 2
    assert "--no-budget" in capsys.readouterr().err
    assert main(["record", "paper-straight", "--out", str(out)]) == 2
    assert "'estimation.enabled' = false" in capsys.readouterr().err
    assert not out.exists()


def _poisoned(log, cells):  # type: ignore[no-untyped-def]
    """A copy of ``log`` with readings[kind][row, col] = value for each (kind, row, col, value),
    each on a row where that reading was taken."""
    import copy

    out = copy.deepcopy(log)
    for kind, n, col, value in cells:
        rows = np.flatnonzero(np.isfinite(out.readings[kind][:, col]))
        out.readings[kind][rows[n], col] = value
    return out


def test_unphysical_readings_are_counted_skips_with_one_warning_per_column(
        pset_log, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """A range < 0, a range of 1e308, an infinite range and a heading outside [−π, π]: each
    is set to NaN (not read), counted per column in ``log.skipped``, one LogWarning per column
    naming the file, the column and the count; every other cell is the file's."""
    from diffdrive.logs.format import LogWarning

    bad = _poisoned(pset_log, [("ranges", 2, 0, -1.0), ("ranges", 5, 0, 1e308),
                               ("ranges", 3, 1, 123.25), ("heading", 1, 0, 4.0)])
    path = write_csv(bad, tmp_path / "bad.csv")  # then 'inf', which write_csv never writes
    path.write_text(path.read_text().replace("123.25", "inf"))
    with pytest.warns(LogWarning) as caught:
        back = read_csv(path)
    lines = sorted(str(w.message) for w in caught)
    assert len(lines) == 3, lines
    assert lines[0].startswith(f"{path}: column 'heading.theta': 1 reading skipped")
    assert "expected an angle within [−π, π]" in lines[0]
    assert lines[1].startswith(f"{path}: column 'ranges.0': 2 readings skipped")
    assert lines[2].startswith(f"{path}: column 'ranges.1': 1 reading skipped")
    assert back.skipped == {"ranges.0": 2, "ranges.1": 1, "heading.theta": 1}
    for kind, z in pset_log.readings.items():
        moved = ~np.isnan(z) & np.isnan(back.readings[kind])
        assert moved.sum() == {"ranges": 3, "heading": 1}[kind]
        same = ~moved
        np.testing.assert_array_equal(back.readings[kind][same], z[same])


def test_clean_logs_skip_nothing(pset_log, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """A recorded log's angles are within [−π, π] to the last ulp and its ranges ≥ 0."""
    import warnings

    from diffdrive.logs.format import LogWarning

    with warnings.catch_warnings():
        warnings.simplefilter("error", LogWarning)
        assert read_csv(write_csv(pset_log, tmp_path / "a.csv")).skipped == {}


def test_from_arrays_screens_without_touching_the_callers_array() -> None:
    from diffdrive.logs import from_arrays
    from diffdrive.logs.format import LogWarning

    z = np.array([[0.1, 0.0, 0.0], [np.nan] * 3, [0.2, 1e7, 0.0]])
    given = z.copy()
    with pytest.warns(LogWarning, match=r"column 'pose.y': 1 reading skipped"):
        log = from_arrays([0.0, 0.1, 0.2], [[0.1, 0.0]] * 3, {"pose": z})
    np.testing.assert_array_equal(z, given)
    assert np.isnan(log.readings["pose"][2, 1]) and log.skipped == {"pose.y": 1}


def test_estimate_prints_the_skip_as_one_line(pset_log, tmp_path: Path,  # type: ignore[no-untyped-def]
                                             capsys: pytest.CaptureFixture[str]) -> None:
    path = write_csv(_poisoned(pset_log, [("ranges", 2, 0, -1.0)]), tmp_path / "neg.csv")
    assert main(["estimate", str(path), "--model", "pset-trial-5", "--set", "duration=3.0",
                 "--no-figures", "--out", str(tmp_path / "e")]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"diffdrive: warning: {path}: column 'ranges.0': 1 reading skipped (first on "
                   "row 3: -1.0; expected a range 0 … 1e+06 m); a skipped reading is read as "
                   "not sampled (docs/logs.md, Readings)"]
    import json

    doc = json.loads((tmp_path / "e" / "summary.json").read_text())
    assert doc["skipped_readings"] == {"ranges.0": 1}


def test_estimate_refuses_outputs_that_are_not_finite(pset_log, tmp_path: Path,  # type: ignore[no-untyped-def]
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    """A truth x of 1e308 m is finite, so the reader takes it (truth is not a reading); the
    RMSE overflows: one line, exit 2, no results folder."""
    import copy

    bad = copy.deepcopy(pset_log)
    bad.truth[3, 0] = 1e308
    path = write_csv(bad, tmp_path / "far.csv")
    assert main(["estimate", str(path), "--model", "pset-trial-5", "--set", "duration=3.0",
                 "--no-figures", "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is not finite (filter RMSE inf, smoother RMSE inf" in err[0], err
    assert err[0].startswith(f"diffdrive: error: {path}: the estimate with the model")
    assert not (tmp_path / "e").exists()
