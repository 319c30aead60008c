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
