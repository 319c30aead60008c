"""Every code block of the user-facing docs runs, so that the docs cannot drift from the code.

The rule, for every Markdown file in ``DOCS``: each fenced ```python block runs, in the order of
the file, in one namespace per file (a later block uses an earlier one's names, as in a
notebook), in a fresh temporary folder, with matplotlib on its file backend. Each ```bash block
runs in bash (``set -euo pipefail``) in that folder, with this interpreter's ``bin`` first on
PATH, so that ``diffdrive`` and ``python`` are the ones under test. Other blocks (toml, text,
untagged) are not code here; docs/scenario.md's example is checked against the schema by
tests/scenario/test_scenario_doc.py.

A block is left out only when the line just before its fence is the marker

    <!-- snippet: skip: the reason -->

with a reason (for instance an installation command). A new section of docs/api.md is covered
without touching this file.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ["README.md", "docs/api.md", "docs/tutorial.md"]
# README.md's commands take about 30 s (its pset-trials study alone 13 s); docs/api.md (its
# studies on 10 runs and 500 particles) 2 s in the suite, 5 s alone, and the tutorial under one:
# those two run in the quick selection too (-m "not slow"). The blocks run here, once (only
# tests/envs/test_tracking.py runs api.md's Gymnasium example again, to check what it computes)
SLOW_DOCS = {"README.md"}
RUNS = ("python", "bash")
# what a doc's blocks must leave in their folder: the tutorial's figures
PRODUCES = {"docs/tutorial.md": ["path.png", "envelope.png", "final-error.png"]}
SKIP = re.compile(r"<!--\s*snippet:\s*skip:\s*(\S.*?)\s*-->")
FENCE = re.compile(r"^```(\S*)\s*$")


@dataclass
class Block:
    lang: str
    line: int          # 1-based line of the opening fence
    code: str
    skip: str | None   # the reason given by the marker, if any


def blocks(text: str) -> list[Block]:
    """The fenced blocks of a Markdown text, with their language and skip marker."""
    out: list[Block] = []
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        start, body = i, []
        i += 1
        while i < len(lines) and lines[i].rstrip() != "```":
            body.append(lines[i])
            i += 1
        prev = lines[start - 1].strip() if start else ""
        mark = SKIP.fullmatch(prev)
        out.append(Block(m.group(1).lower(), start + 1, "\n".join(body) + "\n",
                         mark.group(1) if mark else None))
        i += 1
    return out


def test_the_block_parser_and_the_skip_marker():
    text = ("x\n```python\na = 1\n```\n<!-- snippet: skip: installs -->\n```bash\npip x\n```\n"
            "```\nplain\n```\n<!-- snippet: skip -->\n```python\nb = 2\n```\n")
    got = [(b.lang, b.line, b.code, b.skip) for b in blocks(text)]
    assert got == [("python", 2, "a = 1\n", None), ("bash", 6, "pip x\n", "installs"),
                   ("", 9, "plain\n", None),
                   ("python", 13, "b = 2\n", None)]  # a marker without a reason skips nothing


@pytest.mark.parametrize("doc", [pytest.param(d, marks=pytest.mark.slow) if d in SLOW_DOCS
                                 else d for d in DOCS])
def test_every_code_block_runs(doc, tmp_path, monkeypatch):
    path = ROOT / doc
    runnable = [b for b in blocks(path.read_text()) if b.lang in RUNS]
    assert runnable, f"{doc} has no code blocks"
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    import matplotlib

    matplotlib.use("Agg")
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
           "MPLBACKEND": "Agg"}
    namespace: dict[str, object] = {"__name__": f"snippets:{doc}"}
    ran = 0
    for b in runnable:
        if b.skip is not None:
            continue
        where = f"{doc}:{b.line}"
        if b.lang == "python":
            try:
                exec(compile(b.code, where, "exec"), namespace)
            except Exception as exc:
                raise AssertionError(f"{where}: the python block fails: {exc!r}") from exc
        else:
            p = subprocess.run(["bash", "-c", "set -euo pipefail\n" + b.code], cwd=tmp_path,
                               env=env, capture_output=True, text=True, timeout=600)
            assert p.returncode == 0, f"{where}: the bash block fails:\n{p.stderr[-2000:]}"
        ran += 1
    assert ran, f"{doc}: every block is skipped"
    from PIL import Image

    for name in PRODUCES.get(doc, []):
        assert (tmp_path / name).is_file(), f"{doc} did not write {name}"
        with Image.open(tmp_path / name) as im:  # a real image, not an empty file
            assert im.format == "PNG" and min(im.size) >= 100, (name, im.format, im.size)
            lo, hi = im.convert("L").getextrema()
            assert hi - lo > 50, f"{name} is blank"
    import matplotlib.pyplot as plt

    plt.close("all")


def test_the_documented_simulate_signature_is_the_code_s():
    """docs/api.md writes simulate's full signature out; it must be the function's."""
    import inspect

    from diffdrive.sim.engine import simulate

    m = re.search(r"`(simulate\(scenario[^`]*\))`", (ROOT / "docs/api.md").read_text())
    assert m, "docs/api.md does not give simulate's signature"
    doc = m.group(1).replace("\n", " ")
    code = "simulate(" + ", ".join(
        p.name if p.default is inspect.Parameter.empty else f"{p.name}={p.default!r}"
        for p in inspect.signature(simulate).parameters.values()) + ")"
    assert " ".join(doc.split()) == code


def test_the_readme_names_the_commands_that_take_the_output_options():
    """README: "The commands that run or write results (`run`, …) take `--out DIR`, …"."""
    import argparse

    from diffdrive.cli import build_parser

    m = re.search(r"The commands that run or write results \(([^)]*)\) take\s+`--out DIR`, "
                  r"`--overwrite`, `--quiet` and `--json`", (ROOT / "README.md").read_text())
    assert m, "README.md no longer says which commands take --out"
    named = set(re.findall(r"`(\w+)`", m.group(1)))
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    having = {name for name, p in sub.choices.items()
              if {"--out", "--overwrite", "--quiet", "--json"} <= set(p._option_string_actions)}
    assert named == having
