"""estimate's TUM files (logs.estimate.write_tum_files) scored by evo (PyPI evo, an oracle
nobody here wrote): its APE RMSE against the log's truth equals the summary's to 1e-6."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from diffdrive.cli import main
from diffdrive.datasets.tum import write_tum
from diffdrive.logs import read_csv, write_csv
from diffdrive.logs.record import record_log
from diffdrive.scenario import load_scenario

metrics = pytest.importorskip("evo.core.metrics")
file_interface = pytest.importorskip("evo.tools.file_interface")


def _ape_rmse(ref: Path, est: Path) -> float:
    r = file_interface.read_tum_trajectory_file(ref)
    e = file_interface.read_tum_trajectory_file(est)
    assert r.num_poses == e.num_poses
    ape = metrics.APE(metrics.PoseRelation.translation_part)  # no alignment: absolute error
    ape.process_data((r, e))
    return float(ape.get_statistic(metrics.StatisticsType.rmse))


@pytest.mark.parametrize("flt", ["ukf", "ekf"])
def test_evo_ape_on_the_exported_estimates_is_our_rmse(tmp_path: Path, flt: str) -> None:
    s = ["duration=3.0", f"estimation.pose_filter={flt}"]
    path = write_csv(record_log(load_scenario("pset-trial-5", s)), tmp_path / "l.csv")
    out = tmp_path / "e"
    assert main(["estimate", str(path), "--model", "pset-trial-5", *sum(
        (["--set", x] for x in s), []), "--out", str(out), "--no-figures", "--quiet"]) == 0
    summ = json.loads((out / "summary.json").read_text())
    # the truth in TUM form, written here from the log's own columns
    log = read_csv(path)
    assert log.truth is not None
    ref = write_tum(tmp_path / "ref.tum", log.t, *log.truth[:, :3].T)
    f, sm = _ape_rmse(ref, out / "filter.tum"), _ape_rmse(ref, out / "smoother.tum")
    assert f == pytest.approx(summ["rmse_position_filter_m"], abs=1e-6)
    assert sm == pytest.approx(summ["rmse_position_smoother_m"], abs=1e-6)
    assert f != pytest.approx(sm, abs=1e-6)  # two estimates, not one file twice
    assert _ape_rmse(out / "truth.tum", out / "filter.tum") == pytest.approx(f, abs=1e-9)
    est = np.loadtxt(out / "filter.tum")
    assert est.shape == (log.t.size, 8)


def test_no_truth_no_tum_files(tmp_path: Path) -> None:
    log = record_log(load_scenario("pset-trial-5", ["duration=1.0"]))
    log.truth = None
    path = write_csv(log, tmp_path / "l.csv")
    assert main(["estimate", str(path), "--model", "pset-trial-5", "--set", "duration=1.0",
                 "--out", str(tmp_path / "e"), "--no-figures", "--quiet"]) == 0
    assert not list((tmp_path / "e").glob("*.tum"))
