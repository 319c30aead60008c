"""Gain tuning: it beats the paper's gains on held-out seeds, resumes, survives a kill."""

from __future__ import annotations

import signal
import sqlite3
import subprocess
import sys
import time

import pytest

from diffdrive.cli import main
from diffdrive.scenario import load_scenario
from diffdrive.studies.tune import parse_param, run_tune

pytest.importorskip("optuna")

GAINS = [parse_param(f"controller.{k}=0.5..20:log") for k in ("C2", "C3", "C4", "C5")]


@pytest.mark.slow
def test_tuned_gains_beat_the_papers_on_held_out_seeds(tmp_path):
    # 30 trials of TPE already beat the paper's gains on the 16 held-out seeds (22 mm against
    # 26 mm at p95; 60 trials give 23 mm): more trials would tune further, not test more
    tn = run_tune("paper-straight-ukf", GAINS, "p95:final_position_error_m", trials=30, runs=8,
                  storage=tmp_path / "t.db", holdout_runs=16)
    assert len(tn.trials) == 30 and tn.ran == 30
    assert tn.held_out["held_out"] < tn.baseline["held_out"], (tn.held_out, tn.baseline)
    assert tn.best_value <= tn.baseline["tuning"]
    assert set(tn.importances) == {p.key for p in GAINS}
    # the best gains are the scenario written out, and it reads back to the same scenario
    path = tmp_path / "best.toml"
    path.write_text(tn.best_toml)
    back = load_scenario(str(path))
    assert back.model_dump() == tn.best_scenario.model_dump()
    assert back.controller.C2 == pytest.approx(tn.best["controller.C2"], rel=0, abs=0)


def _complete(db) -> list[tuple[int, float]]:
    with sqlite3.connect(db) as con:
        return con.execute("SELECT t.number, v.value FROM trials t JOIN trial_values v "
                           "ON v.trial_id = t.trial_id WHERE t.state = 'COMPLETE' "
                           "ORDER BY t.number").fetchall()


def test_resume_runs_only_the_missing_trials(tmp_path):
    db = tmp_path / "t.db"
    args = dict(runs=3, storage=db, overrides=["duration=1"])
    a = run_tune("paper-straight", GAINS[:2], "mean:final_position_error_m", trials=4, **args)
    first = _complete(db)
    b = run_tune("paper-straight", GAINS[:2], "mean:final_position_error_m", trials=6, **args)
    c = run_tune("paper-straight", GAINS[:2], "mean:final_position_error_m", trials=6, **args)
    assert (a.ran, b.ran, c.ran) == (4, 2, 0)
    assert _complete(db)[:4] == first and len(_complete(db)) == 6
    assert b.best_value <= a.best_value


@pytest.mark.slow
def test_a_killed_tune_resumes_from_its_sqlite_file(tmp_path):
    db = tmp_path / "t.db"
    cmd = [sys.executable, "-m", "diffdrive.cli", "tune", "paper-straight", "--set",
           "duration=1", "--param", "controller.C2=0.5..20:log", "--trials", "25", "--runs",
           "3", "--storage", str(db), "--quiet"]
    p = subprocess.Popen([*cmd, "--out", str(tmp_path / "a")], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE)
    deadline = time.time() + 120
    before: list[tuple[int, float]] = []
    while time.time() < deadline and p.poll() is None:
        if db.exists():
            try:
                before = _complete(db)
            except sqlite3.OperationalError:  # tables not created yet
                before = []
            if len(before) >= 3:
                break
        time.sleep(0.05)
    p.send_signal(signal.SIGKILL)
    p.wait()
    before = _complete(db)
    finished = len(before) + _not_complete(db)
    assert 3 <= finished < 25, "the first tune finished before it could be killed"
    assert not (tmp_path / "a").exists()  # killed: no results folder
    q = subprocess.run([*cmd, "--out", str(tmp_path / "b")], capture_output=True, text=True,
                       timeout=180)
    assert q.returncode == 0, q.stderr
    after = _complete(db)
    assert after[:len(before)] == before  # the finished trials are kept, not repeated
    assert len(after) + _not_complete(db) == 25
    assert f"25 trials ({25 - finished} run now, {finished} resumed)" in q.stdout, q.stdout
    assert (tmp_path / "b" / "best.toml").exists()


def _not_complete(db) -> int:
    """Finished trials that are not COMPLETE (pruned, or the killed one failed by heartbeat)."""
    with sqlite3.connect(db) as con:
        (n,) = con.execute("SELECT COUNT(*) FROM trials WHERE state IN ('PRUNED', 'FAIL')"
                           ).fetchone()
    return int(n)


def test_tune_cli_outputs_with_cmaes(tmp_path, capsys):
    out = tmp_path / "tn"
    assert main(["tune", "paper-straight", "--set", "duration=1", "--param",
                 "controller.C2=0.5..20:log", "--param", "controller.C3=0.5..10",
                 "--objective", "p95:final_position_error_m + 0.001*max:max_abs_torque",
                 "--trials", "8", "--runs", "3", "--sampler", "cmaes", "--storage",
                 str(tmp_path / "t.db"), "--out", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "best gains: controller.C2=" in text and "held-out seeds (3 runs)" in text
    assert {p.name for p in out.iterdir()} >= {"trials.csv", "best.toml", "summary.json",
                                               "report.html", "findings.md", "figures"}
    assert {p.name for p in (out / "figures").iterdir()} >= {"history.png", "pareto.png",
                                                             "importances.png"}


@pytest.mark.parametrize("extra, key", [
    (["--param", "controller.C2=1..0.5"], "--param 'controller.C2=1..0.5'"),
    (["--param", "controller.C2=0..2:log"], "lo > 0"),
    (["--param", "controller.C2=1:2"], "--param"),
    (["--param", "controller.nope=1..2"], "nope"),
    (["--param", "controller.C2=1..2", "--objective", "p95:nope"], "--objective"),
    (["--param", "controller.C2=1..2", "--objective", "os.system('x')"], "--objective"),
    (["--param", "controller.C2=1..2", "--sampler", "grid"], "--sampler 'grid'"),
    (["--param", "controller.C2=1..2", "--trials", "0"], "--trials 0"),
])
def test_tune_bad_input_is_one_line_exit_2(tmp_path, capsys, extra, key):
    assert main(["tune", "paper-straight", *extra, "--storage", str(tmp_path / "t.db"),
                 "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and key in err[0], err
    assert not (tmp_path / "x").exists()


def test_a_storage_of_another_setup_is_refused(tmp_path, capsys):
    base = ["tune", "paper-straight", "--set", "duration=0.5", "--trials", "2", "--runs", "2",
            "--storage", str(tmp_path / "t.db"), "--quiet"]
    assert main([*base, "--param", "controller.C2=1..2", "--out", str(tmp_path / "a")]) == 0
    capsys.readouterr()
    assert main([*base, "--param", "controller.C2=1..3", "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "params differ" in err[0] and "--storage" in err[0]


@pytest.mark.parametrize("content", [b"not a database at all " * 200,
                                     b"SQLite format 3\x00" + b"\xff" * 4000])
def test_a_corrupt_storage_is_one_line_exit_2(tmp_path, capsys, content):
    db = tmp_path / "t.db"
    db.write_bytes(content)
    assert main(["tune", "paper-straight", "--set", "duration=0.5", "--trials", "2", "--runs",
                 "2", "--param", "controller.C2=1..2", "--storage", str(db), "--out",
                 str(tmp_path / "x"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"diffdrive: error: --storage {db}: not a readable Optuna study file (file "
                   "is not a database); expected one written by diffdrive tune, or a new file"]
    assert not (tmp_path / "x").exists()
    assert db.read_bytes() == content  # left as it was


OPEN = """
import sys
from pathlib import Path
from diffdrive.studies.tune import open_study
print("ready", flush=True)  # past the imports
for line in sys.stdin:  # one new file a round, given to both processes at once
    study = open_study(Path(line.strip()), {"setup": 1}, 0, "tpe")
    print(study.study_name, flush=True)
"""
ROUNDS = 8


@pytest.mark.slow
def test_two_processes_creating_one_new_storage_at_once_both_open_it(tmp_path):
    """Two processes, started once, open a new file at once in each of ROUNDS rounds: they
    wait on stdin, past their imports, and are handed the round's file together. Without the
    creation lock one of the two died (sqlite3 OperationalError: table studies already
    exists, or the alembic_version UNIQUE constraint) in 19 of 20 such rounds, and in 4 of 6
    rounds of fresh processes started on a shared clock 5 s ahead (this test before, 25 s);
    with it, every round both open the one study. The first round is the processes' first
    open (cold), the others warm."""
    import os
    from pathlib import Path

    src = Path(__file__).resolve().parents[2] / "src"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(src), *filter(None, [os.environ.get("PYTHONPATH")])])}
    errs = [(tmp_path / f"err{j}.txt").open("w+") for j in range(2)]
    ps = [subprocess.Popen([sys.executable, "-c", OPEN], stdin=subprocess.PIPE,
                           stdout=subprocess.PIPE, stderr=err, text=True, env=env)
          for err in errs]
    try:
        for p in ps:
            assert p.stdout.readline().strip() == "ready"
        for i in range(ROUNDS):
            db = tmp_path / f"t{i}.db"
            for p in ps:
                p.stdin.write(f"{db}\n")
                p.stdin.flush()
            for p, err in zip(ps, errs, strict=True):
                line = p.stdout.readline()
                err.seek(0)
                assert line.strip() == "diffdrive-tune", (i, err.read()[-2000:])
            with sqlite3.connect(db) as con:
                assert con.execute("select count(*) from studies").fetchone() == (1,)
        for p in ps:
            p.stdin.close()
            assert p.wait(timeout=60) == 0
    finally:
        for p in ps:
            if p.poll() is None:
                p.kill()
                p.wait()
        for err in errs:
            err.close()
