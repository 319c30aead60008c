"""Estimation keys that pass their types but cannot run are one line and exit 2."""

from __future__ import annotations

import pytest

from diffdrive.cli import main


@pytest.mark.parametrize(("sets", "words"), [
    (["estimation.pose_filter=pf", "estimation.particles=1"],
     "particles = 1: expected at least 2 for pose_filter"),
    (["estimation.recovery_after=3"], "recovery_after = 3: expected a gate_prob"),
    (["estimation.soft_gate=true"], "soft_gate = true without outlier_prob: expected"),
    (["estimation.soft_gate=true", "estimation.outlier_prob=0.02", "estimation.gate_prob=0.99"],
     "soft_gate = true with gate_prob = 0.99: expected gate_prob unset"),
    (["estimation.detect.threshold=5"],
     "detect.threshold = 5.0 is set but the detector is off by default"),
    (["estimation.detect.enabled=true", "estimation.detect.clip=0.4"],
     "detect.clip = 0.4 is not above detect.drift = 0.5"),
    (["estimation.detect.enabled=true", "estimation.enabled=false"],
     "detect.enabled = true with estimation.enabled = false"),
    (["estimation.detect.enabled=true", "estimation.detect.drift=-1"],
     "estimation.detect.drift"),
    (["estimation.detect.enabled=true", "estimation.detect.threshold=0"],
     "estimation.detect.threshold"),
    (["estimation.adaptive.forgetting=0.9"],
     "adaptive.forgetting = 0.9 is set but the adaptive noise is off by default"),
    (["estimation.adaptive.enabled=true", "estimation.enabled=false"],
     "adaptive.enabled = true with estimation.enabled = false"),
    (["estimation.adaptive.enabled=true", "estimation.pose_filter=pf"],
     "adaptive.enabled = true with pose_filter = \"pf\""),
    (["estimation.adaptive.enabled=true", "estimation.adaptive.forgetting=1"],
     "estimation.adaptive.forgetting"),
    (["estimation.adaptive.enabled=true", "estimation.adaptive.floor=0"],
     "estimation.adaptive.floor"),
    (["estimation.adaptive.enabled=true", "estimation.adaptive.ceiling=0.5"],
     "estimation.adaptive.ceiling"),
    (["estimation.adaptive.enabled=true", "estimation.adaptive.prior_readings=-1"],
     "estimation.adaptive.prior_readings"),
])
def test_a_key_that_cannot_run_is_one_line(sets: list[str], words: str, tmp_path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    args = ["run", "pset-trial-5", "--out", str(tmp_path / "r")]
    for s in sets:
        args += ["--set", s]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0], err
    assert not (tmp_path / "r").exists()
