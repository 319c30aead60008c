"""Landmark readings from arrays (diffdrive.logs.arrays): the slots of a row, the rows of one
time, the held inputs, against a plain loop written here."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from diffdrive.logs.arrays import LANDMARK_SLOTS, LANDMARKS, from_arrays, landmark_slots
from diffdrive.logs.format import LogError


def _readings() -> tuple[np.ndarray, np.ndarray]:
    """Readings out of time order: 3 at t = 1.0, 11 at t = 2.0 (more than a row), 1 at 0.5,
    1 at 0.25 (before the first input), 2 at 3.0 (an odometry time)."""
    g = np.random.default_rng(4)
    t = np.array([1.0] * 3 + [2.0] * 11 + [0.5, 0.25, 3.0, 3.0])
    g.shuffle(t)
    z = np.column_stack([np.arange(t.size) + 6.0, g.uniform(1, 8, t.size),
                         g.uniform(-0.6, 0.6, t.size)])
    return t, z


def _by_hand(t: np.ndarray, z: np.ndarray, slots: int) -> list[tuple[float, list[list[float]]]]:
    """(time, its readings in their given order) per row, rows in time order."""
    per: dict[float, list[list[float]]] = defaultdict(list)
    for ti, zi in zip(t.tolist(), z.tolist(), strict=True):
        per[ti].append(zi)
    rows = []
    for ti in sorted(per):
        rs = per[ti]
        for i in range(0, len(rs), slots):
            rows.append((ti, rs[i:i + slots]))
    return rows


def _unslot(row: np.ndarray) -> list[list[float]]:
    return [row[3 * s:3 * s + 3].tolist() for s in range(row.size // 3)
            if np.isfinite(row[3 * s])]


@pytest.mark.parametrize("slots", [LANDMARK_SLOTS, 2])
def test_landmark_slots_are_the_readings_of_each_time_in_order(slots: int) -> None:
    t, z = _readings()
    times, rows = landmark_slots(t, z, slots)
    want = _by_hand(t, z, slots)
    assert rows.shape == (len(want), 3 * slots)
    assert times.tolist() == [w[0] for w in want]
    for row, (_, rs) in zip(rows, want, strict=True):
        assert _unslot(row) == rs
        used = 3 * len(rs)
        assert np.isnan(row[used:]).all() and np.isfinite(row[:used]).all()


def test_landmark_slots_refuse_a_bad_shape_and_time() -> None:
    with pytest.raises(LogError, match="expected \\(times, 3\\)"):
        landmark_slots([1.0, 2.0], np.zeros((2, 2)))
    with pytest.raises(LogError, match="reading 1: time nan"):
        landmark_slots([1.0, np.nan], np.zeros((2, 3)))
    times, rows = landmark_slots(np.zeros(0), np.zeros((0, 3)))
    assert times.shape == (0,) and rows.shape == (0, 3 * LANDMARK_SLOTS)


def test_from_arrays_rows_inputs_and_readings() -> None:
    t_in = np.array([0.4, 1.0, 1.7, 3.0, 3.5])
    U = np.column_stack([np.arange(5) * 0.01, np.arange(5) * -0.1])
    t, z = _readings()
    tp, zp = np.array([0.9, 2.0]), np.array([[1.0, 2.0, 0.1], [3.0, 4.0, 0.2]])
    truth_calls = []

    def truth(tq: np.ndarray) -> np.ndarray:
        truth_calls.append(tq.copy())
        return np.column_stack([tq, -tq, 0.1 * tq])

    log = from_arrays(t_in, U, {LANDMARKS: (t, z), "pose": (tp, zp)}, truth=truth)
    # the rows, by hand: every time from the first input's on, a time of more than 8
    # landmark readings twice
    keep = t >= t_in[0]
    lm_rows = _by_hand(t[keep], z[keep], LANDMARK_SLOTS)
    n_at: dict[float, int] = defaultdict(int)
    for ti, _ in lm_rows:
        n_at[ti] += 1
    every = sorted(set(t_in.tolist()) | set(tp.tolist()) | set(t[keep].tolist()))
    want_t = [ti for ti in every for _ in range(max(1, n_at[ti]))]
    assert log.t.tolist() == want_t
    assert log.version == 2 and log.inputs_kind == "velocity"
    # each row's input: the last at or before it
    for k, tk in enumerate(log.t):
        j = max(i for i in range(t_in.size) if t_in[i] <= tk)
        assert log.inputs[k].tolist() == U[j].tolist()
    # landmark readings: the rows of their time, in order; nothing elsewhere
    lm = log.readings[LANDMARKS]
    got = [(float(log.t[k]), _unslot(lm[k])) for k in range(log.t.size) if _unslot(lm[k])]
    assert got == lm_rows
    assert int(np.isfinite(lm[:, ::3]).sum()) == int(keep.sum())
    # a pose fix on the first row of its time only
    pose = log.readings["pose"]
    for ti, zi in zip(tp, zp, strict=True):
        k = int(np.flatnonzero(log.t == ti)[0])
        assert pose[k].tolist() == zi.tolist()
    assert int(np.isfinite(pose[:, 0]).sum()) == 2
    # truth: the function at every row's time
    assert len(truth_calls) == 1 and np.array_equal(truth_calls[0], log.t)
    assert log.truth is not None and np.array_equal(log.truth[:, 1], -log.t)
    assert np.isnan(log.truth[:, 3:]).all()


def test_from_arrays_refuses_a_truth_function_of_the_wrong_shape() -> None:
    with pytest.raises(LogError, match="truth: shape \\(2, 2\\), expected \\(3, 3\\)"):
        from_arrays([0.0, 1.0], np.zeros((2, 2)), {"pose": ([0.5], [[0.0, 0.0, 0.0]])},
                    truth=lambda tq: np.zeros((2, 2)))


def test_a_landmark_log_round_trips_through_csv_and_parquet(tmp_path: Path) -> None:
    from diffdrive.logs import read, write

    t, z = _readings()
    log = from_arrays([0.4, 1.0, 1.7, 3.0, 3.5], np.ones((5, 2)), {LANDMARKS: (t, z)})
    assert log.readings[LANDMARKS].shape[1] == 3 * LANDMARK_SLOTS
    for name in ("l.csv", "l.parquet"):
        back = read(write(log, tmp_path / name))
        assert np.array_equal(back.t, log.t)
        assert np.array_equal(back.readings[LANDMARKS], log.readings[LANDMARKS],
                              equal_nan=True)


def _docs_example() -> str:
    """docs/logs.md's ten-line example of a user's own robot."""
    import re

    text = (Path(__file__).resolve().parents[2] / "docs" / "logs.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    mine = [b for b in blocks if "odom.txt" in b]
    assert len(mine) == 1
    return mine[0]


def test_the_docs_example_is_about_ten_lines() -> None:
    code = _docs_example()
    assert len([ln for ln in code.splitlines() if ln.strip()]) <= 10
    assert "from_arrays" in code and '"landmarks"' in code


def test_the_docs_example_runs_on_the_excerpt(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                              ) -> None:
    """The example on MRCLAM's files turned into its three text files: its log is the
    importer's, truth aside (the example's is np.interp on the unwrapped angle)."""
    from diffdrive.datasets import read_mrclam
    from diffdrive.datasets.mrclam_import import import_mrclam
    from diffdrive.logs import read

    ex = Path(__file__).resolve().parents[1] / "data" / "mrclam" / "MRCLAM_Dataset6_excerpt"
    rec = read_mrclam(ex, 1)
    np.savetxt(tmp_path / "odom.txt", np.column_stack([rec.t_odometry, rec.v, rec.omega]),
               fmt="%.17g")
    np.savetxt(tmp_path / "camera.txt", np.column_stack(
        [rec.t_meas, rec.landmark_id, rec.range, rec.bearing]), fmt="%.17g")
    np.savetxt(tmp_path / "mocap.txt", np.column_stack([rec.t_truth, rec.truth]), fmt="%.17g")
    monkeypatch.chdir(tmp_path)
    exec(compile(_docs_example(), "docs/logs.md", "exec"), {})
    log = read(tmp_path / "my_robot.parquet")
    imp = import_mrclam(ex, 1)
    assert np.array_equal(log.t, imp.log.t)
    assert np.array_equal(log.readings[LANDMARKS], imp.log.readings[LANDMARKS], equal_nan=True)
    assert log.truth is not None and imp.log.truth is not None
    np.testing.assert_allclose(log.truth[:, :2], imp.log.truth[:, :2], atol=1e-9)
