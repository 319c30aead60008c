"""Users' components named by a scenario: resolution, and the one-line errors of bad ones."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from diffdrive.components import ComponentError, check_law, kinematic_law, resolve
from diffdrive.scenario import ScenarioError, load_scenario

SLIDING = "diffdrive.examples.sliding_mode:sliding_mode"


@pytest.fixture(autouse=True)
def _allow_the_test_modules(monkeypatch: pytest.MonkeyPatch) -> None:
    """The users' modules of these tests are allowed, as a user allows theirs (the refusal of
    a module not allowed is tested in tests/test_cli_trust.py); the CLI's subprocesses inherit
    it."""
    monkeypatch.setenv("DIFFDRIVE_ALLOW_CODE", "no_such_module_xyz,nosuchpkg_q,userlaws")


def test_resolves_module_attribute_and_entry_point() -> None:
    a = resolve(SLIDING, "kinematic")
    b = resolve("sliding_mode", "kinematic")  # the entry point the package registers
    assert a.target is b.target
    assert a.compiled and not resolve(SLIDING + "_py", "kinematic").compiled
    assert list(a.params) == ["Q1", "Q2", "P1", "P2", "k0", "phi"]


@pytest.mark.parametrize("name, message", [
    ("no_such_module_xyz:law", "cannot import module 'no_such_module_xyz'"),
    ("diffdrive.examples.sliding_mode:nope", "has no attribute 'nope'"),
    ("diffdrive.examples.sliding_mode:PARAMS", "is not callable"),
    ("not_registered_anywhere", "neither a built-in"),
])
def test_bad_references_raise_one_line(name: str, message: str) -> None:
    with pytest.raises(ComponentError, match=message) as info:
        resolve(name, "kinematic")
    assert "\n" not in str(info.value)


def test_a_kinematic_law_is_not_a_plant() -> None:
    with pytest.raises(ComponentError, match="is a kinematic component, not a plant one"):
        resolve(SLIDING, "plant")


def test_dry_call_checks_the_returned_shape() -> None:
    bad = kinematic_law()(lambda t, e, ref, V, s, p, dt: np.zeros((len(e), 3)))
    with pytest.raises(ComponentError, match=r"returned shape \(1, 3\), expected \(1, 4\)"):
        check_law(bad, np.zeros(1), np.ones(5))


def test_a_numba_law_of_the_wrong_signature_is_refused() -> None:
    import numba

    wrong = kinematic_law()(numba.njit(lambda a, b: (a, b, a, b)))
    with pytest.raises(ComponentError, match="does not compile for the documented kinematic"):
        check_law(wrong, np.zeros(1), np.ones(5))


def test_unknown_parameters_are_named() -> None:
    with pytest.raises(ScenarioError, match="unknown parameter 'Q9'"):
        s = load_scenario("paper-straight", [f"controller.kinematic={SLIDING}",
                                             "controller.params={Q9 = 1.0}"])
        from diffdrive.sim.engine import simulate

        simulate(s)


LAWS = '''
import numpy as np
from diffdrive import components

def wrong_shape(t, e, ref, V, state, params, dt):
    return np.zeros((len(e), 3))

def raises(t, e, ref, V, state, params, dt):
    raise RuntimeError("boom")
'''


@pytest.mark.parametrize("value, expect", [
    ("nosuchpkg_q:law", "cannot import module 'nosuchpkg_q'"),
    ("userlaws:missing", "has no attribute 'missing'"),
    ("userlaws:wrong_shape", "expected (1, 4)"),
    ("userlaws:raises", "a dry call with N = 1 failed (RuntimeError: boom)"),
])
def test_cli_bad_component_is_one_line_exit_2(tmp_path: Path, value: str, expect: str) -> None:
    (tmp_path / "userlaws.py").write_text(LAWS)
    scn = tmp_path / "mine.toml"
    scn.write_text(textwrap.dedent(f'''
        [controller]
        kinematic = "{value}"
    '''))
    out = subprocess.run([sys.executable, "-m", "diffdrive.cli", "run", str(scn), "--out",
                          str(tmp_path / "res")], capture_output=True, text=True,
                         cwd=tmp_path, env={**os.environ, "PYTHONPATH": os.pathsep.join(
                             [str(tmp_path), *filter(None, [os.environ.get("PYTHONPATH")])])})
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert "controller.kinematic" in lines[0] and expect in lines[0] and "mine.toml" in lines[0]
    assert not (tmp_path / "res").exists()
