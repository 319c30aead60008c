"""The loader's refusals that used to be tracebacks or silent coercions: strict types (as
docs/scenario.md promises), a file nested too deeply, a TOML date, a reference whose
derivatives overflow. Each is one line and exit 2 from the CLI."""

from __future__ import annotations

from pathlib import Path

import pytest

from diffdrive.cli import main
from diffdrive.scenario import ScenarioError, load_scenario


@pytest.mark.parametrize("text, key, shown, expected", [
    ("dt = true\n", "dt", "True", "a valid number"),
    ('dt = "0.02"\n', "dt", "'0.02'", "a valid number"),
    ("[estimation]\nenabled = 1\n", "estimation.enabled", "1", "a valid boolean"),
    ("seed = 1.0\n", "seed", "1.0", "a valid integer"),
    ("seed = true\n", "seed", "True", "a valid integer"),
    ("[controller]\nC2 = false\n", "controller.C2", "False", "a valid number"),
])
def test_wrong_types_in_a_file_are_refused(tmp_path: Path, text: str, key: str, shown: str,
                                           expected: str) -> None:
    path = tmp_path / "typed.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(str(path))
    assert str(info.value) == (f"{path}: key '{key}' = {shown}: expected input should be "
                               f"{expected}")


@pytest.mark.parametrize("override, key", [("seed=true", "seed"), ("dt=true", "dt"),
                                           ('dt="0.02"', "dt"),
                                           ("estimation.enabled=1", "estimation.enabled")])
def test_wrong_types_from_set_are_refused(override: str, key: str) -> None:
    with pytest.raises(ScenarioError, match=rf"\(with --set\): key '{key}' = .*: expected"):
        load_scenario("paper-straight", [override])


def test_right_types_still_load() -> None:
    """An integer is a float's value; arrays are tuples' values; booleans are booleans."""
    s = load_scenario("paper-straight", ["duration=2", "robot.initial_pose=[0, 1, 0]",
                                         "estimation.enabled=true", "seed=7"])
    assert s.duration == 2.0 and isinstance(s.duration, float)
    assert s.robot.initial_pose == (0.0, 1.0, 0.0) and s.seed == 7


def test_deeply_nested_toml_is_one_line(tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "deep.toml"
    path.write_text("x = " + "[" * 5000 + "]" * 5000 + "\n")
    assert main(["run", str(path), "--out", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        f"diffdrive: error: {path}: nested too deeply to read; expected a scenario's tables "
        "and arrays"]
    assert main(["run", "paper-straight", "--set", "x=" + "[" * 5000, "--out",
                 str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nested too deeply to read" in err[0], err
    assert not (tmp_path / "o").exists()


def test_a_toml_date_is_one_line(tmp_path: Path) -> None:
    path = tmp_path / "dated.toml"
    path.write_text("description = 2024-01-02\n")
    with pytest.raises(ScenarioError, match="key 'description' = 2024-01-02: a TOML date"):
        load_scenario(str(path))


@pytest.mark.parametrize("text, key", [
    ('[reference]\nkind = "circle"\nradius = 1e-300\n', "reference.radius = 1e-300"),
    ('[reference]\nkind = "figure8"\nperiod = 1e-300\n', "reference.period = 1e-300"),
])
def test_a_reference_whose_jerk_overflows_is_one_line(tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str],
                                                      text: str, key: str) -> None:
    """It was an OverflowError from the reference's derivatives once the run started."""
    path = tmp_path / "tiny.toml"
    path.write_text(text)
    assert main(["run", str(path), "--no-figures", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"diffdrive: error: {path}: {key}"), err
    assert "beyond a float's range" in err[0]
    assert not (tmp_path / "o").exists()
