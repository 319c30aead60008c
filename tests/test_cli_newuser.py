"""What a new user trips on (issue 25): --seed and --no-figures wherever the CLI simulates, a
"did you mean" for a mistyped preset, a warning when every run of a study is the same, paired
rows on few pairs marked in the table, and --debug behind the one-line errors."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pytest

from diffdrive.analysis.stats import identical_runs, paired_difference
from diffdrive.cli import DEMO_INTRO, DEMO_TITLE, build_parser, main
from diffdrive.report.fmt import FEW_PAIRS_NOTE, few_pairs, pairs_cell
from diffdrive.report.writer import paired_table

SIMULATING = ("run", "montecarlo", "compare", "sweep", "tune", "record", "study", "demo")
SHORT = ["--set", "duration=0.5", "--quiet"]


def _commands() -> dict[str, argparse.ArgumentParser]:
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


@pytest.mark.parametrize("command", SIMULATING)
def test_every_simulating_command_takes_seed_and_no_figures(command: str) -> None:
    options = _commands()[command]._option_string_actions
    assert "--seed" in options and "--no-figures" in options


def test_the_readme_names_the_commands_that_simulate() -> None:
    """README: "Every command that simulates (`run`, …) takes `--seed N`, … `--no-figures`"."""
    import re

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    m = re.search(r"Every command that simulates \(([^)]*)\) takes `--seed N`", text)
    assert m, "README.md no longer names the commands that take --seed"
    named = set(re.findall(r"`(\w+)`", m.group(1)))
    having = {n for n, p in _commands().items()
              if {"--seed", "--no-figures"} <= set(p._option_string_actions)}
    assert named == having == set(SIMULATING)


def test_no_figures_writes_the_numbers_only(tmp_path: Path) -> None:
    """Each command's folder with --no-figures: its numbers, no figures/ and no report; the
    same command without it has both (so the flag, not the command, leaves them out)."""
    cases = {
        "montecarlo": ["montecarlo", "paper-straight-ukf", "--runs", "3", *SHORT],
        "compare": ["compare", "paper-straight-ukf", "--vary", "estimation.pose_filter=ukf,ekf",
                    "--runs", "2", *SHORT],
        "sweep": ["sweep", "paper-straight-ukf", "--grid", "controller.C2=1,2", "--runs", "2",
                  *SHORT],
        "tune": ["tune", "paper-straight-ukf", "--param", "controller.C2=1..4", "--trials",
                 "2", "--runs", "2", "--holdout", "2", *SHORT],
    }
    for name, args in cases.items():
        extra = ["--storage", str(tmp_path / f"{name}.db")] if name == "tune" else []
        bare, full = tmp_path / f"{name}-bare", tmp_path / f"{name}-full"
        assert main([*args, *extra, "--out", str(bare), "--no-figures"]) == 0, name
        if name == "tune":
            extra = ["--storage", str(tmp_path / "tune2.db")]
        assert main([*args, *extra, "--out", str(full)]) == 0, name
        assert (bare / "summary.json").is_file(), name
        assert not (bare / "figures").exists() and not (bare / "report.html").exists(), name
        assert any((full / "figures").iterdir()) and (full / "report.html").is_file(), name


def test_run_seed_is_the_scenario_seed(tmp_path: Path) -> None:
    """run --seed S is run --set seed=S (and recorded so); another seed gives another run on a
    preset with noise, so the seed is used."""
    def metrics(*args: str) -> dict:
        out = tmp_path / f"r{len(list(tmp_path.iterdir()))}"
        assert main(["run", "paper-straight-ukf", *SHORT, "--no-figures", "--out", str(out),
                     *args]) == 0
        assert json.loads((out / "scenario.json").read_text())["seed"] == (
            int(args[-1].split("=")[-1]))
        return json.loads((out / "metrics.json").read_text())

    a, b, c = metrics("--seed", "5"), metrics("--set", "seed=5"), metrics("--seed", "6")
    assert a == b
    assert a["final_position_error_m"] != c["final_position_error_m"]


def test_study_seed_and_no_figures(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "paper"
    assert main(["study", "paper", "--runs", "2", "--set", "duration=0.3", "--seed", "3",
                 "--no-figures", "--quiet", "--out", str(out)]) == 0
    doc = json.loads((out / "summary.json").read_text())
    seeds = {v["seed"] for sc in doc["scenarios"].values() for v in sc["variants"].values()}
    assert seeds == {3}
    assert not list(out.rglob("*.png")) and not list(out.rglob("report.html"))
    capsys.readouterr()
    # mrclam replays recorded logs: a seed is refused in one line, before any work
    assert main(["study", "mrclam", str(tmp_path), "--seed", "1", "--quiet", "--out",
                 str(tmp_path / "m")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "study mrclam: --seed: this study replays recorded logs" in err[0]
    assert not (tmp_path / "m").exists()


def test_the_demo_says_what_it_is() -> None:
    """The demo's title and first sentence name the robot and the task, not the project's
    seeds (its page, run once, is checked in tests/studies/test_studies.py)."""
    first = DEMO_INTRO.split(". ")[0]
    assert first.startswith("A differential-drive robot tracks a reference path")
    assert "bioinspired backstepping" in first
    for text in (DEMO_TITLE, DEMO_INTRO):
        assert "seed" not in text.lower()


@pytest.mark.parametrize("argv, hint", [
    (["run", "paper-stright"], "did you mean 'paper-straight'?"),
    (["montecarlo", "pset-trail-5"], "did you mean 'pset-trial-5'?"),
    (["show", "paper-circel"], "did you mean 'paper-circle'?"),
    (["run", "paper-stright.toml"], "did you mean 'paper-straight'?"),
    (["run", "no-such-thing-at-all"], None),
])
def test_a_mistyped_preset_is_one_line_with_a_guess(
        argv: list[str], hint: str | None, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == 2
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"diffdrive: error: {argv[1]}: no such"), err
    assert (hint in err[0]) if hint else "did you mean" not in err[0]
    assert "paper-straight-ukf" in err[0]  # the list of presets follows
    assert captured.out == ""


def test_identical_runs() -> None:
    nan = math.nan
    assert identical_runs({"a": np.array([1.0, 1.0, 1.0]), "b": np.array([nan, nan, nan])})
    assert not identical_runs({"a": np.array([1.0, 1.0, 1.0]), "b": np.array([nan, 2.0, nan])})
    assert not identical_runs({"a": np.array([1.0])})  # one run repeats nothing
    assert not identical_runs({})


@pytest.mark.parametrize("args", [
    ["montecarlo", "--runs", "3"],
    ["compare", "--vary", "controller.kinematic=bioinspired,backstepping", "--runs", "3"],
    ["sweep", "--grid", "controller.C2=1,2", "--runs", "3"],
    ["tune", "--param", "controller.C2=1..4", "--trials", "2", "--runs", "3", "--holdout",
     "3"],
])
def test_a_study_whose_runs_are_all_the_same_says_so(
        args: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """paper-straight has no noise: every run repeats the first, which the study says in a
    warning line (and summary.json where it has one); with noise (paper-straight-ukf) it
    does not."""
    cmd, rest = args[0], args[1:]
    for spec, noisy in (("paper-straight", False), ("paper-straight-ukf", True)):
        out = tmp_path / f"{cmd}-{spec}"
        extra = ["--storage", str(tmp_path / f"{spec}.db")] if cmd == "tune" else []
        assert main([cmd, spec, *rest, *SHORT, *extra, "--no-figures", "--out", str(out)]) == 0
        printed = capsys.readouterr().out
        said = [line for line in printed.splitlines() if "warning: all 3 runs" in line]
        assert bool(said) != noisy, printed
        if said:
            assert "are identical" in said[0] and "--set 'robot.initial_pose_std" in said[0]
        if cmd != "compare":
            summary = json.loads((out / "summary.json").read_text())
            assert bool(summary.get("warnings")) != noisy


def test_a_paired_row_on_few_pairs_says_so() -> None:
    """settling_time_s is NaN for a run that never settles: a row whose pairs are mostly
    dropped says on how many it rests, with a note; a row on half of them or more does not."""
    nan = math.nan
    few = paired_difference(np.array([1.0, nan, nan, nan, 2.0]),
                            np.array([1.5, 1.0, nan, 2.0, 2.5]))
    half = paired_difference(np.array([1.0, 2.0, nan, nan]), np.array([1.5, 2.5, 1.0, nan]))
    assert (few["n"], few["n_dropped"]) == (2, 3) and few_pairs(few)
    assert (half["n"], half["n_dropped"]) == (2, 2) and not few_pairs(half)
    assert pairs_cell(few) == "2 of 5 *" and pairs_cell(half) == "2 of 4"
    rows = [{"variant": "b", "metric": "settling_time_s", **few},
            {"variant": "b", "metric": "final_position_error_m", **half}]
    table = paired_table({"baseline": "a", "rows": rows})
    col = table.header.index("pairs")
    assert [r[col][0] for r in table.rows] == ["2 of 5 *", "2 of 4"]
    assert table.note is not None and FEW_PAIRS_NOTE in table.note
    assert FEW_PAIRS_NOTE not in (paired_table({"baseline": "a", "rows": rows[1:]}).note or "")


def test_compare_prints_the_pairs_of_each_row(tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    """In 0.5 s nothing settles (the robot starts 1 m off): the settling-time row rests on
    0 of 4 pairs and is marked; the final error's rests on all 4."""
    assert main(["compare", "paper-straight-ukf", "--vary", "estimation.pose_filter=ukf,ekf",
                 "--runs", "4", *SHORT, "--no-figures", "--out", str(tmp_path / "c")]) == 0
    lines = capsys.readouterr().out.splitlines()
    settle = next(line for line in lines if "settling time" in line)
    final = next(line for line in lines if "final position error" in line)
    assert "0 of 4 *" in settle and "4 of 4" in final and "*" not in final
    assert FEW_PAIRS_NOTE in lines


LATE = '''
import numpy as np

def late(t, e, ref, V, state, params, dt):
    if t > 0.05:
        raise RuntimeError("boom in my law")
    return np.stack([ref[:, 0], ref[:, 1], ref[:, 2], ref[:, 3]], axis=1)


class Filter:
    def __init__(self, ctx):
        self.x = np.zeros((ctx.n, 3))
        self.P = np.tile(np.eye(3), (ctx.n, 1, 1))

    def reset(self, x0, P0):
        self.x, self.P = x0.copy(), P0.copy()

    def predict(self, k, u, Q_u, dt):
        if k > 5:
            raise ValueError("boom in predict")

    def update(self, k, z, ok, model):
        return np.zeros(len(z), dtype=np.int64)


class ShortUpdate(Filter):
    def predict(self, k, u, Q_u, dt):
        pass

    def update(self, k, z, ok, model):
        return np.zeros(len(z) + 1, dtype=np.int64)
'''


@pytest.fixture
def user_code(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    (tmp_path / "mycode.py").write_text(LATE)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("DIFFDRIVE_ALLOW_CODE", "mycode")
    return tmp_path


def _law_run(out: Path, *flags: str) -> list[str]:
    return ["run", "paper-straight", *SHORT, "--set", "controller.kinematic=mycode:late",
            "--no-figures", "--out", str(out), *flags]


def test_a_law_error_is_one_line_and_debug_adds_the_traceback(
        user_code: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(_law_run(user_code / "a")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    line = err[0]
    assert "the kinematic law 'mycode:late', called at step 6 (t = 0.06 s)" in line
    assert "RuntimeError: boom in my law" in line and "--debug prints the traceback" in line
    for argv in (_law_run(user_code / "b", "--debug"), ["--debug", *_law_run(user_code / "c")]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err[0] == "Traceback (most recent call last):"
        # the user's own frame and error, then the one line last
        assert any(str(user_code / "mycode.py") in x for x in err)
        assert "RuntimeError: boom in my law" in err
        assert err[-1].startswith("diffdrive: error: the kinematic law 'mycode:late'")
        assert "--debug" not in err[-1]
    assert not any(user_code.glob("[abc]"))  # nothing written


@pytest.mark.parametrize("component, expect", [
    ("mycode:Filter", "the pose estimator 'mycode:Filter': predict() at step 6 (t = 0.06 s) "
                      "failed (ValueError: boom in predict)"),
    ("mycode:ShortUpdate", "the pose estimator 'mycode:ShortUpdate': update() of the pose "
                           "readings at step 10 (t = 0.1 s) failed (ValueError: returned "
                           "shape (2,), expected (1,))"),
])
def test_an_estimator_error_is_one_line(user_code: Path, capsys: pytest.CaptureFixture[str],
                                        component: str, expect: str) -> None:
    """A user's estimator that raises, or answers the wrong shape, mid-run: one line naming
    it, the call and the error, exit 2, nothing written (no traceback). (In a study's chunk
    the same line is the chunk's failure: docs/distributed.md.)"""
    out = user_code / "e"
    assert main(["run", "paper-straight-ukf", *SHORT, "--set",
                 f"estimation.pose_filter={component}", "--no-figures", "--out",
                 str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expect in err[0], err
    assert not out.exists()


def test_debug_on_an_input_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "paper-stright"]) == 2
    assert "Traceback" not in capsys.readouterr().err
    assert main(["run", "paper-stright", "--debug"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0] == "Traceback (most recent call last):"
    assert "ScenarioError" in "\n".join(err)
    assert err[-1].startswith("diffdrive: error: paper-stright: no such file or preset")
