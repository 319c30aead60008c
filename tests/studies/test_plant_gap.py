"""``diffdrive study plant-gap`` end to end on a short horizon: every case on both plants, on
the same seeds, with its table, summary, figures and report."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")

from diffdrive.cli import main  # noqa: E402
from diffdrive.studies.plant_gap import CASES  # noqa: E402


def test_plant_gap_study_writes_both_plants(tmp_path: Path) -> None:
    out = tmp_path / "gap"
    rc = main(["study", "plant-gap", "--runs", "1", "--set", "duration=1.0", "--out", str(out),
               "--quiet"])
    assert rc == 0
    doc = json.loads((out / "summary.json").read_text())
    assert set(doc) == {name for name, _, _ in CASES}
    for name, d in doc.items():
        assert d["mujoco"]["engine"] == "python" and d["model"]["engine"] == "compiled"
        # the plants differ, but on one second and the same noise they stay close
        assert 0.0 < d["path_gap_max_m"] < 0.05, name
        assert np.isfinite(d["mujoco"]["max_slip_speed"][0])
        assert (out / name / "paths.png").stat().st_size > 1000
    assert "nees_mean" in doc["paper-line"]["mujoco"]
    assert (out / "report.html").exists()
