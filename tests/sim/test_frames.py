"""Result.to_dataframe and Result.metrics_frame: the same numbers as the Result's arrays, and one
clear line when pandas is missing."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from diffdrive.scenario import load_scenario
from diffdrive.sim.engine import simulate

pd = pytest.importorskip("pandas")


@pytest.fixture(scope="module")
def res():
    s = load_scenario("paper-straight-ukf", ["duration=0.5", "arena.width=20",
                                             "arena.height=20"])
    # three members, keeping two of them in a different order; member 2 starts outside the
    # walls, so it stops at once, has a stop reason and no settling time
    r = simulate(s, seeds=[4, 5, 6], keep=[2, 0],
                 initial_poses=np.array([[0.0, 3.0, 0.0], [0.0, 3.5, 0.0], [50.0, 3.2, 0.1]]))
    assert r.reasons[2] and np.isnan(r.metrics["settling_time_s"][2])
    return r


def test_long_frame_is_the_kept_trajectories(res):
    df = res.to_dataframe()
    rows = res.scenario.steps + 1
    assert len(df) == rows * 2 and list(df.columns[:2]) == ["member", "step"]
    assert list(df.columns[2:]) == list(res.trajectories)
    for j, m in enumerate([2, 0]):
        part = df[df["member"] == m]
        np.testing.assert_array_equal(part["step"], np.arange(rows))
        for c, v in res.member_trajectory(m).items():
            np.testing.assert_array_equal(part[c].to_numpy(), v, err_msg=c)
        np.testing.assert_array_equal(part["x"], res.trajectories["x"][:, j])


def test_wide_frame_is_indexed_by_time_with_channel_member_columns(res):
    df = res.to_dataframe("wide")
    np.testing.assert_array_equal(df.index.to_numpy(), res.trajectories["t"][:, 0])
    assert df.columns.names == ["channel", "member"]
    np.testing.assert_array_equal(df["y"][0].to_numpy(), res.member_trajectory(0)["y"])
    np.testing.assert_array_equal(df[("nees", 2)].to_numpy(), res.member_trajectory(2)["nees"])
    assert "t" not in df.columns.get_level_values("channel")
    with pytest.raises(ValueError, match="'long' or 'wide'"):
        res.to_dataframe("tall")


def test_metrics_frame_is_member_metrics(res):
    df = res.metrics_frame()
    assert df.index.name == "member" and len(df) == res.n
    assert list(df.columns[:3]) == ["seed", "status", "stop_reason"]
    for i in range(res.n):
        m = res.member_metrics(i)
        assert df.loc[i, "seed"] == res.seeds[i] and df.loc[i, "status"] == m["status"]
        assert df.loc[i, "stop_reason"] == m.get("stop_reason", "")
        for k in res.metrics:
            if m[k] is None:  # does not exist: NaN in the frame, null in metrics.json
                assert np.isnan(df.loc[i, k]), k
            else:
                assert df.loc[i, k] == m[k], k


def test_missing_pandas_is_one_clear_line(res, monkeypatch):
    monkeypatch.setitem(sys.modules, "pandas", None)  # import pandas now raises ImportError
    for call in (res.to_dataframe, res.metrics_frame):
        with pytest.raises(ImportError, match=r"needs pandas.*pip install 'diffdrive\[pandas\]'"):
            call()
