"""Smoke test of ``python -m benchmarks.gym_env`` at a tiny size: it runs and both sides
compute the same observations. No timing assertions: the benchmark measures."""

from __future__ import annotations

import json
from pathlib import Path

from benchmarks import gym_env


def test_gym_benchmark_runs(tmp_path: Path) -> None:
    out = tmp_path / "gym.json"
    assert gym_env.main(["--envs", "4", "--steps", "2", "--repeats", "1", "--single-steps",
                         "1", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["max_abs_diff"] == 0.0
    assert all(res[k]["env_steps_per_s"] > 0 for k in ("vector", "single", "python_step"))
