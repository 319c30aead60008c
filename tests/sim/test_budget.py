"""The run budget's disk check (issue 25): what a command writes against the free space where
its results folder goes, refused in one line before any work; and the estimate against the
real size of a small run's files."""

from __future__ import annotations

import shutil
from collections import namedtuple
from pathlib import Path

import pytest

from diffdrive.cli import main
from diffdrive.scenario import load_scenario
from diffdrive.sim import budget
from diffdrive.sim.budget import BudgetError, Work, check, work_for

Usage = namedtuple("Usage", "total used free")
GB = 10**9


def _fake_disk(free: int):
    def disk_usage(path):  # shutil.disk_usage's signature
        assert Path(path).exists()  # asked of a folder that exists, not the folder to be made
        return Usage(10**13, 10**13 - free, free)
    return disk_usage


def test_a_1e7_step_run_is_refused_on_disk_in_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(shutil, "disk_usage", _fake_disk(2 * GB))
    out = tmp_path / "deep" / "run"  # not made yet: the disk is that of tmp_path
    argv = ["run", "paper-straight-ukf", "--set", "duration=1e5", "--out", str(out),
            "--quiet"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    assert err.startswith("diffdrive: refused: 1 run × 10000000 steps")
    assert "of disk at " + str(tmp_path) in err and "(2 GB free)" in err
    assert "--no-budget" in err and "memory" not in err and "day" not in err
    assert not out.exists() and not out.parent.exists()  # refused before any work
    # trajectory.csv alone: 10⁷ rows × 34 columns × 20 bytes
    scn = load_scenario("paper-straight-ukf", ["duration=1e5"])
    need = work_for(scn, 1).disk_bytes()
    assert 6.8 * GB < need < 6.9 * GB
    assert f"about {budget.fmt_bytes(need)} of disk" in err


def test_enough_disk_passes_and_no_budget_skips(tmp_path, monkeypatch):
    scn = load_scenario("paper-straight-ukf", ["duration=1e5"])
    works = [work_for(scn, 1, decimate=500)]
    check(works, out=tmp_path, disk=8 * GB)  # 6.9 GB needed
    with pytest.raises(BudgetError, match="of disk"):
        check(works, out=tmp_path, disk=6 * GB)
    check(works, enabled=False, out=tmp_path, disk=0)
    monkeypatch.setattr(shutil, "disk_usage", _fake_disk(10**6))
    with pytest.raises(BudgetError, match=r"of disk at .*\(1 MB free\)"):
        check(works, out=tmp_path / "a" / "b")


def test_the_results_folder_is_its_nearest_existing_folder(tmp_path, monkeypatch):
    assert budget.results_folder(tmp_path / "x" / "y") == tmp_path
    assert budget.results_folder(tmp_path) == tmp_path
    monkeypatch.chdir(tmp_path)
    assert budget.results_folder(None) == tmp_path  # results/ not made yet
    (tmp_path / "results").mkdir()
    assert budget.results_folder(None) == tmp_path / "results"

    def broken(path):
        raise OSError("no such device")
    monkeypatch.setattr(shutil, "disk_usage", broken)
    assert budget.free_disk(tmp_path) >= 2**62  # unknown: never refused on disk


def test_what_each_batch_writes():
    scn = load_scenario("paper-straight-ukf")
    run, batch = work_for(scn, 1), work_for(scn, 200)
    assert run.written == 1 and batch.written == 0  # a run writes its trajectory, a batch not
    assert batch.disk_bytes() == 200 * budget.RUN_ROW_BYTES + budget.FILES_BYTES
    assert Work(10**12, 1000).disk_bytes() > 10**14  # a trillion rows of runs.csv


def test_the_chunk_is_the_chunked_runners():
    from diffdrive.studies.distributed import DEFAULT_CHUNK

    assert budget.CHUNK_MEMBERS == DEFAULT_CHUNK


def _size(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


@pytest.mark.slow
def test_the_disk_estimate_against_a_small_runs_files(tmp_path):
    """A run of 1000 steps, with figures, report and animation, and a Monte Carlo of 300 runs.

    The factors: a CSV value is its repr and a comma, 17 to 19 bytes for these numbers, so the
    20 bytes a value of the estimate is 1.0–1.2 × trajectory.csv, and 400 bytes a row
    1.0–1.5 × runs.csv (about 330); the fixed 4 MB for figures, report and animation is
    sized for the largest a run writes (an animated run's 1.7 MB), so a small run's total is
    over-estimated by up to about 5 ×, a long run's (its trajectory.csv) by the CSV factor.
    """
    scn = load_scenario("paper-straight-ukf")
    out = tmp_path / "run"
    assert main(["run", "paper-straight-ukf", "--out", str(out), "--quiet", "--animate"]) == 0
    w = work_for(scn, 1)
    trajectory = w.written * (scn.steps + 2) * w.channels * budget.VALUE_BYTES
    real = (out / "trajectory.csv").stat().st_size
    assert 1.0 <= trajectory / real <= 1.2, (trajectory, real)
    total = _size(out)
    assert 1.0 <= w.disk_bytes() / total <= 5.0, (w.disk_bytes(), total)
    assert total - real < budget.FILES_BYTES  # figures, report, animation, JSON

    mc = tmp_path / "mc"
    assert main(["montecarlo", "paper-straight-ukf", "--runs", "300", "--out", str(mc),
                 "--quiet"]) == 0
    rows = (mc / "runs.csv").stat().st_size
    assert 1.0 <= 300 * budget.RUN_ROW_BYTES / rows <= 1.5, rows
    batch = work_for(scn, 300, keep=50)
    assert 1.0 <= batch.disk_bytes() / _size(mc) <= 10.0
