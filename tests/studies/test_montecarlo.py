"""montecarlo and compare say which loop ran, as simulate does: a plain-Python law runs on
the Python loop, and summary.json says so with the reason."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from diffdrive.cli import main
from diffdrive.scenario import load_scenario
from diffdrive.sim.engine import simulate

PY_LAW = "diffdrive.examples.sliding_mode:sliding_mode_py"
SHORT = ["--set", "duration=0.5", "--quiet"]


def _simulated() -> tuple[str, str]:
    res = simulate(load_scenario("paper-straight", ["duration=0.5",
                                                    f"controller.kinematic={PY_LAW}"]))
    assert res.engine == "python" and res.engine_reason  # the premise
    return res.engine, res.engine_reason


def test_montecarlo_records_the_python_engine(tmp_path: Path) -> None:
    engine, reason = _simulated()
    assert main(["montecarlo", "paper-straight", "--runs", "3", "--keep", "0", *SHORT,
                 "--set", f"controller.kinematic={PY_LAW}", "--out", str(tmp_path / "mc")]) == 0
    doc = json.loads((tmp_path / "mc" / "summary.json").read_text())
    assert (doc["engine"], doc["engine_reason"]) == (engine, reason)


def test_compare_records_each_variants_engine(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    engine, reason = _simulated()
    assert main(["compare", "paper-straight", "--runs", "2", *SHORT, "--vary",
                 f"controller.kinematic=backstepping,{PY_LAW}", "--out",
                 str(tmp_path / "c")]) == 0
    doc = json.loads((tmp_path / "c" / "summary.json").read_text())
    a, b = doc["variants"].values()
    assert a["engine"] == "compiled" and "engine_reason" not in a
    assert (b["engine"], b["engine_reason"]) == (engine, reason)
    assert f"engine {engine} ({reason})" in capsys.readouterr().out
