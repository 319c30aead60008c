"""write_report: self-contained, complete, escaped, and robust to bad input."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from diffdrive import __version__
from diffdrive.report import write_report
from diffdrive.report.fmt import caption_from_name, cell_from_text, fmt_value, toml_like
from tests.report.fakes import RUN_METRICS, count_figures, make_run, make_study, png

DATA_PNG = "data:image/png;base64"
# Any attribute that makes the browser fetch: src, href, srcset, poster, data, action, and
# url(...) in CSS.
_EXTERNAL = re.compile(r"""(?:\b(?:src|href|srcset|poster|data|action)\s*=\s*["']?\s*"""
                       r"""(?:https?:)?//)|url\(\s*["']?\s*(?:https?:)?//""", re.IGNORECASE)


def _page(folder: Path, **kw: str) -> str:
    out = write_report(folder, **kw)
    assert out == folder / "report.html"
    assert out.is_file()
    return out.read_text(encoding="utf-8")


def test_run_report_embeds_every_figure_and_metric(tmp_path: Path) -> None:
    run = make_run(tmp_path / "run")
    page = _page(run)
    assert page.count(DATA_PNG) == count_figures(run) == 2
    for name in RUN_METRICS:
        assert f">{name}<" in page
    # 4 significant digits, integers exactly, status as it is, null as a dash
    for text in ("0.01235", "1.235", "3.2e-07", ">2000<", ">ok<", "12.5", "—"):
        assert text in page, text
    assert "0.0123456789" not in page
    assert "<title>run / circle-demo</title>" in page
    # the scenario echoed as TOML-like text
    assert "[controller.gains]" in page and "[[sensors]]" in page and "half_track = 0.2" in page
    assert "21 samples × 7 channels" in page
    # captions from the file names
    assert "Position error" in page and "Path" in page
    assert f"diffdrive {__version__}" in page and "Generated " in page


def test_report_fetches_nothing(tmp_path: Path) -> None:
    study = make_study(tmp_path / "study")
    page = _page(study)
    assert not _EXTERNAL.search(page)
    assert "http://" not in page and "https://" not in page
    assert "<link" not in page and "@import" not in page and "@font-face" not in page
    assert "Content-Security-Policy" in page and "default-src 'none'" in page
    for src in re.findall(r'<img[^>]*\bsrc="([^"]*)"', page):
        assert src.startswith("data:image/"), src[:60]


def test_study_report_has_sections_toc_and_tables(tmp_path: Path) -> None:
    study = make_study(tmp_path / "study")
    page = _page(study)
    assert page.count(DATA_PNG) == count_figures(study) == 3
    # every sub-folder is a section, and the table of contents links to each
    for title in ("paper", "pset-trials", "pset-trials / trial-1"):
        assert f"<h2>{title}</h2>" in page
    ids = set(re.findall(r'\bid="([^"]+)"', page))
    links = re.findall(r'href="#([^"]+)"', page)
    assert len(links) >= 10 and set(links) <= ids
    # summary.json: a metric per row, statistics as columns, 4 significant digits
    assert "<th>p95</th>" in page and "0.07778" in page and "0.04568" in page
    # table.md as an HTML table, not as Markdown text
    assert "|---|" not in page and "Monte Carlo summary" in page
    # runs.csv is long: its first 50 rows only, with a note
    assert "runs.csv: showing the first 50 of 120 rows" in page
    assert ">0.0149<" in page and ">0.015<" not in page


def test_malformed_files_become_notes(tmp_path: Path) -> None:
    run = make_run(tmp_path / "run")
    (run / "metrics.json").write_text("{not json")
    (run / "scenario.json").write_text("[1, 2, 3]")
    (run / "figures" / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    (run / "figures" / "not-an-image.png").write_text("hello")
    (run / "trajectory.csv").write_text("t,x\n0,1\n1,abc\n")
    (run / "table.md").write_bytes(b"\xff\xfe not utf-8")
    (run / "extra.csv").write_text("")
    sub = run / "sub"
    sub.mkdir()
    (sub / "summary.json").write_text('{"a": ')
    page = _page(run)
    assert "metrics.json is not valid JSON" in page
    assert "scenario.json is not a JSON object" in page
    assert "broken.png could not be embedded" in page
    assert "not-an-image.png could not be embedded" in page
    assert "trajectory.csv could not be shown" in page
    assert "table.md could not be shown" in page
    assert "extra.csv is empty" in page
    assert "summary.json is not valid JSON" in page
    assert page.count('class="note warn"') >= 8
    # the good figures are still there
    assert page.count(DATA_PNG) == 2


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
    assert page.count(DATA_PNG) == 2
    assert ">Animation<" in page


def test_depth_is_limited(tmp_path: Path) -> None:
    root = tmp_path / "root"
    deep = root / "a" / "b" / "c" / "d"
    make_run(deep, figures=("deep",))
    make_run(root / "a" / "b" / "c", figures=("c",))
    page = _page(root)
    assert "<h2>a / b / c</h2>" in page
    assert "<h2>a / b / c / d</h2>" not in page
    assert "deeper than 3 levels not shown: d" in page
    assert page.count(DATA_PNG) == 1


def test_missing_folder_raises(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        write_report(tmp_path / "nope")
    f = tmp_path / "file.txt"
    f.write_text("x")
    with pytest.raises(FileNotFoundError):
        write_report(f)


def test_write_is_atomic_and_rewrites(tmp_path: Path) -> None:
    run = make_run(tmp_path / "run")
    first = _page(run)
    # the report does not report itself, and leaves no temporary file behind
    second = _page(run)
    assert second.count(DATA_PNG) == first.count(DATA_PNG)
    assert sorted(p.name for p in run.iterdir()) == [
        "figures", "metrics.json", "report.html", "scenario.json", "trajectory.csv"]


def test_empty_folder_gives_a_page(tmp_path: Path) -> None:
    page = _page(tmp_path)
    assert "nothing to show in this folder" in page


def test_formatting() -> None:
    assert fmt_value(0.0123456789) == "0.01235"
    assert fmt_value(123456.0) == "1.235e+05"
    assert fmt_value(2000) == "2000"
    assert fmt_value(True) == "true"
    assert fmt_value(None) == "—"
    assert fmt_value(float("nan")) == "nan"
    assert fmt_value("diverged") == "diverged"
    assert fmt_value([1, 2.345678]) == "[1, 2.346]"
    assert cell_from_text("0.123456") == ("0.1235", True)
    assert cell_from_text("42") == ("42", True)
    assert cell_from_text("ok") == ("ok", False)
    assert caption_from_name("position_error-envelope") == "Position error envelope"
    text = toml_like({"name": "x", "a": {"b": 1.5, "c": {"d": [1, 2]}},
                      "s": [{"k": "gps"}], "odd key": None})
    assert text.splitlines() == ['name = "x"', '"odd key" = null', "", "[a]", "b = 1.5", "",
                                 "[a.c]", "d = [1, 2]", "", "[[s]]", 'k = "gps"']
