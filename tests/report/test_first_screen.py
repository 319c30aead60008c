"""The demo's report as a first-time reader meets it: the findings and a figure on the first
1400 × 900 px, no raw ``key=value`` label anywhere, and findings that follow the results."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from diffdrive.report import render_page
from tests.report.browser import SKIP_REASON, check_report_in_browser, find_chromium


def _ok(demo_folder: tuple[Path, object]) -> Path:
    out, p = demo_folder
    assert p.returncode == 0, p.stderr[-2000:]  # type: ignore[attr-defined]
    return out


@pytest.mark.slow
def test_first_screen_shows_the_findings_and_a_figure(demo_folder, tmp_path):
    if find_chromium() is None:
        if os.environ.get("DIFFDRIVE_REQUIRE_BROWSER") == "1":
            pytest.fail(SKIP_REASON)
        pytest.skip(SKIP_REASON)
    out = _ok(demo_folder)
    report = out / "report.html"
    assert report.stat().st_size < 5 * 2**20
    r = check_report_in_browser(report, workdir=tmp_path / "browser", window=(1400, 900))
    assert r["console_errors"] == [] and r["external_requests"] == []
    first = r["first_screen"]
    assert first["viewport"] == [1400, 900]
    assert first["findings"] and first["findings_items"] >= 3, first
    assert first["findings_bottom"] < 900, first  # the whole block, not its first line
    assert first["figures"] >= 1, first
    assert r["raw_labels"] == [], r["raw_labels"]
    assert r["raw_labels_open"] == [], r["raw_labels_open"]
    assert r["screenshot_nonblank"]


@pytest.mark.slow
def test_the_check_sees_raw_labels_and_a_missing_findings_block(demo_folder, tmp_path):
    """Not vacuous: a key=value label, or findings pushed below the fold, are caught."""
    if find_chromium() is None:
        pytest.skip(SKIP_REASON)
    page = (_ok(demo_folder) / "report.html").read_text(encoding="utf-8")
    bad = tmp_path / "bad.html"
    bad.write_text(page.replace('<section id="findings"', '<div style="height:2000px">'
                                "kinematic=bioinspired</div><section id=\"findings\"", 1),
                   encoding="utf-8")
    r = check_report_in_browser(bad, workdir=tmp_path / "browser", window=(1400, 900))
    assert r["raw_labels"] == ["kinematic=bioinspired"]
    assert not r["first_screen"]["findings"] and r["first_screen"]["figures"] == 0


@pytest.mark.slow
def test_findings_come_from_the_results(demo_folder, tmp_path):
    """Change a number in a summary.json: the finding's number and verdict follow."""
    src = _ok(demo_folder)
    demo = tmp_path / "demo"
    shutil.copytree(src, demo)
    before = render_page(demo)
    s_path = demo / "pset-trials" / "summary.json"
    s = json.loads(s_path.read_text())
    worst = s["headline"]["ukf_max_position_error_after_1s_m"]
    shown = f"under {worst * 1e3:.3g} mm from t = 1 s on"
    assert shown in before
    s["headline"]["ukf_max_position_error_after_1s_m"] = 0.0311
    s_path.write_text(json.dumps(s))
    sj_path = demo / "speed-jump" / "summary.json"
    sj = json.loads(sj_path.read_text())
    sj["laws"]["bioinspired"]["max_abs_v_cmd"][-1] = 7.5  # over B + v_d = 4 m/s
    sj_path.write_text(json.dumps(sj))
    after = render_page(demo)
    assert shown not in after and "under 31.1 mm from t = 1 s on" in after
    assert "stays at 7.5 m/s or less" in after

    def verdicts(page: str) -> list[str]:
        import re
        return re.findall(r'<span class="verdict (\w+|—)">', page)

    assert verdicts(before).count("fail") == 0
    assert verdicts(after).count("fail") == 2  # the pset claim and the speed-jump bound
