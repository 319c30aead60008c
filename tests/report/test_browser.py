"""The report in a real headless browser: no errors, every image decoded and shown, a page
that draws. Skips, loudly, where there is no Chromium; fails instead when
DIFFDRIVE_REQUIRE_BROWSER=1.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from diffdrive.report import write_report
from diffdrive.viz.animation import animate
from tests.report.browser import SKIP_REASON, check_report_in_browser, find_chromium
from tests.report.fakes import count_figures, make_run, make_study


@pytest.fixture(scope="module")
def chromium() -> str:
    found = find_chromium()
    if found is None:
        if os.environ.get("DIFFDRIVE_REQUIRE_BROWSER") == "1":
            pytest.fail(SKIP_REASON)
        pytest.skip(SKIP_REASON)
    return found


def _assert_renders(result: dict[str, object], n_images: int) -> None:
    assert result["console_errors"] == [], result["console_errors"]
    assert result["external_requests"] == []
    assert result["images_total"] == n_images
    assert result["images_loaded"] == n_images
    assert result["images_visible"] == n_images
    assert result["screenshot_nonblank"], result["screenshot_path"]
    assert Path(str(result["screenshot_path"])).stat().st_size > 1000


def test_run_report_renders(chromium: str, tmp_path: Path) -> None:
    run = make_run(tmp_path / "run")
    t = np.linspace(0.0, 4.0, 80)
    animate({"t": t, "x": np.cos(t), "y": np.sin(t), "theta": t + np.pi / 2,
             "x_ref": np.cos(t), "y_ref": np.sin(t)}, run / "animation.gif", half_track=0.1,
            max_frames=10)
    result = check_report_in_browser(write_report(run), workdir=tmp_path / "browser")
    # the figures and the animation; the key figure (path.png) moves to the top, not repeated
    _assert_renders(result, count_figures(run) + 1)
    assert result["title"] == "run / circle-demo"


def test_study_report_renders(chromium: str, tmp_path: Path) -> None:
    study = make_study(tmp_path / "study")
    (study / "paper" / "metrics.json").write_text("{broken")  # a note, still a clean page
    result = check_report_in_browser(write_report(study), workdir=tmp_path / "browser")
    _assert_renders(result, count_figures(study))  # the key figure moves up, not repeated
    assert int(str(result["body_text_length"])) > 500


def test_the_check_sees_a_broken_page(chromium: str, tmp_path: Path) -> None:
    """The harness is not vacuous: a missing file, an external image (refused by the
    report's CSP) and a script error are all caught."""
    run = make_run(tmp_path / "run")
    page = write_report(run).read_text(encoding="utf-8")
    bad = tmp_path / "bad.html"
    bad.write_text(page.replace(
        "</main>", '<img src="figures/path.png"><img src="https://example.invalid/x.png">'
                   "<script>undefinedFunction();</script></main>"))
    result = check_report_in_browser(bad, workdir=tmp_path / "browser")
    errors = "\n".join(map(str, result["console_errors"]))
    assert result["images_total"] == 4 and result["images_loaded"] == 2
    assert "figures/path.png" in errors          # a relative file does not travel
    assert "example.invalid" in errors           # an external fetch is refused
    assert "undefinedFunction" in errors         # an uncaught exception
