"""The Python snippets of docs/api.md's smoother and FilterPy sections run as written."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

API = Path(__file__).resolve().parents[2] / "docs" / "api.md"


def snippets() -> list[str]:
    text = API.read_text()
    part = text[text.index("### Smoothers") : text.index("## Output")]
    return re.findall(r"```python\n(.*?)```", part, flags=re.S)


@pytest.mark.parametrize("code", snippets(), ids=lambda c: c.splitlines()[1][:40])
def test_snippet_runs(code):
    exec(compile(code, str(API), "exec"), {})
