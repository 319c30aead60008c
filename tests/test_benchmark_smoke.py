"""Smoke test of ``python -m benchmarks.run --quick``: it runs, every row is measured, the JSON
is consistent, verdicts are printed; and the JAX baseline agrees with the engine.

No timing assertions: the benchmark measures, it does not assert. But a row that failed to
measure (an ``"error"`` anywhere in the results) fails the test.

The batch sizes of the sweeps are 1 and 100 (``--sizes``), not --quick's 1, 100 and 1000: a
third size is the same rows once more, and at N = 1000 JAX compiles its loop again for each
thread setting (about 5 s of the run's 25 s). The every-feature batch stays at --quick's
N = 1000 (``--sizes`` does not set it).
"""

from __future__ import annotations

import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

HAVE_JAX = importlib.util.find_spec("jax") is not None
SIZES = (1, 100)


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, dict[str, Any]]:
    pytest.importorskip("filterpy")
    out = tmp_path_factory.mktemp("bench") / "results.json"
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks.run", "--quick", "--sizes", ",".join(map(str, SIZES)),
         "--json", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=300, check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout, json.loads(out.read_text())


def _positive(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) and x > 0


def _errors(x: Any, path: str = "") -> list[str]:
    """Every ``"error"`` in the results, wherever it sits."""
    if isinstance(x, dict):
        own = [f"{path}: {x['error']}"] if "error" in x else []
        return own + [e for k, v in x.items() for e in _errors(v, f"{path}.{k}")]
    if isinstance(x, list):
        return [e for i, v in enumerate(x) for e in _errors(v, f"{path}[{i}]")]
    return []


@pytest.mark.slow
def test_no_row_failed(quick_run: tuple[str, dict[str, Any]]) -> None:
    text, res = quick_run
    assert res["quick"] is True and res["sizes"] == list(SIZES)
    errs = _errors({k: v for k, v in res.items() if k != "errors"})
    assert not errs, errs
    assert res["errors"] == []
    assert "ERROR " not in text and "FAILED" not in text


def _check_loop_rows(rows: list[dict[str, Any]], base: float, sizes: set[int]) -> None:
    assert {(r["n"], r["threads"]) for r in rows} == {(n, t) for n in sizes
                                                      for t in ("1", "all")}
    for r in rows:
        for key in ("us_per_robot_step", "speedup", "steps", "median_s", "cpu_over_wall"):
            assert _positive(r[key]), (key, r)
        us = r["median_s"] / (r["n"] * r["steps"]) * 1e6
        assert r["us_per_robot_step"] == pytest.approx(us, rel=1e-9)
        assert r["speedup"] == pytest.approx(base / r["us_per_robot_step"], rel=1e-9)
        assert r["members_ok"] == r["n"], r
        if r["threads"] == "1":
            assert r["numba_threads"] == 1


@pytest.mark.slow
def test_like_for_like_rows(quick_run: tuple[str, dict[str, Any]]) -> None:
    _, res = quick_run
    base = res["baseline"]["us_per_robot_step"]
    assert _positive(base)
    lf = res["like_for_like"]
    assert lf["overrides"] == ["sensors.pose.rate_hz=100"]
    _check_loop_rows(lf["rows"], base, set(SIZES))
    assert lf["command"].startswith("python -m benchmarks.run --child loop")


@pytest.mark.slow
def test_jax_rows(quick_run: tuple[str, dict[str, Any]]) -> None:
    text, res = quick_run
    jx = res["jax"]
    if not HAVE_JAX:
        assert "skipped" in jx and "JAX: " in text
        return
    rows = jx["rows"]
    assert {(r["n"], r["threads"]) for r in rows} == {(n, t) for n in SIZES
                                                      for t in ("1", "all")}
    for r in rows:
        assert _positive(r["us_per_robot_step"]) and _positive(r["speedup"])
    # one thread is one core: the child pinned itself before jax started
    assert jx["info_1"]["affinity"] is None or len(jx["info_1"]["affinity"]) == 1
    assert all(r["cpu_over_wall"] < 1.3 for r in rows if r["threads"] == "1"), rows


@pytest.mark.slow
def test_other_rows(quick_run: tuple[str, dict[str, Any]]) -> None:
    """Each rate is its measured time over its robot-steps, each run's members finished, and
    the peak RSS is a peak (ru_maxrss never falls)."""
    _, res = quick_run
    base = res["baseline"]["us_per_robot_step"]
    ev = res["every_feature"]
    assert _positive(ev["single"]["median_s"]) and ev["single"]["status"] == "ok"
    _check_loop_rows(ev["batch"]["rows"], base, {1000})  # --quick: N = 1000
    assert _positive(res["pset_trials"]["median_s"])
    cold = res["cold_start"]
    assert cold["status"] == "ok" and _positive(cold["import_s"])
    assert _positive(cold["first_call_s"]) and _positive(cold["warm_s"])
    mem = res["memory"]
    assert mem["members_ok"] == mem["n"] and mem["rss_peak_bytes"] >= mem["rss_before_run_bytes"]
    assert mem["us_per_robot_step"] == pytest.approx(
        mem["median_s"] / (mem["n"] * mem["steps"]) * 1e6, rel=1e-9)
    for sec in (res["like_for_like"], ev["single"], ev["batch"], cold, mem,
                res["pset_trials"]):
        assert sec["command"], sec
    assert res["machine"]["cpu"] and res["date"] and res["command"]


@pytest.mark.slow
def test_verdict_lines(quick_run: tuple[str, dict[str, Any]]) -> None:
    text, res = quick_run
    lines = [ln for ln in text.splitlines() if ln.startswith("VERDICT ")]
    targets = ["like-for-like per core", "every-feature single run",
               "every-feature batch [1 thread]", "every-feature batch [all threads]",
               "pset-trials", "cold start", "memory"]
    if HAVE_JAX:
        targets += ["ahead of JAX [1 thread]", "ahead of JAX [all threads]"]
    for target in targets:
        assert any(ln.startswith(f"VERDICT {target}:") for ln in lines), target
    assert all(ln.endswith(("-> PASS", "-> FAIL")) for ln in lines)
    assert [v["text"] for v in res["verdicts"]] == lines
    assert "us/robot-step" in text and "x FilterPy" in text


@pytest.mark.parametrize("pose_rate_hz", [None, 100.0])
def test_jax_loop_agrees_with_engine(pose_rate_hz: float | None) -> None:
    """Identical noise, 3 members, 200 steps: final x, y, θ and x̂ agree to rounding.

    With α = 1e-3 the UKF weighs sigma-point deviations by ~1.7e5, which magnifies last-bit
    differences; agreement is ~1e-9 here, the bound leaves a margin.
    """
    pytest.importorskip("jax")
    from benchmarks.baseline_jax import check_against_engine

    r = check_against_engine(n=3, steps=200, pose_rate_hz=pose_rate_hz)
    assert r["status"] == ["ok"] * 3
    assert r["max_abs_diff_pose"] < 1e-7, r
    assert r["max_abs_diff_x_hat"] < 1e-7, r
    # and the loop did something: the robot travelled along the line
    assert all(row[0] > 1.0 for row in r["engine_final"])
