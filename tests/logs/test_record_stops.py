"""`record` of a run that stops early (the robot leaves the arena) says so."""

from __future__ import annotations

from pathlib import Path

import pytest

from diffdrive.cli import main
from diffdrive.logs import read


def test_a_run_that_leaves_the_arena_is_recorded_and_said(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "log.csv"
    # 2 cm from the 0.5 × 0.75 m arena's corner, heading out of it
    assert main(["record", "pset-trial-5", "--set", "robot.initial_pose=[0.22,0.34,0.8]",
                 "--set", "robot.initial_pose_std=[0,0,0]", "--out", str(out)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    log = read(out)
    assert 0 < log.steps < 100
    warn = [ln for ln in lines if ln.startswith("warning:")]
    assert len(warn) == 1 and f"step {log.steps} of 100" in warn[0] and "left_arena" in warn[0]


def test_a_full_disk_while_writing_a_bag_is_one_line_and_nothing_left(
        tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    import errno

    import diffdrive.logs.bag as bag

    def full(*args: object, **kwargs: object) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(bag, "write_bag", full)
    out = tmp_path / "bag"
    assert main(["record", "pset-trial-5", "--format", "bag", "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "No space left on device" in err[0]
    assert list(tmp_path.iterdir()) == []
