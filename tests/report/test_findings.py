"""The findings rules on hand-made summaries: the sentence follows the numbers."""

from __future__ import annotations

import json
from pathlib import Path

from diffdrive.report import render_page
from diffdrive.report.findings import collect


def _row(metric: str, d: float, lo: float, hi: float, wins: int) -> dict:
    return {"variant": "bioinspired", "metric": metric, "n": 50, "mean_diff": d,
            "ci95": [lo, hi], "wins": wins, "losses": 50 - wins, "ties": 0, "p_value": 0.39,
            "relative": 0.01, "ci95_unpaired": [lo * 10, hi * 10], "n_dropped": 0}


def test_compare_findings_say_by_how_much_or_no_clear_difference(tmp_path: Path) -> None:
    summary = {"scenario": "paper-straight-ukf", "baseline": "backstepping",
               "variants": {"backstepping": {"runs": 50}, "bioinspired": {"runs": 50}},
               "paired": {"baseline": "backstepping", "rows": [
                   _row("final_position_error_m", 2.1e-4, -1.9e-4, 6.1e-4, 23),
                   _row("max_abs_v_cmd", -1.384, -1.394, -1.375, 50)]}}
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    found, problems = collect(tmp_path)
    assert problems == []
    texts = [f.text for f in found]
    assert texts == [
        "bioinspired against backstepping: no clear difference in final position error: "
        "+0.21 mm on average (95 % CI −0.19 mm to 0.61 mm), lower in 23 of 50 paired runs, "
        "p 0.39 (Wilcoxon).",
        "bioinspired against backstepping: peak commanded speed lower by 1.38 m/s (95 % CI "
        "−1.39 m/s to −1.38 m/s), lower in 50 of 50 paired runs, p 0.39 (Wilcoxon)."]
    assert all(f.passed is None for f in found)  # no source claim to hold them against


def test_a_summary_missing_a_number_is_a_note(tmp_path: Path) -> None:
    (tmp_path / "summary.json").write_text(json.dumps({"study": "speed-jump", "laws": {}}))
    found, problems = collect(tmp_path)
    assert found == [] and len(problems) == 1 and "could not be read" in problems[0]
    assert "a finding could not be read" in render_page(tmp_path)


def _estimate_summary(nees: float, nis: float) -> dict:
    return {"log": "run.csv", "steps": 100, "rmse_position_filter_m": 0.005,
            "rmse_position_smoother_m": 0.0026, "nees_mean_filter": nees,
            "nees_band_95": [2.54, 3.50],
            "nis": {"heading": {"updates": 100, "mean": nis, "band_95": [0.74, 1.30]}}}


def test_estimate_findings_hold_nees_and_nis_against_their_bands(tmp_path: Path) -> None:
    (tmp_path / "summary.json").write_text(json.dumps(
        {"study": "estimate", **_estimate_summary(3.0, 2.0)}))
    found, problems = collect(tmp_path)
    assert not problems
    assert [f.passed for f in found] == [True, False]
    assert "mean NEES 3" in found[0].text and "heading NIS 2" in found[1].text


def test_fit_findings_flag_a_parameter_the_logs_do_not_bound(tmp_path: Path) -> None:
    params = {"a": {"start": 1.0, "value": 0.5, "ci95_low": 0.4, "ci95_high": 0.6},
              "b": {"start": 1.0, "value": 1e-7, "ci95_low": 1e-11, "ci95_high": 0.002}}
    (tmp_path / "summary.json").write_text(json.dumps({
        "study": "fit", "params": params, "interval_open": ["", "low"],
        "fitted_toml_values": {"a": 0.5, "b": 0.002},
        "after": [_estimate_summary(2.9, 1.0)]}))
    found, problems = collect(tmp_path)
    assert not problems
    assert [f.passed for f in found] == [None, False, True, True]
    assert "Not bounded below by these logs: fitted.toml takes 0.002, not the estimate" \
        in found[1].text
    assert found[2].source == "fitted_estimate.json"
