"""Shared fixtures."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

# benchmarks/ is a plain folder beside src/; make it importable for the tests that use it.
ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


@pytest.fixture(scope="session")
def demo_folder(tmp_path_factory: pytest.TempPathFactory
                ) -> tuple[Path, subprocess.CompletedProcess[str]]:
    """``diffdrive demo`` run once from the console script (about a minute), shared by the
    tests of the demo and of its report. Returns (results folder, the finished process)."""
    work = tmp_path_factory.mktemp("demo")
    out = work / "demo"
    p = subprocess.run([sys.executable, "-m", "diffdrive.cli", "demo", "--out", str(out),
                        "--quiet"], capture_output=True, text=True, timeout=600, cwd=work)
    return out, p
