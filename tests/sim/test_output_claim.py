"""Results folders under concurrent runs: default names never collide, an --out is claimed
atomically, and every printed path holds that run's results."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from diffdrive.sim.output import OutputExistsError, atomic_output, claim_output, release_claim

RUN = [sys.executable, "-m", "diffdrive.cli", "run", "paper-straight", "--set", "duration=0.2",
       "--no-figures", "--quiet"]


def _start(cmd: list[str], cwd: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def _printed_path(out: str) -> Path:
    (line,) = [ln for ln in out.splitlines() if ln.startswith("results: ")]
    return Path(line.removeprefix("results: "))


@pytest.mark.slow
def test_runs_started_at_once_with_default_folders_all_keep_their_results(tmp_path):
    procs = {c: _start([*RUN, "--set", f"controller.C2={c}"], tmp_path) for c in (1, 2, 3)}
    paths = {}
    for c, p in procs.items():
        out, err = p.communicate(timeout=180)
        assert p.returncode == 0, err
        paths[c] = _printed_path(out)
    assert len(set(paths.values())) == 3
    for c, path in paths.items():
        scn = json.loads((path / "scenario.json").read_text())
        assert scn["controller"]["C2"] == c  # the printed path holds this run's results
        assert (path / "metrics.json").exists()
    assert not [p for p in (tmp_path / "results").iterdir() if p.name.startswith(".")]


@pytest.mark.slow
def test_runs_started_at_once_on_one_out_exactly_one_wins(tmp_path):
    out = tmp_path / "same"
    procs = {c: _start([*RUN, "--set", f"controller.C2={c}", "--out", str(out)], tmp_path)
             for c in (1, 2, 3)}
    done = {c: (p.communicate(timeout=180), p.returncode) for c, p in procs.items()}
    winners = [c for c, (_, rc) in done.items() if rc == 0]
    assert len(winners) == 1, done
    for (_, err), rc in done.values():
        if rc != 0:
            assert rc == 2 and len(err.strip().splitlines()) == 1, err
            assert str(out) in err and "--overwrite" in err
    scn = json.loads((out / "scenario.json").read_text())
    assert scn["controller"]["C2"] == winners[0]
    assert _printed_path(done[winners[0]][0][0]) == out.resolve()


@pytest.mark.slow
def test_overwrite_runs_at_once_each_complete_and_the_folder_is_whole(tmp_path):
    out = tmp_path / "same"
    procs = {c: _start([*RUN, "--set", f"controller.C2={c}", "--out", str(out), "--overwrite"],
                       tmp_path) for c in (1, 2)}
    for p in procs.values():
        _, err = p.communicate(timeout=180)
        assert p.returncode == 0, err
    scn = json.loads((out / "scenario.json").read_text())
    assert scn["controller"]["C2"] in (1, 2) and (out / "metrics.json").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["same"]


def test_claim_is_exclusive_and_released(tmp_path):
    out = tmp_path / "r"
    assert claim_output(out) == out
    with pytest.raises(OutputExistsError, match="in use"):
        claim_output(out)  # a second claim while this one holds it (as another process would)
    assert claim_output(tmp_path / "r", unique=True) == tmp_path / "r-2"
    with atomic_output(out) as tmp:
        (tmp / "a.txt").write_text("x")
    assert (out / "a.txt").read_text() == "x"
    assert not (tmp_path / ".r.claim").exists()
    with pytest.raises(OutputExistsError):
        claim_output(out)  # it exists now
    release_claim()
    assert not list(tmp_path.glob(".*.claim"))


def test_a_claim_left_by_a_dead_process_is_taken_over(tmp_path):
    import socket

    p = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                       capture_output=True, text=True)
    (tmp_path / ".r.claim").write_text(f"{socket.gethostname()} {int(p.stdout)}\n")
    assert claim_output(tmp_path / "r") == tmp_path / "r"
    assert (tmp_path / ".r.claim").read_text().split()[1] == str(os.getpid())
    release_claim()


@pytest.mark.parametrize("name, safe", [
    ("../../../escaped-name", "_._._escaped-name"),
    ("/tmp/absolute", "_tmp_absolute"),
    ("a/b", "a_b"),
    ("a\\b", "a_b"),
    ("a\x00b", "a_b"),
    ("tab\there\nnewline\x7f", "tab_here_newline_"),
    ("..", "scenario"),
    ("", "scenario"),
    (".hidden.", "hidden"),
    ("plain name-1.5", "plain name-1.5"),
    ("x" * 300, "x" * 120),
])
def test_safe_name_is_one_folder_name(name: str, safe: str) -> None:
    from diffdrive.sim.output import safe_name

    got = safe_name(name)
    assert got == safe
    assert "/" not in got and "\\" not in got and ".." not in got and "\x00" not in got
    assert not Path(got).is_absolute() and Path(got).name == got
