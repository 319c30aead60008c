"""compare's paired differences, checked by hand from the two runs.csv files it writes."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from diffdrive.cli import main


def _column(path: Path, name: str) -> np.ndarray:
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    return np.array([float(r[name]) if r[name] else np.nan for r in rows])


@pytest.fixture(scope="module")
def bio_vs_backstepping(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """The issue's comparison as it stands: paper-straight-ukf, 50 runs (about 3 s)."""
    out = tmp_path_factory.mktemp("cmp") / "cmp"
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["compare", "paper-straight-ukf", "--vary",
                     "controller.kinematic=bioinspired,backstepping", "--baseline",
                     "backstepping", "--runs", "50", "--out", str(out), "--quiet",
                     "--json"]) == 0
    return out, json.loads(buf.getvalue())


def test_paired_difference_equals_a_hand_computation_from_runs_csv(bio_vs_backstepping):
    out, doc = bio_vs_backstepping
    bio = out / "variants" / "kinematic-bioinspired" / "runs.csv"
    bst = out / "variants" / "kinematic-backstepping" / "runs.csv"
    assert _column(bio, "seed").tolist() == _column(bst, "seed").tolist()  # paired by seed
    assert doc["baseline"] == "backstepping"
    rows = {r["metric"]: r for r in doc["paired"]["rows"]}
    assert {r["variant"] for r in doc["paired"]["rows"]} == {"bioinspired"}
    for metric in ("rmse_position_error_m", "max_abs_v_cmd", "final_position_error_m"):
        d = _column(bio, metric) - _column(bst, metric)
        n = len(d)
        assert n == 50
        mean = sum(d) / n
        sd = math.sqrt(sum((x - mean) ** 2 for x in d) / (n - 1))
        half = stats.t.ppf(0.975, n - 1) * sd / math.sqrt(n)  # 2.0096 in printed tables
        r = rows[metric]
        # --json gives numbers, not strings
        assert isinstance(r["mean_diff"], float) and isinstance(r["wins"], int)
        assert r["n"] == 50
        assert r["mean_diff"] == pytest.approx(mean, rel=1e-12, abs=1e-15)
        assert r["ci95"] == pytest.approx([mean - half, mean + half], rel=1e-9, abs=1e-15)
        assert r["wins"] == sum(x < 0 for x in d) and r["losses"] == sum(x > 0 for x in d)
        assert r["p_value"] == pytest.approx(stats.wilcoxon(d[d != 0]).pvalue, rel=1e-9)
    # what the comparison says: the bioinspired law's peak speed is lower in every run
    assert rows["max_abs_v_cmd"]["wins"] == 50 and rows["max_abs_v_cmd"]["ci95"][1] < 0
    # paired.csv holds the same numbers
    with (out / "paired.csv").open(newline="") as fh:
        csv_rows = {r["metric"]: r for r in csv.DictReader(fh)}
    assert float(csv_rows["max_abs_v_cmd"]["mean_diff"]) == rows["max_abs_v_cmd"]["mean_diff"]


def test_paired_ci_is_narrower_than_the_unpaired_one(bio_vs_backstepping):
    """Paired runs share seeds: the run-to-run spread cancels in the differences."""
    out, doc = bio_vs_backstepping
    bio = _column(out / "variants" / "kinematic-bioinspired" / "runs.csv",
                  "final_position_error_m")
    bst = _column(out / "variants" / "kinematic-backstepping" / "runs.csv",
                  "final_position_error_m")
    r = next(r for r in doc["paired"]["rows"] if r["metric"] == "final_position_error_m")
    welch = stats.ttest_ind(bio, bst, equal_var=False).confidence_interval(0.95)
    assert r["ci95_unpaired"] == pytest.approx([welch.low, welch.high], rel=1e-9)
    paired_width = r["ci95"][1] - r["ci95"][0]
    assert paired_width < 0.5 * (welch.high - welch.low)


def test_baseline_names_a_variant_or_exits_2(tmp_path, capsys):
    base = ["compare", "paper-straight", "--vary", "controller.kinematic=backstepping,bioinspired",
            "--runs", "2", "--set", "duration=0.5", "--quiet"]
    assert main([*base, "--baseline", "pid", "--out", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--baseline 'pid': no such variant" in err[0]
    assert "backstepping; bioinspired" in err[0]
    assert not (tmp_path / "bad").exists()
    # by KEY=VALUE, and the default (the first variant)
    assert main([*base, "--baseline", "controller.kinematic=bioinspired", "--json",
                 "--out", str(tmp_path / "a")]) == 0
    assert json.loads(capsys.readouterr().out)["baseline"] == "bioinspired"
    assert main([*base, "--json", "--out", str(tmp_path / "b")]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["baseline"] == "backstepping"
    assert [r["variant"] for r in doc["paired"]["rows"]] == ["bioinspired"] * 6


def test_the_report_shows_the_paired_table_first(bio_vs_backstepping):
    out, doc = bio_vs_backstepping
    page = (out / "report.html").read_text(encoding="utf-8")
    paired = page.index("By how much: each variant minus backstepping")
    assert page.index('id="findings"') < paired < page.index("Side by side: mean")
    section = page[page.index('<section class="folder"'):]
    assert section.index("By how much") < section.index("<figure")
    assert section.index("By how much") < section.index("<details")
    # the numbers in the page are compare's, in their units
    r = next(r for r in doc["paired"]["rows"] if r["metric"] == "max_abs_v_cmd")
    assert f"<td class=\"num\">{r['mean_diff']:.3g}".replace("-", "−") in page
    assert "peak commanded speed [m/s]" in page and "50 / 0 / 0" in page
