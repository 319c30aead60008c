"""What a stranger's scenario file may do, and how the CLI ends when it is stopped: a name is a
name (never a path), signals end a run like Ctrl-C, and bad input is one line with exit 2."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from diffdrive.cli import main


def _tree(root: Path) -> set[Path]:
    return {p.relative_to(root) for p in root.rglob("*")}


@pytest.mark.parametrize("name, folder", [
    ("../../../escaped-name", "_._._escaped-name"),
    ("/tmp/diffdrive-absolute-name", "_tmp_diffdrive-absolute-name"),
    ("a/b", "a_b"),
    ("nul\\u0000name", "nul_name"),
])
def test_a_scenario_name_is_a_folder_name_not_a_path(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
        name: str, folder: str) -> None:
    """results/<safe name>-<time> under the working folder, and nothing anywhere else."""
    work = tmp_path / "w1" / "w2" / "w3"
    work.mkdir(parents=True)
    scn = work / "named.toml"
    scn.write_text(f'name = "{name}"\nduration = 0.2\n')
    before = _tree(tmp_path)
    absolute = Path("/tmp/diffdrive-absolute-name")
    existed = absolute.exists() or any(absolute.parent.glob("diffdrive-absolute-name-*"))
    monkeypatch.chdir(work)
    assert main(["run", str(scn), "--no-figures", "--quiet", "--json"]) == 0, \
        capsys.readouterr().err
    out = Path(json.loads(capsys.readouterr().out)["out"])
    assert out.parent == Path("results") and out.name.startswith(f"{folder}-"), out
    new = _tree(tmp_path) - before
    assert all(p.parts[:4] == ("w1", "w2", "w3", "results") for p in new), sorted(new)
    assert (work / out / "metrics.json").is_file()
    if not existed:
        assert not any(absolute.parent.glob("diffdrive-absolute-name*"))


@pytest.mark.parametrize("signame", ["SIGTERM", "SIGHUP"])
def test_a_signal_mid_run_ends_it_like_ctrl_c(tmp_path: Path, signame: str) -> None:
    """SIGTERM (timeout, SLURM, docker stop) or SIGHUP sent while `run` streams its trajectory
    into the temporary folder: one line, exit 128 + the signal's number, and neither the
    temporary folder nor the claim file nor the results folder is left."""
    import os
    import signal
    import subprocess
    import sys
    import time

    signum = getattr(signal, signame)
    out = tmp_path / "res"
    src = Path(__file__).resolve().parents[1] / "src"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(src), *filter(None, [os.environ.get("PYTHONPATH")])])}
    # 2·10⁶ rows: streamed to trajectory.csv for far longer than the test waits
    p = subprocess.Popen([sys.executable, "-m", "diffdrive.cli", "run", "paper-straight",
                          "--set", "duration=20000", "--out", str(out), "--no-figures",
                          "--quiet", "--no-budget"], stderr=subprocess.PIPE, text=True,
                         env=env, cwd=tmp_path)
    try:
        deadline = time.monotonic() + 300
        while not list(tmp_path.glob(".res.tmp-*/trajectory.csv")):
            assert p.poll() is None, p.communicate()[1]
            assert time.monotonic() < deadline, "the run never started writing"
            time.sleep(0.05)
        assert (tmp_path / ".res.claim").exists()
        p.send_signal(signum)
        _, err = p.communicate(timeout=300)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 128 + signum, err
    assert err.strip().splitlines() == [f"diffdrive: stopped by {signame}; no results were "
                                        "written"]
    assert sorted(x.name for x in tmp_path.iterdir()) == []


LATE = '''
import sys
import numpy as np

def _command(e):
    return np.tile([0.5, 0.0, 0.0, 0.0], (len(e), 1))

def raises_later(t, e, ref, V, state, params, dt):
    if t > 0.05:
        raise RuntimeError("boom at t > 0.05")
    return _command(e)

def wrong_shape_later(t, e, ref, V, state, params, dt):
    return np.zeros((len(e), 3)) if t > 0.05 else _command(e)

def exits_later(t, e, ref, V, state, params, dt):
    if t > 0.05:
        sys.exit(0)
    return _command(e)

def exits_at_once(t, e, ref, V, state, params, dt):
    raise SystemExit(0)
'''


@pytest.mark.parametrize("law, expect", [
    ("raises_later", "failed (RuntimeError: boom at t > 0.05)"),
    ("wrong_shape_later", "returned shape (1, 3), expected (1, 4)"),
    ("exits_later", "failed (SystemExit: 0)"),
    ("exits_at_once", "a dry call with N = 1 failed (SystemExit: 0)"),
])
def test_a_law_that_fails_during_the_run_is_one_line_exit_2(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
        law: str, expect: str) -> None:
    """The dry call (N = 1, t = 0) passes for the first three; the run's step then fails.
    SystemExit(0) from a law never ends the process with status 0 and nothing written."""
    (tmp_path / "latelaws.py").write_text(LATE)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("DIFFDRIVE_ALLOW_CODE", "latelaws")
    out = tmp_path / "res"
    code = main(["run", "paper-straight", "--set", "duration=0.5", "--set",
                 f"controller.kinematic=latelaws:{law}", "--no-figures", "--quiet", "--out",
                 str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, err
    assert len(err) == 1 and expect in err[0] and f"latelaws:{law}" in err[0], err
    if law != "exits_at_once":
        assert "at step 6 (t = 0.06 s)" in err[0], err
    assert not out.exists() and list(tmp_path.glob(".res*")) == []


SIDE = '''
import os
import numpy as np
open(os.environ["SIDE_EFFECT_FILE"], "w").write("imported")

def my_law(t, e, ref, V, state, params, dt):
    return np.tile([0.5, 0.0, 0.0, 0.0], (len(e), 1))
'''


def _side(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    (tmp_path / "sidefx.py").write_text(SIDE)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("SIDE_EFFECT_FILE", str(tmp_path / "imported.txt"))
    monkeypatch.delenv("DIFFDRIVE_ALLOW_CODE", raising=False)
    return tmp_path / "imported.txt"


@pytest.mark.parametrize("key, value", [
    ("controller.kinematic", "sidefx:my_law"),
    ("reference.function", "code:interact"),
    ("estimation.pose_filter", "sidefx:my_law"),
])
def test_a_module_outside_diffdrive_is_refused_unless_allowed(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
        key: str, value: str) -> None:
    """Not imported (no side effect), one line that says how to allow it, exit 2."""
    marker = _side(tmp_path, monkeypatch)
    scn = tmp_path / "stranger.toml"
    table, _, leaf = key.rpartition(".")
    body = (f'[reference]\nkind = "custom"\nfunction = "{value}"\n' if table == "reference"
            else f'[{table}]\n{leaf} = "{value}"\n')
    scn.write_text("duration = 0.3\n" + body)
    assert main(["run", str(scn), "--no-figures", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    module = value.split(":")[0]
    assert len(err) == 1, err
    assert f"pass --allow-code {module} or set DIFFDRIVE_ALLOW_CODE={module}" in err[0], err
    assert str(scn) in err[0] and "outside diffdrive" in err[0]
    assert not marker.exists() and not (tmp_path / "o").exists()


def test_allow_code_and_the_environment_variable_allow_it(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    marker = _side(tmp_path, monkeypatch)
    argv = ["run", "paper-straight", "--set", "duration=0.3", "--set",
            "controller.kinematic=sidefx:my_law", "--no-figures", "--quiet"]
    assert main([*argv, "--allow-code", "other", "--allow-code", "sidefx", "--out",
                 str(tmp_path / "a")]) == 0
    assert marker.exists()
    import os

    assert "DIFFDRIVE_ALLOW_CODE" not in os.environ  # the flag's allowance ends with the command
    monkeypatch.setenv("DIFFDRIVE_ALLOW_CODE", "x, sidefx")
    assert main([*argv, "--out", str(tmp_path / "b")]) == 0
    monkeypatch.setenv("DIFFDRIVE_ALLOW_CODE", "sidefx_not")
    assert main([*argv, "--out", str(tmp_path / "c")]) == 2  # a name, not a prefix
    capsys.readouterr()


def test_a_scenario_folder_holds_its_own_components(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    """"./laws.py:my_law" is the file beside the scenario, from any working folder, with no
    PYTHONPATH; it still needs the allow (its stem)."""
    marker = _side(tmp_path, monkeypatch)
    folder = tmp_path / "project"
    folder.mkdir()
    (folder / "laws.py").write_text(SIDE)
    (tmp_path / "sidefx.py").unlink()
    (folder / "mine.toml").write_text('duration = 0.3\n[controller]\nkinematic = '
                                      '"./laws.py:my_law"\n')
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    argv = ["run", str(folder / "mine.toml"), "--no-figures", "--quiet", "--json"]
    assert main([*argv, "--out", "o1"]) == 2
    err = capsys.readouterr().err
    assert "pass --allow-code laws or set DIFFDRIVE_ALLOW_CODE=laws" in err
    assert not marker.exists()
    assert main([*argv, "--allow-code", "laws", "--out", "o2"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["metrics"]["engine"] == "python" and marker.exists()
    written = json.loads((work / "o2" / "scenario.json").read_text())
    assert written["controller"]["kinematic"] == f"{folder / 'laws.py'}:my_law"


def test_an_interrupt_dropped_inside_a_callback_still_stops_the_run(tmp_path: Path) -> None:
    """numba's compiler calls Python from C, and an interrupt raised there is printed and
    dropped: the one the handler recorded is raised again before the results are committed,
    so the command ends as an interrupted one (exit 128 + the signal, nothing written). The
    recorded-but-dropped interrupt is what a signal during compilation leaves."""
    import signal

    from diffdrive.cli import Stopped, main
    from diffdrive.sim import output

    out = tmp_path / "res"
    output.note_stop(Stopped(signal.SIGTERM))  # raised where it was dropped, as in a callback
    assert main(["run", "paper-straight", "--set", "duration=0.1", "--out", str(out),
                 "--quiet", "--no-figures"]) == 128 + signal.SIGTERM
    assert not out.exists() and not list(tmp_path.glob(".res*"))
    # once it ended a command, nothing is pending: the next run writes its results
    assert main(["run", "paper-straight", "--set", "duration=0.1", "--out", str(out),
                 "--quiet", "--no-figures"]) == 0
    assert (out / "metrics.json").is_file()


def test_a_dropped_interrupt_is_not_printed_as_an_error(monkeypatch: pytest.MonkeyPatch) -> None:
    """While a command runs, an interrupt Python could not raise (inside a C callback) is not
    handed to the unraisable hook, since it is raised again; any other unraisable error
    still is."""
    import signal
    import sys
    from types import SimpleNamespace

    from diffdrive.cli import Stopped, _stop_on_signals

    seen: list[BaseException] = []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: seen.append(u.exc_value))

    def args(exc: BaseException) -> SimpleNamespace:
        return SimpleNamespace(exc_type=type(exc), exc_value=exc, exc_traceback=None,
                               err_msg="Exception ignored in", object=None)

    boom = ValueError("boom")
    with _stop_on_signals():
        sys.unraisablehook(args(Stopped(signal.SIGTERM)))
        sys.unraisablehook(args(KeyboardInterrupt()))
        sys.unraisablehook(args(boom))
    assert seen == [boom]
