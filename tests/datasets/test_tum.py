"""TUM trajectory files (diffdrive.datasets.tum) read back by evo: APE equals a numpy RMSE."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from diffdrive.datasets import read_mrclam
from diffdrive.datasets.tum import write_tum

EXCERPT = Path(__file__).resolve().parents[1] / "data" / "mrclam" / "MRCLAM_Dataset6_excerpt"


def test_write_tum_layout(tmp_path: Path) -> None:
    f = write_tum(tmp_path / "a.txt", [1.5, 2.5], [1.0, 2.0], [0.5, -0.5], [0.0, math.pi / 2])
    lines = f.read_text().splitlines()
    assert lines[0].startswith("#")
    rows = [[float(v) for v in ln.split(" ")] for ln in lines[1:]]  # single spaces only
    assert rows[0] == [1.5, 1.0, 0.5, 0.0, 0.0, 0.0, 0.0, 1.0]
    h = math.sqrt(0.5)  # yaw π/2: (qz, qw) = (sin π/4, cos π/4)
    np.testing.assert_allclose(rows[1], [2.5, 2.0, -0.5, 0.0, 0.0, 0.0, h, h], atol=1e-10)
    assert not any(ln.endswith(" ") for ln in lines)
    with pytest.raises(ValueError, match="non-finite"):
        write_tum(tmp_path / "b.txt", [1.0], [np.nan], [0.0], [0.0])
    with pytest.raises(ValueError, match="one length"):
        write_tum(tmp_path / "b.txt", [1.0, 2.0], [0.0], [0.0], [0.0])


def test_evo_ape_equals_numpy_rmse(tmp_path: Path) -> None:
    evo_metrics = pytest.importorskip("evo.core.metrics")
    file_interface = pytest.importorskip("evo.tools.file_interface")
    peer = pytest.importorskip("diffdrive.studies.mrclam_peer")
    log = read_mrclam(EXCERPT, 1, end=60.0)
    x, p, _ = peer.run_peer(log)
    truth = log.truth_at(log.t_odometry)
    ok = np.all(np.isfinite(truth), axis=1)
    t = log.t_odometry[ok]
    write_tum(tmp_path / "est.txt", t, x[ok, 0], x[ok, 1], x[ok, 2])
    write_tum(tmp_path / "ref.txt", t, truth[ok, 0], truth[ok, 1], truth[ok, 2])
    est = file_interface.read_tum_trajectory_file(tmp_path / "est.txt")
    ref = file_interface.read_tum_trajectory_file(tmp_path / "ref.txt")
    assert est.num_poses == ref.num_poses == t.size
    np.testing.assert_allclose(est.timestamps, t, rtol=0, atol=1e-6)
    np.testing.assert_allclose(est.get_orientations_euler()[:, 2], x[ok, 2], atol=1e-8)
    # same stamps row for row, so no association; no alignment (absolute error as scored)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    rmse_evo = ape.get_statistic(evo_metrics.StatisticsType.rmse)
    d = x[ok, :2] - truth[ok, :2]
    assert rmse_evo == pytest.approx(math.sqrt(np.mean(np.sum(d**2, axis=1))), abs=1e-6)
    assert rmse_evo == pytest.approx(peer.score(log, x, p)["position_rmse"], abs=1e-6)
