"""The command line: outputs, the output contract, and bad input (one line, exit 2)."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import pytest

from diffdrive.cli import main
from diffdrive.scenario import load_scenario, preset_names

CONTRACT_COLUMNS = ["t", "x", "y", "theta", "v", "omega", "x_ref", "y_ref", "theta_ref", "e_D",
                    "e_L", "e_theta", "v_cmd", "omega_cmd", "v_s", "tau_R", "tau_L", "V1"]
CONTRACT_METRICS = ["status", "final_position_error_m", "rmse_position_error_m", "max_abs_v_cmd",
                    "max_abs_omega_cmd", "max_abs_torque", "lyapunov_max_increase"]


def test_run_writes_the_contract(tmp_path, capsys):
    out = tmp_path / "r"
    assert main(["run", "paper-straight", "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert str(out.resolve()) in printed and "final position error" in printed
    m = json.loads((out / "metrics.json").read_text())
    for k in CONTRACT_METRICS:
        assert k in m
    assert m["status"] == "ok" and m["final_position_error_m"] < 5e-3
    with (out / "trajectory.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert set(CONTRACT_COLUMNS) <= set(rows[0])
    assert len(rows) == 1001 and float(rows[-1]["t"]) == pytest.approx(10.0)
    # the csv round-trips the metric exactly
    assert float(rows[-1]["position_error"]) == m["final_position_error_m"]
    figs = {p.name for p in (out / "figures").iterdir()}
    assert {"path.png", "errors.png", "velocities.png", "torques.png", "lyapunov.png"} <= figs
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp left


def test_set_overrides_and_json(tmp_path, capsys):
    out = tmp_path / "r"
    assert main(["run", "paper-straight", "--out", str(out), "--quiet", "--json", "--no-figures",
                 "--set", "controller.kinematic=backstepping", "--set", "duration=2"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["metrics"]["status"] == "ok"
    scn = json.loads((out / "scenario.json").read_text())
    assert scn["controller"]["kinematic"] == "backstepping" and scn["duration"] == 2


def test_existing_output_refused_then_overwritten(tmp_path, capsys):
    out = tmp_path / "r"
    args = ["run", "paper-straight", "--out", str(out), "--quiet", "--no-figures",
            "--set", "duration=0.5"]
    assert main(args) == 0
    before = (out / "metrics.json").read_text()
    assert main(args) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert (out / "metrics.json").read_text() == before
    assert main([*args, "--overwrite"]) == 0


def test_presets_lists_every_preset(capsys):
    assert main(["presets"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == len(preset_names()) >= 4
    assert any(line.startswith("paper-straight") for line in lines)


@pytest.mark.parametrize("name", preset_names())
def test_every_preset_validates(name):
    assert load_scenario(name).steps > 0


BAD = [
    (["--set", "controller.C2=abc"], "controller.C2"),
    (["--set", "dt=-0.01"], "dt"),
    (["--set", "dt=0"], "dt"),
    (["--set", "duration=nan"], "duration"),
    (["--set", "robot.m=-1"], "robot.m"),
    (["--set", "controller.kinematik=bioinspired"], "controller.kinematic"),
    (["--set", "controller.kinematic=pid"], "controller.kinematic"),
    (["--set", "robot.initial_pose=[0, 1]"], "robot.initial_pose"),
    (["--set", "reference.kind=spiral"], "reference"),
    (["--set", "reference.sped=2"], "reference.speed"),
    (["--set", "duration=0.001"], "duration"),
    (["--set", "robot.mode=kinematic"], "robot.mode"),
    (["--set", "nokey"], "nokey"),
    # the wheel-rate reference: its keys are named without the union's tag
    (["--set", "reference.kind=wheel_rates"], "unknown key 'reference.start'; known keys here"),
    (["--set", "reference={kind='wheel_rates', tims=[0, 1]}"], "did you mean 'reference.times'"),
    (["--set", "reference={kind='wheel_rates'}"], "controller.kinematic = \"feedforward\""),
]


@pytest.mark.parametrize(("extra", "key"), BAD, ids=[b[1] + str(i) for i, b in enumerate(BAD)])
def test_bad_input_is_one_line_exit_2(tmp_path, capsys, extra, key):
    out = tmp_path / "never"
    code = main(["run", "paper-straight", "--out", str(out), "--quiet", *extra])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1, err
    assert key in err and "Traceback" not in err
    assert not out.exists()


def test_bad_file(tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text("duration = 10\n[robot]\nmass = 3\n")
    assert main(["run", str(f), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert str(f) in err and "robot.mass" in err and "did you mean 'robot.m'" in err
    f.write_text("duration = [\n")
    assert main(["run", str(f)]) == 2
    assert "not valid TOML" in capsys.readouterr().err
    assert main(["run", "no-such-preset"]) == 2


def test_preset_name_wins_over_a_folder_of_that_name(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "paper-straight").mkdir()  # e.g. an old results folder
    assert main(["run", "paper-straight", "--set", "duration=0.5", "--out", "o", "--quiet",
                 "--no-figures"]) == 0
    assert main(["run", str(tmp_path / "paper-straight"), "--out", "p"]) == 2
    assert "is a folder" in capsys.readouterr().err


def test_console_script_exit_code(tmp_path):
    p = subprocess.run([sys.executable, "-m", "diffdrive.cli", "run", "paper-straight",
                        "--set", "dt=abc"], capture_output=True, text=True, cwd=tmp_path)
    assert p.returncode == 2 and "Traceback" not in p.stderr
    p = subprocess.run([sys.executable, "-m", "diffdrive.cli", "frobnicate"],
                       capture_output=True, text=True, cwd=tmp_path)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1


SLIDING = "diffdrive.examples.sliding_mode:sliding_mode"


def _write_law_scenario(path, law):
    path.write_text(f'[robot]\ninitial_pose = [0.0, 3.0, 0.0]\n[reference]\nkind = "line"\n'
                    f'start = [0.0, 4.0]\n[controller]\nkinematic = "{law}"\n'
                    f'[controller.params]\nQ1 = 1.5\n')


def test_a_user_law_in_a_toml_runs_through_every_command(tmp_path, capsys):
    """The sliding-mode law named in a TOML, compiled and plain-Python: run, montecarlo,
    compare and their reports, the same numbers from both loops."""
    out = {}
    for form in ("numba", "python"):
        scn = tmp_path / f"{form}.toml"
        _write_law_scenario(scn, SLIDING + ("_py" if form == "python" else ""))
        assert main(["run", str(scn), "--set", "duration=2", "--out", str(tmp_path / form),
                     "--quiet"]) == 0
        assert main(["montecarlo", str(scn), "--set", "duration=2", "--runs", "3", "--out",
                     str(tmp_path / f"{form}-mc"), "--quiet"]) == 0
        out[form] = json.loads((tmp_path / form / "metrics.json").read_text())
        with open(tmp_path / f"{form}-mc" / "runs.csv") as fh:
            out[form + "-mc"] = list(csv.DictReader(fh))
        assert (tmp_path / form / "report.html").exists()
        assert (tmp_path / f"{form}-mc" / "report.html").exists()
    printed = capsys.readouterr().out
    assert "engine: python (the kinematic law" in printed
    assert out["numba"]["engine"] == "compiled" and out["python"]["engine"] == "python"
    for key, value in out["numba"].items():
        if isinstance(value, float):
            assert out["python"][key] == pytest.approx(value, rel=1e-12, abs=1e-12), key
    for a, b in zip(out["numba-mc"], out["python-mc"], strict=True):
        for key in a:
            if key not in ("status", "run", "seed") and a[key] != "":
                assert float(b[key]) == pytest.approx(float(a[key]), rel=1e-12, abs=1e-12)
            else:
                assert a[key] == b[key]
    assert main(["compare", str(tmp_path / "numba.toml"), "--set", "duration=2", "--vary",
                 f"controller.kinematic={SLIDING},{SLIDING}_py,bioinspired", "--runs", "3",
                 "--out", str(tmp_path / "cmp"), "--quiet", "--json"]) == 0
    printed = capsys.readouterr()
    assert "controller.params ['Q1'] is not used" in printed.err  # by the built-in law
    assert (tmp_path / "cmp" / "report.html").exists()
    table = json.loads(printed.out)["table"]
    assert len(table) == 3
    numba_row, python_row = ({k: v for k, v in row.items() if k != "variant"}
                             for row in table[:2])
    assert numba_row == python_row


def test_the_cli_warns_of_an_inconsistent_estimator(tmp_path, capsys):
    assert main(["run", "paper-straight-ukf", "--set", "estimation.gate_prob=0.99", "--set",
                 "robot.torque_noise_std=3.0", "--set", "estimation.torque_noise_std=0.01",
                 "--out", str(tmp_path / "r"), "--quiet", "--no-figures"]) == 0
    printed = capsys.readouterr().out
    assert "warning: estimator inconsistent" in printed
    metrics = json.loads((tmp_path / "r" / "metrics.json").read_text())
    assert metrics["estimator_inconsistent"] == 1 and metrics["warnings"]


def _actions(parser):
    """Every (command path, argparse action) of the parser and its subcommands."""
    import argparse

    out = []
    stack = [((), parser)]
    while stack:
        path, p = stack.pop()
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                helps = {c.dest: c.help for c in a._choices_actions}
                for name, sub in a.choices.items():
                    out.append(((*path, name), helps.get(name)))
                    stack.append(((*path, name), sub))
            elif not isinstance(a, argparse._HelpAction):
                out.append(((*path, a.dest), a.help))
    return out


def test_help_covers_every_argument_and_command():
    """Each command and each argument of every command, including ones added later, has a
    help text that `--help` prints."""
    import argparse

    from diffdrive.cli import build_parser

    parser = build_parser()
    actions = _actions(parser)
    assert len(actions) > 30
    missing = [" ".join(path) for path, h in actions if not h or h == argparse.SUPPRESS]
    assert not missing, f"no help text: {missing}"


def test_version(capsys):
    from diffdrive import __version__

    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"diffdrive {__version__}"
    import importlib.metadata

    assert __version__ == importlib.metadata.version("diffdrive")  # one source: pyproject reads it


def test_json_output_is_strict_json(capsys) -> None:  # type: ignore[no-untyped-def]
    """--json never prints NaN or Infinity (not JSON): they are null, as in the files."""
    import json
    import math

    import numpy as np

    from diffdrive.cli import _print_json

    _print_json({"a": float("nan"), "b": [np.float64(np.inf), 1.5], "c": {"d": -math.inf}})
    out = capsys.readouterr().out

    def refuse(name: str) -> None:
        raise ValueError(name)

    assert json.loads(out, parse_constant=refuse) == {"a": None, "b": [None, 1.5],
                                                      "c": {"d": None}}


@pytest.mark.parametrize("name", ["speed-jump", "pset-trials", "plant-gap"])
def test_a_study_in_one_process_refuses_workers(name, capsys) -> None:  # type: ignore[no-untyped-def]
    """--workers would be ignored by these studies: refused with one line and exit 2."""
    from diffdrive.cli import main

    assert main(["study", name, "--workers", "2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"study {name}: --workers: this study runs in one process" in err[0]
