"""Smoke test of ``python -m benchmarks.particle_filter``: both filters run on the same
problem and the result is reported. No timing assertions: the benchmark measures."""

from __future__ import annotations

import json
import math

import pytest


def test_particle_filter_benchmark_runs(tmp_path, capsys):
    pytest.importorskip("filterpy")
    from benchmarks.particle_filter import main

    out = tmp_path / "pf.json"
    assert main(["--filters", "2", "--particles", "100", "--steps", "5", "--repeats", "1",
                 "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    for v in r["us_per_particle_step"].values():
        assert math.isfinite(v) and v > 0
    assert "µs / particle-step" in capsys.readouterr().out
