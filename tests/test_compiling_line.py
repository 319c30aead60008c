"""The one line a cold numba cache gets: needs_compile against files laid out as numba's cache
lays them, and the CLI printing it on a cold cache only."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from diffdrive import _jit, cli

LINE = "compiling the loop for this machine"


def _module(tmp_path: Path) -> Path:
    src = tmp_path / "loop.py"
    src.write_text("x = 1\n")
    (tmp_path / "__pycache__").mkdir()
    return src


def test_no_cache_needs_compiling(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    assert _jit.needs_compile(str(_module(tmp_path)), "run_chunk")


def test_a_fresh_index_is_a_warm_cache_and_a_stale_one_is_not(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    src = _module(tmp_path)
    nbi = tmp_path / "__pycache__" / "loop.run_chunk-1700.py311.nbi"
    nbi.write_bytes(b"")
    t = src.stat().st_mtime
    os.utime(nbi, (t + 5, t + 5))
    assert not _jit.needs_compile(str(src), "run_chunk")
    assert _jit.needs_compile(str(src), "replay_chunk")  # another function's cache
    os.utime(nbi, (t - 5, t - 5))  # the source edited since: numba recompiles
    assert _jit.needs_compile(str(src), "run_chunk")


def test_the_cache_under_numba_cache_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    src = _module(tmp_path)
    root = tmp_path / "cache"
    deep = root / "some" / "path"
    deep.mkdir(parents=True)
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(root))
    assert _jit.needs_compile(str(src), "run_chunk")
    (deep / "loop.run_chunk-9.py311.nbi").write_bytes(b"")
    assert not _jit.needs_compile(str(src), "run_chunk")


@pytest.mark.parametrize("cold", [True, False])
def test_the_cli_says_it_compiles_on_a_cold_cache_only(
        cold: bool, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    seen: list[str] = []

    def fake(source: str, name: str) -> bool:
        seen.append(name)
        return cold

    monkeypatch.setattr(_jit, "needs_compile", fake)
    assert cli.main(["run", "paper-straight", "--set", "duration=0.05", "--no-figures",
                     "--out", str(tmp_path / "o")]) == 0
    err = capsys.readouterr().err
    assert seen == ["run_chunk"]
    assert (LINE in err) == cold
