"""The drop-in benchmark runs, and its three forms of the filter agree (no timing checked)."""

from __future__ import annotations

from benchmarks.filterpy_dropin import run


def test_benchmark_runs_and_forms_agree():
    res = run(members=50, steps=5, loop_members=3)
    for name in ("KF", "UKF"):
        assert res[name]["max_diff_batched_vs_dropin"] < 1e-10
        assert res[name]["max_diff_dropin_vs_filterpy"] < 1e-10
        assert res[name]["batched_us"] > 0.0
