"""``python -m benchmarks.particle_filter``: both filters solve the same problem, so their
estimates agree with the truth and with each other (FilterPy's resampling on the one side);
the timings are reported, not asserted: the benchmark measures."""

from __future__ import annotations

import json
import math

import pytest


def test_particle_filter_benchmark_filters_agree(tmp_path, capsys):
    pytest.importorskip("filterpy")
    from benchmarks.particle_filter import main

    out = tmp_path / "pf.json"
    assert main(["--filters", "2", "--particles", "100", "--steps", "5", "--repeats", "1",
                 "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    for v in r["us_per_particle_step"].values():
        assert math.isfinite(v) and v > 0
    # from a start σ of 3 cm per axis, both end within the range finders' few cm (measured:
    # 1.8 and 1.2 cm), and close to each other
    err = r["final_position_error_m"]
    assert err["ours"] < 0.04 and err["filterpy_style"] < 0.04, err
    assert abs(err["ours"] - err["filterpy_style"]) < 0.02, err
    assert "µs / particle-step" in capsys.readouterr().out
