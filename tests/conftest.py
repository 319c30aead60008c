"""Shared fixtures."""

from __future__ import annotations

import sys
from pathlib import Path

# benchmarks/ is a plain folder beside src/; make it importable for the tests that use it.
ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
