"""write_report: self-contained, complete, escaped, and robust to bad input."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from diffdrive import __version__
from diffdrive.report import write_report, writer
from diffdrive.report.fmt import (
    caption_from_name,
    display_unit,
    fmt_p,
    fmt_quantity,
    fmt_value,
    quantity,
    toml_like,
)
from tests.report.fakes import count_figures, make_run, make_study, png

DATA_PNG = "data:image/png;base64"
# Any attribute that makes the browser fetch: src, href, srcset, poster, data, action, and
# url(...) in CSS.
_EXTERNAL = re.compile(r"""(?:\b(?:src|href|srcset|poster|data|action)\s*=\s*["']?\s*"""
                       r"""(?:https?:)?//)|url\(\s*["']?\s*(?:https?:)?//""", re.IGNORECASE)


def distinct_images(page: str, kind: str = "png") -> int:
    """Images embedded, each counted once (a key figure at the top repeats one below)."""
    return len(set(re.findall(rf'src="(data:image/{kind};base64,[^"]+)"', page)))


def _page(folder: Path, **kw: str) -> str:
    out = write_report(folder, **kw)
    assert out == folder / "report.html"
    assert out.is_file()
    return out.read_text(encoding="utf-8")


def test_run_report_embeds_every_figure_and_metric(tmp_path: Path) -> None:
    run = make_run(tmp_path / "run")
    page = _page(run)
    assert distinct_images(page) == count_figures(run) == 2
    # human labels, each value in its unit: mm for small lengths, m above a metre
    for text in (">RMS position error<", ">12.3 mm<", ">peak position error<", ">1.23 m<",
                 ">3.20e−04 mm<", ">2000<", ">peak wheel torque<", ">12.5 N m<",
                 ">settling time<", ">–<"):
        assert text in page, text
    assert "rmse_position_error_m" not in page and "0.0123456789" not in page
    assert '<span class="badge ok">status: ok</span>' in page
    assert "<title>run / circle-demo</title>" in page
    # the one finding of a run, read from metrics.json, at the top
    assert page.index('id="findings"') < page.index("<figure")
    assert "One run: status ok, final position error 3.20e−04 mm" in page
    # the scenario echoed as TOML-like text, inside a collapsed block
    assert "[controller.gains]" in page and "[[sensors]]" in page and "half_track = 0.2" in page
    assert "Trajectory: 21 samples × 7 channels" in page
    # captions from the file names
    assert "Position error" in page and "Path" in page
    assert f"diffdrive {__version__}" in page and "Generated " in page


def test_tables_are_collapsed_and_figures_are_not(tmp_path: Path) -> None:
    page = _page(make_study(tmp_path / "study"))
    assert "<table" in page
    # every table of these folders sits inside a closed <details>; no figure does
    for m in re.finditer(r"<table", page):
        before = page[: m.start()]
        assert before.rfind("<details>") > before.rfind("</details>")
    for m in re.finditer(r"<figure", page):
        before = page[: m.start()]
        assert before.rfind("<details") <= before.rfind("</details>")


def test_image_sizes_come_from_pillow(tmp_path: Path) -> None:
    from PIL import Image

    run = make_run(tmp_path / "run", figures=())
    (run / "figures").mkdir()
    Image.new("RGB", (123, 45), "red").save(run / "figures" / "wide.jpg")
    Image.new("RGB", (17, 29), "blue").save(run / "figures" / "tall.png")
    page = _page(run)
    assert 'width="123" height="45"' in page and 'width="17" height="29"' in page
    assert "data:image/jpeg;base64" in page


def test_study_report_has_sections_and_tables(tmp_path: Path) -> None:
    study = make_study(tmp_path / "study")
    page = _page(study)
    assert distinct_images(page) == count_figures(study) == 3
    # every sub-folder is a section, and the contents line links to the top ones
    for title in ("paper", "pset-trials", "pset-trials / trial-1"):
        assert f"<h2>{title}</h2>" in page
    ids = set(re.findall(r'\bid="([^"]+)"', page))
    links = re.findall(r'href="#([^"]+)"', page)
    assert len(links) >= 2 and set(links) <= ids
    # summary.json: a metric per row in its own unit, statistics as columns, p95 with its
    # run count
    assert "<th>p95 (of 120 runs)</th>" in page
    assert '<th>RMS position error</th><td>mm</td><td class="num">45.7</td>' in page
    assert '<th>peak position error</th><td>m</td><td class="num">1.5</td>' in page
    # the finding of a Monte Carlo folder, with its p95 and run count
    assert ("120 runs, 2 failed: final position error 3.1 mm on average, 4.9 mm at p95 "
            "(of 120 runs).") in page
    # Markdown is not parsed: table.md is listed, not rendered
    assert "Monte Carlo summary" not in page and "table.md" in page
    # runs.csv is long: its first 50 rows only, with a note; a column in one unit
    assert "runs.csv: showing the first 50 of 120 rows" in page
    assert "<th>RMS position error [mm]</th>" in page and ">14.9<" in page


def test_malformed_files_become_notes(tmp_path: Path) -> None:
    run = make_run(tmp_path / "run")
    (run / "metrics.json").write_text("{not json")
    (run / "scenario.json").write_text("[1, 2, 3]")
    (run / "figures" / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    (run / "figures" / "not-an-image.png").write_text("hello")
    (run / "trajectory.csv").write_text("t,x\n0,1\n1,abc\n")
    (run / "table.csv").write_bytes(b"\xff\xfe not utf-8")
    (run / "extra.csv").write_text("")
    sub = run / "sub"
    sub.mkdir()
    (sub / "summary.json").write_text('{"a": ')
    page = _page(run)
    assert "metrics.json is not valid JSON" in page
    assert "scenario.json is not a JSON object" in page
    assert "broken.png could not be embedded" in page
    assert "not-an-image.png could not be embedded" in page
    assert "trajectory.csv: row 2 is not numbers" in page
    assert "table.csv could not be shown" in page
    assert "extra.csv is empty" in page
    assert "summary.json is not valid JSON" in page
    assert page.count('class="note warn"') >= 8
    # the good figures are still there
    assert distinct_images(page) == 2


def test_text_is_escaped(tmp_path: Path) -> None:
    run = make_run(tmp_path / "run")
    evil = "<script>alert(1)</script>"
    (run / "metrics.json").write_text(json.dumps({"status": evil, evil: 1.0,
                                                  "note": '"><img src=x onerror=alert(1)>'}))
    png(run / "figures" / "<b>bold</b>.png", "x")
    page = _page(run, title=evil)
    assert "<script>" not in page
    assert "<img src=x" not in page and "<b>" not in page
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in page


def test_title_argument_and_default(tmp_path: Path) -> None:
    run = make_run(tmp_path / "run")
    assert "<title>My study</title>" in _page(run, title="My study")
    plain = tmp_path / "plain"
    plain.mkdir()
    (plain / "summary.json").write_text('{"x": 1}')
    assert "<title>plain</title>" in _page(plain)


def test_animation_is_embedded(tmp_path: Path) -> None:
    from PIL import Image

    run = make_run(tmp_path / "run")
    frames = [Image.new("RGB", (40, 30), c) for c in ("red", "blue")]
    frames[0].save(run / "animation.gif", save_all=True, append_images=frames[1:])
    page = _page(run)
    assert page.count("data:image/gif;base64") == 1
    assert distinct_images(page) == 2
    assert 'alt="Animation"' in page


def test_depth_is_limited(tmp_path: Path) -> None:
    root = tmp_path / "root"
    deep = root / "a" / "b" / "c" / "d"
    make_run(deep, figures=("deep",))
    make_run(root / "a" / "b" / "c", figures=("c",))
    page = _page(root)
    assert "<h2>a / b / c</h2>" in page
    assert "<h2>a / b / c / d</h2>" not in page
    assert "deeper than 3 levels not shown: d" in page
    assert distinct_images(page) == 1


def test_missing_folder_raises(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        write_report(tmp_path / "nope")
    f = tmp_path / "file.txt"
    f.write_text("x")
    with pytest.raises(FileNotFoundError):
        write_report(f)


@pytest.mark.parametrize(("where", "error"), [("fsync", KeyboardInterrupt),
                                               ("replace", OSError)])
def test_write_is_atomic_and_rewrites(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                      where: str, error: type[BaseException]) -> None:
    run = make_run(tmp_path / "run")
    first = _page(run, title="first")
    files = sorted(p.name for p in run.iterdir())
    assert files == ["figures", "metrics.json", "report.html", "scenario.json",
                     "trajectory.csv"]

    def interrupt(*args: object) -> None:  # after the new page is in the temporary file
        raise error("interrupted")

    with monkeypatch.context() as m:
        m.setattr(writer.os, where, interrupt)
        with pytest.raises(error):
            write_report(run, title="second")
    # the old report is intact and no temporary is left
    assert (run / "report.html").read_text(encoding="utf-8") == first
    assert sorted(p.name for p in run.iterdir()) == files
    # uninterrupted, it rewrites; and it does not report itself
    second = _page(run, title="second")
    assert "second" in second and second != first
    assert distinct_images(second) == distinct_images(first)
    assert sorted(p.name for p in run.iterdir()) == files


def test_empty_folder_gives_a_page(tmp_path: Path) -> None:
    page = _page(tmp_path)
    assert "nothing to show in this folder" in page


def test_formatting() -> None:
    assert fmt_value(0.0123456789) == "0.0123"
    assert fmt_value(123456.0) == "123 456"
    assert fmt_value(-2.5e-5) == "−2.50e−05"
    assert fmt_value(2000) == "2000"
    assert fmt_value(True) == "yes"
    assert fmt_value(None) == "–"
    assert fmt_value(float("nan")) == "–"
    assert fmt_value("diverged") == "diverged"
    assert fmt_value([1, 2.345678]) == "[1, 2.35]"
    # by meaning: lengths under a metre in mm, the rest in their unit
    assert fmt_quantity(0.0142, "m") == "14.2 mm"
    assert fmt_quantity(2.5, "m") == "2.5 m"
    assert fmt_quantity(1.1777, "m/s") == "1.18 m/s"
    assert fmt_p(1.7e-15) == "< 0.001" and fmt_p(0.3882) == "0.39"
    assert display_unit("m", [0.2, 0.9]) == ("mm", 1e3)
    assert display_unit("m", [0.2, 1.9]) == ("m", 1.0)
    assert quantity("final_position_error_m").label == "final position error"
    assert quantity("mystery_time_s").unit == "s"
    assert caption_from_name("position_error-envelope") == "Position error envelope"
    text = toml_like({"name": "x", "a": {"b": 1.5, "c": {"d": [1, 2]}},
                      "s": [{"k": "gps"}], "odd key": None})
    assert text.splitlines() == ['name = "x"', '"odd key" = null', "", "[a]", "b = 1.5", "",
                                 "[a.c]", "d = [1, 2]", "", "[[s]]", 'k = "gps"']


def test_a_monte_carlo_counts_its_runs_by_the_fault_found(tmp_path: Path) -> None:
    """summary.json's categories (the fault detector's codes counted by label) become a
    table: the metric's label, each label and its runs."""
    mc = tmp_path / "mc"
    mc.mkdir()
    stats = {"mean": 4.045, "std": 0.005, "p5": 4.04, "p50": 4.04, "p95": 4.05, "max": 4.05}
    (mc / "summary.json").write_text(json.dumps({
        "runs": 20, "failed": 0, "scenario": "stuck", "metrics": {
            "fault_detection_time_s": stats},
        "categories": {"fault_class": {"left wheel stuck": 3, "right wheel stuck": 17}}}))
    page = _page(mc)
    assert "Runs by category" in page and ">fault detected at<" in page
    for text in (">fault found<", ">right wheel stuck<", ">17<", ">left wheel stuck<", ">3<"):
        assert text in page, text
