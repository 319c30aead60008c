"""Smoke test of ``python -m benchmarks.run --quick``: it runs, writes sane JSON, prints verdicts.

No timing assertions: the benchmark measures, it does not assert.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("filterpy")

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, dict[str, Any]]:
    out = tmp_path_factory.mktemp("bench") / "results.json"
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks.run", "--quick", "--json", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=300, check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout, json.loads(out.read_text())


def _positive(x: Any) -> bool:
    return isinstance(x, int | float) and math.isfinite(x) and x > 0


def test_closed_loop_rows(quick_run: tuple[str, dict[str, Any]]) -> None:
    _, res = quick_run
    base = res["baseline"]["us_per_robot_step"]
    assert _positive(base)
    rows = res["closed_loop"]
    assert {r["n"] for r in rows} == {1, 100, 1000}
    assert "numpy" in {r["engine"] for r in rows}
    for r in rows:
        if "error" in r:  # an engine that is still missing is reported, not fatal
            assert r["engine"] != "numpy", r["error"]
            continue
        for key in ("us_per_robot_step", "robot_steps_per_s", "speedup", "steps",
                    "rss_peak_mb", "tracemalloc_peak_mb"):
            assert _positive(r[key]), (key, r)
        us = r["median_s"] / (r["n"] * r["steps"]) * 1e6
        assert r["us_per_robot_step"] == pytest.approx(us, rel=1e-9)
        assert r["speedup"] == pytest.approx(base / r["us_per_robot_step"], rel=1e-9)
        assert r["robot_steps_per_s"] == pytest.approx(1e6 / us, rel=1e-9)


def test_other_sections(quick_run: tuple[str, dict[str, Any]]) -> None:
    _, res = quick_run
    ukf = res["ukf_alone"]
    assert _positive(ukf["filterpy_us"])
    for r in ukf["rows"]:
        assert _positive(r["us_per_filter_step"])
        assert r["ratio"] == pytest.approx(ukf["filterpy_us"] / r["us_per_filter_step"])
    for section in ("latency", "memory"):
        ok = [r for r in res[section] if "error" not in r]
        assert ok, res[section]
        assert all(_positive(r["median_s"]) for r in ok)
    assert all(_positive(r["rss_peak_bytes"]) for r in res["memory"] if "error" not in r)
    assert res["machine"]["cpu"] and res["date"] and res["command"]


def test_verdict_lines(quick_run: tuple[str, dict[str, Any]]) -> None:
    text, res = quick_run
    lines = [ln for ln in text.splitlines() if ln.startswith("VERDICT ")]
    for target in ("closed-loop [numpy]", "single run [numpy]", "memory [numpy]",
                   "UKF alone"):
        assert any(ln.startswith(f"VERDICT {target}:") for ln in lines), target
    assert all(ln.endswith(("-> PASS", "-> FAIL")) for ln in lines)
    assert [v["text"] for v in res["verdicts"]] == lines
    assert "us/robot-step" in text and "x FilterPy" in text
