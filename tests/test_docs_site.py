"""The documentation site builds with warnings as errors, and its API reference is the
docstrings' (mkdocs.yml, tools/site/hooks.py; issue 25).

``mkdocs build --strict`` fails on any warning: a docstring griffe cannot parse, a link to a
page or an anchor that does not exist (``validation:`` in mkdocs.yml), a link to a file of the
repository outside docs/ that does not exist (the hook's own check, tested directly below).
"""

from __future__ import annotations

import importlib.util
import logging
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_the_site_builds_strict_with_the_api_reference(tmp_path):
    site = tmp_path / "site"
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    # not --quiet: it hides the warnings from --strict's count, and the build passes
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict",
                           "-f", str(ROOT / "mkdocs.yml"), "-d", str(site)],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "WARNING" not in proc.stderr, proc.stderr[-4000:]
    # the home page is the README, its links rewritten to the pages
    home = (site / "index.html").read_text(encoding="utf-8")
    assert "batched over thousands of robots at once" in home
    assert 'href="api.html"' in home and 'src="img/pset-paths.png"' in home
    # the API reference: diffdrive.api.load's docstring, and a role turned into a link
    api = (site / "reference" / "api.html").read_text(encoding="utf-8")
    assert "A validated scenario from a preset name or a TOML file" in api
    assert 'href="sim.html#diffdrive.sim.engine.simulate"' in api
    sim = (site / "reference" / "sim.html").read_text(encoding="utf-8")
    assert "diffdrive.sim.budget.check" in sim
    for page in ("tutorial", "scenario", "api", "performance", "logs", "model"):
        assert (site / f"{page}.html").exists(), page


def _hooks():
    spec = importlib.util.spec_from_file_location("site_hooks", ROOT / "tools/site/hooks.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _page(src_uri: str) -> SimpleNamespace:
    return SimpleNamespace(file=SimpleNamespace(src_uri=src_uri))


def test_links_outside_docs_are_checked(caplog):
    pytest.importorskip("mkdocs")
    hooks = _hooks()
    config = {"docs_dir": str(ROOT / "docs")}
    md = ("[benchmarks/README.md](../benchmarks/README.md), [the loop](step.md#the-loop), "
          "[gone](../benchmarks/NO_SUCH.md)\n```\n[not a link](../x.md)\n```\n")
    with caplog.at_level(logging.WARNING, logger="mkdocs.hooks.diffdrive"):
        out = hooks.on_page_markdown(md, _page("performance.md"), config, None)
    assert out.startswith("`benchmarks/README.md`, [the loop](step.md#the-loop), ")
    assert "[not a link](../x.md)" in out  # code blocks are left alone
    assert [r.getMessage() for r in caplog.records] == [
        "docs/performance.md: link to ../benchmarks/NO_SUCH.md: no such file in the "
        "repository"]
    # the README as the home page: docs/… links become the pages' own
    home = hooks.on_page_markdown("[docs/step.md](docs/step.md) ![a](docs/img/pset-paths.png)",
                                  _page("index.md"), config, None)
    assert home == "[docs/step.md](step.md) ![a](img/pset-paths.png)"
