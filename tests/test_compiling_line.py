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


def test_the_rule_is_numbas_own_a_touched_source_keeps_its_cache(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Against numba itself: a module whose cached function numba compiled, its file's time
    renewed with the same bytes (what a reinstall does), is loaded from the cache by numba and
    is warm to needs_compile; its bytes changed, numba recompiles and needs_compile says so."""
    import subprocess
    import sys

    mod = tmp_path / "tinyloop.py"
    mod.write_text("import numba\n\n\n@numba.njit(cache=True)\ndef run_chunk(x):\n"
                   "    return x + 1\n")
    probe = ("import sys; sys.path.insert(0, sys.argv[1]); import tinyloop; "
             "tinyloop.run_chunk(1); print(sum(tinyloop.run_chunk.stats.cache_hits.values()))")

    def hits() -> int:
        out = subprocess.run([sys.executable, "-c", probe, str(tmp_path)], check=True,
                             capture_output=True, text=True)
        return int(out.stdout.split()[-1])

    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)  # the subprocesses inherit this
    assert hits() == 0 and not _jit.needs_compile(str(mod), "run_chunk")
    t = mod.stat().st_mtime + 60
    os.utime(mod, (t, t))  # newer than the index, the same bytes
    assert not _jit.needs_compile(str(mod), "run_chunk")
    assert hits() == 1  # numba agrees: loaded from the cache
    mod.write_text(mod.read_text().replace("x + 1", "x + 2"))
    assert _jit.needs_compile(str(mod), "run_chunk")
    assert hits() == 0  # numba agrees: compiled again
