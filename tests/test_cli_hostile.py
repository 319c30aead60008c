"""Hostile but well-typed values: every CLI run ends in one of two ways.

Either exit 0 with every member's status ok, diverged or left_arena, or exit 2 with exactly
one line on stderr that names the key (or the budget's --no-budget) and no output folder left
behind. Never a traceback, never a hang: each example has a wall-clock bound.
"""

from __future__ import annotations

import csv
import itertools
import json
import signal
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from diffdrive.cli import main
from diffdrive.scenario.schema import LIMIT

STATUSES = {"ok", "diverged", "left_arena"}
WALL_S = 60  # per example: far above what the short runs need, far below a hang
_ids = itertools.count()


class Hang(BaseException):
    """Raised by the alarm: not an Exception, so nothing on the way can swallow it."""


@contextmanager
def wall_clock(seconds: float) -> Iterator[None]:
    def alarm(signum: int, frame: object) -> None:
        raise Hang(f"still running after {seconds} s")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def run_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    capsys.readouterr()
    with wall_clock(WALL_S):
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse --help and the like
            code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


def statuses(command: str, out: Path) -> list[str]:
    if command == "run":
        return [json.loads((out / "metrics.json").read_text())["status"]]
    with (out / "runs.csv").open() as fh:
        return [row["status"] for row in csv.DictReader(fh)]


def check_outcome(command: str, code: int, err: str, out: Path, names: list[str]) -> None:
    """Exit 0 with valid statuses, or exit 2 with one line naming one of ``names``."""
    assert "Traceback" not in err
    if code == 0:
        got = statuses(command, out)
        assert got and set(got) <= STATUSES, got
        return
    assert code == 2, (code, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("diffdrive: "), lines[0]
    assert any(n in lines[0] for n in names), (names, lines[0])
    assert not out.exists()
    assert not [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")]


# -------------------------------------------------------------------------- the values
TINY = 5e-324  # the smallest subnormal
HUGE = sys.float_info.max
# inside the schema's bounds (three times as likely) and beyond them
INSIDE = [TINY, 1e-300, 1e-9, 0.5, 1.0, 1e6, LIMIT]
BEYOND = [LIMIT * 1.5, 1e200, HUGE]


def signed() -> st.SearchStrategy[float]:
    mags = st.sampled_from([0.0, *INSIDE] * 3 + BEYOND)
    return st.builds(lambda m, s: m * s, mags, st.sampled_from([1, -1]))


def non_negative() -> st.SearchStrategy[float]:
    return st.sampled_from([0.0, *INSIDE] * 3 + BEYOND)


def positive() -> st.SearchStrategy[float]:
    return st.sampled_from(INSIDE * 3 + [0.0, *BEYOND])


def among(inside: list[float], beyond: list[float]) -> st.SearchStrategy[float]:
    return st.sampled_from(inside * 3 + beyond)


def vector(n: int, elem: st.SearchStrategy[float]) -> st.SearchStrategy[list[float]]:
    return st.lists(elem, min_size=n, max_size=n)


# key → values; vectors are written as TOML arrays
KEYS: dict[str, st.SearchStrategy[object]] = {
    "robot.initial_pose": vector(3, signed()),
    "robot.initial_velocity": vector(2, signed()),
    "robot.initial_pose_std": vector(3, non_negative()),
    "robot.torque_noise_std": non_negative(),
    "robot.slip_std": non_negative(),
    "robot.m": positive(),
    "robot.l": positive(),
    "robot.tau_max": positive(),
    "reference.start": vector(2, signed()),
    "reference.heading": signed(),
    "reference.speed": positive(),
    "controller.C1": signed(),
    "controller.C2": signed(),
    "controller.C3": signed(),
    "controller.A": positive(),
    "controller.B": positive(),
    "controller.C4": positive(),
    "controller.v_max": positive(),
    "sensors.pose.sigma_xy": non_negative(),
    "sensors.pose.sigma_theta": non_negative(),
    "sensors.encoders.sigma_v": non_negative(),
    "estimation.alpha": among([1e-4, 1e-3, 1.0, 1e3], [1e-300, 1e6, HUGE]),
    "estimation.beta": among([0.0, 2.0, 1e3], [1e6, HUGE]),
    "estimation.kappa": among([-2.999, 0.0, 1e3], [-3.0, -1e6, HUGE]),
    "estimation.initial_error_std": vector(3, non_negative()),
    "estimation.process_pose_std": vector(3, non_negative()),
}


def toml(value: object) -> str:
    if isinstance(value, list):
        return "[" + ", ".join(toml(v) for v in value) + "]"
    return repr(float(value))  # type: ignore[arg-type]


# dt from tiny to huge; a few steps (runs), or so many that the budget must refuse
DTS = [1e-300, 1e-9, 1e-3, 0.01, 0.1, 1.0, 1e3, 1e300]
STEPS = [1, 2, 10, 50, 1, 10, 10**9, 10**15]


@settings(max_examples=24, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(
    command=st.sampled_from(["run", "montecarlo"]),
    preset=st.sampled_from(["paper-straight", "paper-straight-ukf", "pset-trial-5"]),
    keys=st.lists(st.sampled_from(sorted(KEYS)), min_size=1, max_size=3, unique=True),
    data=st.data(),
    dt=st.sampled_from(DTS),
    steps=st.sampled_from(STEPS),
    runs=st.sampled_from([1, 3, 1, 3, 10**9, 10**12]),  # 10⁹ runs: 320 GB of results
    every_step=st.booleans(),
)
def test_hostile_values_end_in_exit_0_or_one_line(tmp_path_factory, capsys, command, preset,
                                                   keys, data, dt, steps, runs, every_step):
    if preset.startswith("pset"):  # an open-loop wheel-rate programme: no line to set
        keys = [k for k in keys if not k.startswith("reference.")]
    values = {k: data.draw(KEYS[k], label=k) for k in keys}
    out = tmp_path_factory.getbasetemp() / "hostile" / f"out{next(_ids)}"
    out.parent.mkdir(exist_ok=True)
    argv = [command, preset, "--out", str(out), "--quiet", "--set", f"dt={dt!r}",
            "--set", f"duration={dt * steps!r}"]
    if every_step:  # sensors at 1/dt, so that any dt is a whole number of sensor periods
        argv += ["--set", f"sensors.encoders.rate_hz={1 / dt!r}",
                 "--set", f"sensors.pose.rate_hz={1 / dt!r}"]
    for k, v in values.items():
        argv += ["--set", f"{k}={toml(v)}"]
    if command == "run":
        argv.append("--no-figures")
    else:
        argv += ["--runs", str(runs)]
    code, _, err = run_cli(argv, capsys)
    event(f"exit {code}" + (f": {err.split(':')[1].strip()}" if code else ""))
    check_outcome(command, code, err, out, [*keys, "dt", "duration", "--no-budget", "--runs"])


# ---------------------------------------------------------------------- explicit examples
def test_a_pose_of_1e200_is_refused_naming_the_key(tmp_path, capsys):
    out = tmp_path / "o"
    code, _, err = run_cli(["run", "paper-straight", "--set", "robot.initial_pose=[1e200, 0, 0]",
                            "--out", str(out), "--quiet"], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "robot.initial_pose" in err and "1e+200" in err and "1000000000" in err
    assert not out.exists()


def test_values_at_the_limit_run_and_diverge(tmp_path, capsys):
    out = tmp_path / "o"
    code, _, err = run_cli(["run", "paper-straight", "--set", f"robot.initial_pose=[{LIMIT!r}, "
                            f"{-LIMIT!r}, {LIMIT!r}]", "--set", "duration=0.1", "--out",
                            str(out), "--quiet", "--no-figures"], capsys)
    assert code == 0, err
    assert statuses("run", out) == ["diverged"]


def test_tiny_dt_and_a_long_duration_are_refused_by_the_budget(tmp_path, capsys):
    out = tmp_path / "o"
    code, _, err = run_cli(["run", "paper-straight", "--set", "dt=1e-9", "--set",
                            "duration=1e6", "--out", str(out), "--quiet"], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert err.startswith("diffdrive: refused: ") and "--no-budget" in err
    assert "1e15 steps" in err and "day" in err
    assert not out.exists()


@pytest.mark.parametrize("command", [
    ["montecarlo", "paper-straight"],
    ["compare", "paper-straight", "--vary", "controller.C3=1,2"],
    ["study", "pset-trials"],
    ["study", "paper"],
])
def test_runs_beyond_memory_are_refused(tmp_path, capsys, command):
    out = tmp_path / "o"
    code, _, err = run_cli([*command, "--runs", str(10**12), "--out", str(out), "--quiet"],
                           capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "1e12 runs" in err and "memory" in err and "--no-budget" in err
    assert not out.exists()


def test_set_duration_override_of_a_study_is_budgeted(tmp_path, capsys):
    code, _, err = run_cli(["study", "speed-jump", "--set", "duration=1e9", "--out",
                            str(tmp_path / "o"), "--quiet"], capsys)
    assert code == 2 and "12 runs × 100000000000 steps" in err and "--no-budget" in err


class _Budgeted(Exception):
    """Raised by the stand-in budget check: the command got that far, nothing ran."""


# the commands that simulate, with what they need to get to the budget check
SIMULATING = {
    "run": ["run", "paper-straight", "--quiet"],
    "montecarlo": ["montecarlo", "paper-straight", "--runs", "2", "--quiet"],
    "compare": ["compare", "paper-straight", "--vary", "controller.C2=1,2", "--runs", "2",
                "--quiet"],
    "sweep": ["sweep", "paper-straight", "--grid", "controller.C2=1,2", "--runs", "2",
              "--quiet"],
    "tune": ["tune", "paper-straight", "--param", "controller.C2=1..2", "--trials", "2",
             "--quiet"],
    "demo": ["demo", "--quiet"],
    "record": ["record", "paper-straight-ukf"],  # --out is the log file
}
NOT_SIMULATING = {"report", "estimate", "fit", "import", "presets", "show"}  # logs or files


def test_every_simulating_command_takes_no_budget(tmp_path, monkeypatch):
    """Every command of the parser is one or the other, and each simulating one (every study
    included) hands the budget check enabled=True, or False with --no-budget."""
    import argparse

    from diffdrive import cli

    sub = next(a for a in cli.build_parser()._actions
               if isinstance(a, argparse._SubParsersAction))
    assert set(sub.choices) == set(SIMULATING) | NOT_SIMULATING | {"study"}
    study = sub.choices["study"]._option_string_actions
    names = next(a.choices for a in sub.choices["study"]._actions if a.dest == "name")
    assert "--no-budget" in study
    seen: list[bool] = []
    outs: list[object] = []

    def check(work: object, enabled: bool = True, out: object = None) -> None:
        seen.append(enabled)
        outs.append(out)  # where the disk is checked: the results folder
        raise _Budgeted

    monkeypatch.setattr(cli, "check_budget", check)
    excerpt = Path(__file__).resolve().parent / "data" / "mrclam" / "MRCLAM_Dataset6_excerpt"
    data = {"mrclam": [str(excerpt), "--robots", "1"]}  # the study of a dataset folder
    argvs = [*SIMULATING.values(),
             *(["study", n, *data.get(n, []), "--quiet"] for n in sorted(names))]
    for i, argv in enumerate(argvs):
        for flag, want in (([], True), (["--no-budget"], False)):
            seen.clear()
            outs.clear()
            with pytest.raises(_Budgeted):
                main([*argv, *flag, "--out", str(tmp_path / f"o{i}{want}.csv")])
            assert seen == [want], argv
            assert outs == [tmp_path / f"o{i}{want}.csv"], argv
    assert not list(tmp_path.iterdir())  # refused before anything was written


def test_no_budget_lets_a_refused_run_through(tmp_path, capsys):
    # 2e4 steps of 1e-5 s: fine by any measure, but refused under a budget of 1 byte
    from diffdrive.sim import budget

    out = tmp_path / "o"
    argv = ["run", "paper-straight", "--set", "dt=1e-5", "--set", "duration=0.2",
            "--out", str(out), "--quiet", "--no-figures"]
    old = budget.available_memory
    budget.available_memory = lambda: 1  # type: ignore[assignment]
    try:
        code, _, err = run_cli(argv, capsys)
        assert code == 2 and "memory" in err and not out.exists()
        code, _, err = run_cli([*argv, "--no-budget"], capsys)
    finally:
        budget.available_memory = old  # type: ignore[assignment]
    assert code == 0, err
    assert statuses("run", out) == ["ok"]


def test_zero_noise_everywhere_runs(tmp_path, capsys):
    out = tmp_path / "o"
    zero = ["robot.initial_pose_std=[0, 0, 0]", "robot.torque_noise_std=0",
            "robot.slip_std=0", "sensors.pose.sigma_xy=0", "sensors.pose.sigma_theta=0",
            "sensors.encoders.sigma_v=0", "sensors.encoders.sigma_omega=0",
            "estimation.process_pose_std=[0, 0, 0]", "estimation.initial_error_std=[0, 0, 0]",
            "duration=1"]
    argv = ["montecarlo", "paper-straight-ukf", "--runs", "3", "--out", str(out), "--quiet"]
    for z in zero:
        argv += ["--set", z]
    code, _, err = run_cli(argv, capsys)
    assert code == 0, err
    assert statuses("montecarlo", out) == ["ok"] * 3


@pytest.mark.parametrize("argv, name", [
    (["montecarlo", "paper-straight", "--seed", "-1"], "--seed"),
    (["montecarlo", "paper-straight", "--keep", "-3"], "--keep"),
    (["montecarlo", "paper-straight", "--runs", "0"], "--runs"),
    (["run", "paper-straight", "--set", "duration=1e300", "--set", "dt=1e-300"], "duration"),
    (["run", "paper-straight-ukf", "--set", "sensors.pose.rate_hz=1e-300"],
     "sensors.pose.rate_hz"),
    (["run", "paper-straight-ukf", "--set", "dt=1e-300", "--set", "duration=1e-299"],
     "sensors.encoders.rate_hz"),
    (["run", "paper-straight-ukf", "--set", "estimation.alpha=1e-300"], "estimation.alpha"),
    (["run", "paper-straight", "--set", "controller.C1=1e300"], "controller.C1"),
    (["run", "paper-straight", "--set", "reference.speed=1e300"], "reference.speed"),
])
def test_more_hostile_values_get_one_line(tmp_path, capsys, argv, name):
    out = tmp_path / "o"
    code, _, err = run_cli([*argv, "--out", str(out), "--quiet"], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert name in err
    assert not out.exists()
