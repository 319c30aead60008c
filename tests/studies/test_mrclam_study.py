"""`diffdrive study mrclam` on the committed excerpt (tests/data/mrclam/MRCLAM_Dataset6_excerpt:
the first 120 s of robot 1 of UTIAS MRCLAM dataset 6, Leung et al., IJRR 30(8):969–974, 2011):
the study's table, summary and report, its peer the peer module's own run, and its refusals."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from diffdrive.cli import main

pytest.importorskip("filterpy")
EXCERPT = Path(__file__).resolve().parents[1] / "data" / "mrclam" / "MRCLAM_Dataset6_excerpt"


@pytest.mark.slow
def test_the_study_fits_on_one_part_and_scores_the_other(tmp_path: Path) -> None:
    from diffdrive.datasets.mrclam_import import import_mrclam
    from diffdrive.studies.mrclam import model_of
    from diffdrive.studies.mrclam_peer import peer_ekf

    out = tmp_path / "st"
    assert main(["study", "mrclam", str(EXCERPT), "--robots", "1", "--split", "60", "--quiet",
                 "--out", str(out)]) == 0
    doc = json.loads((out / "summary.json").read_text())
    (r,) = doc["robots"]
    assert r["robot"] == 1 and r["fit_on"].endswith("0–60 s")
    assert set(r["fitted"]) >= {"sensors.landmarks.sigma_range", "robot.velocity_noise.sigma_v"}
    # the peer's figures are the peer's own run on the test part's log
    test = import_mrclam(EXCERPT, 1, start=60)
    lm = {int(a[0]): (a[1], a[2]) for a in model_of(test).sensors.landmarks.map}
    p = peer_ekf(test.log, False, lm)
    assert r["peer"]["no_gate"]["position_rmse"] == pytest.approx(p["position_rmse"], rel=1e-12)
    assert r["best_peer_rmse_m"] <= r["peer"]["no_gate"]["position_rmse"]
    assert set(r["checks"]) == {"rmse_vs_peer", "nees", "smoother"}
    for f in ("table.csv", "report.html", "figures/robot1_path.png",
              "figures/robot1_errors.png"):
        assert (out / f).is_file(), f
    page = (out / "report.html").read_text()
    assert page.index("Robot 1, fitted on") < page.index("robot1_path")  # findings first


def test_a_folder_that_is_not_a_dataset_is_one_line(tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["study", "mrclam", str(tmp_path), "--robots", "1", "--quiet", "--out",
                 str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "not an MRCLAM dataset folder for robot 1" in err
    assert not (tmp_path / "o").exists()


def test_dataset_folders_belong_to_the_mrclam_study(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["study", "speed-jump", str(EXCERPT), "--quiet", "--out",
                 str(tmp_path / "o")]) == 2
    assert "are the mrclam study's" in capsys.readouterr().err
