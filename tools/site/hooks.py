"""MkDocs hooks of the documentation site (mkdocs.yml, ``hooks:``).

- The home page is README.md: added to the site as ``index.md``, its links to ``docs/…``
  rewritten to the pages they name.
- The API reference is generated: one page per subpackage of ``diffdrive`` (``API_PAGES``),
  each the package's docstring and then every public module of it (no leading underscore),
  rendered by mkdocstrings from the docstrings; a module added later appears without editing
  anything here.
- Relative links are checked. MkDocs' strict mode checks links between pages and to their
  anchors (``validation:`` in mkdocs.yml); a link to a file of the repository outside docs/
  (``../benchmarks/README.md``) is shown as the path, in code, when the file exists, and is a
  warning (so an error under ``--strict``) when it does not.
"""

from __future__ import annotations

import logging
import posixpath
import re
from pathlib import Path
from typing import Any

from mkdocs.structure.files import File, Files

log = logging.getLogger("mkdocs.hooks.diffdrive")

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "src" / "diffdrive"
HOME_SOURCE = "README.md"

# (page name under reference/, the package or module it documents)
API_PAGES: list[tuple[str, str]] = [
    ("api", "diffdrive.api"),
    ("components", "diffdrive.components"),
    ("scenario", "diffdrive.scenario"),
    ("sim", "diffdrive.sim"),
    ("control", "diffdrive.control"),
    ("models", "diffdrive.models"),
    ("estimation", "diffdrive.estimation"),
    ("sensors", "diffdrive.sensors"),
    ("references", "diffdrive.references"),
    ("plants", "diffdrive.plants"),
    ("studies", "diffdrive.studies"),
    ("analysis", "diffdrive.analysis"),
    ("logs", "diffdrive.logs"),
    ("datasets", "diffdrive.datasets"),
    ("filterpy", "diffdrive.filterpy"),
    ("envs", "diffdrive.envs"),
    ("report", "diffdrive.report"),
    ("viz", "diffdrive.viz"),
    ("examples", "diffdrive.examples"),
    ("angles", "diffdrive.angles"),
]

# [text](target) and ![alt](target); the target up to a space (a title may follow)
LINK = re.compile(r"(!?\[(?P<text>[^\]]*)\])\((?P<target>[^)\s]+)(?P<title>\s+\"[^\"]*\")?\)")
FENCE = re.compile(r"^(```|~~~)")


def modules_of(dotted: str) -> list[str]:
    """The public modules of a package (its own first), or the module itself."""
    path = PACKAGE.parent.joinpath(*dotted.split("."))
    if not path.is_dir():
        return [dotted]
    subs = sorted(p.stem for p in path.glob("*.py")
                  if not p.stem.startswith("_"))
    return [dotted] + [f"{dotted}.{s}" for s in subs]


def reference_page(dotted: str) -> str:
    mods = modules_of(dotted)
    parts = [f"# {dotted}\n"]
    if PACKAGE.parent.joinpath(*dotted.split(".")).is_dir():
        # the package: its docstring only; its names are documented where they are defined
        parts.append(f"::: {dotted}\n    options:\n      members: false\n"
                     "      show_root_heading: false\n      show_root_toc_entry: false\n")
        for m in mods[1:]:
            parts.append(f"::: {m}\n")
    else:
        parts.append(f"::: {dotted}\n    options:\n      show_root_heading: false\n"
                     "      show_root_toc_entry: false\n")
    return "\n".join(parts)


def reference_index() -> str:
    lines = ["# API reference\n",
             "Generated from the docstrings of the package's public modules, one page per "
             "subpackage. The guide to the Python API, with examples, is [the API "
             "guide](../api.md).\n"]
    for page, dotted in API_PAGES:
        first = _first_line(dotted)
        lines.append(f"- [`{dotted}`]({page}.md){': ' + first if first else ''}")
    return "\n".join(lines) + "\n"


def _first_line(dotted: str) -> str:
    import ast

    path = PACKAGE.parent.joinpath(*dotted.split("."))
    path = path / "__init__.py" if path.is_dir() else path.with_suffix(".py")
    doc = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8"))) or ""
    first = doc.strip().split("\n\n")[0].replace("\n", " ")
    return re.sub(r":(?:mod|func|class|meth|attr|data|obj):`~?([^`]+)`", r"`\1`", first)


def on_config(config: Any) -> Any:
    nav = config.get("nav")
    if nav is not None:
        ref = [{"Overview": "reference/index.md"}]
        ref += [{dotted: f"reference/{page}.md"} for page, dotted in API_PAGES]
        nav.append({"API reference": ref})
    return config


def on_files(files: Files, config: Any) -> Files:
    home = (ROOT / HOME_SOURCE).read_text(encoding="utf-8")
    files.append(File.generated(config, "index.md", content=home))
    files.append(File.generated(config, "reference/index.md", content=reference_index()))
    for page, dotted in API_PAGES:
        files.append(File.generated(config, f"reference/{page}.md",
                                    content=reference_page(dotted)))
    return files


def _source_of(page: Any, config: Any) -> Path:
    """Where the page's Markdown lives in the repository."""
    src = page.file.src_uri
    if src == "index.md":
        return ROOT / HOME_SOURCE
    return Path(config["docs_dir"]) / src


def on_page_markdown(markdown: str, page: Any, config: Any, files: Files) -> str:
    docs = Path(config["docs_dir"]).resolve()
    source = _source_of(page, config).resolve()
    page_dir = posixpath.dirname(page.file.src_uri)

    def fix(m: re.Match[str]) -> str:
        target = m.group("target")
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I) or target.startswith(("#", "/")):
            return m.group(0)  # a URL, an anchor of this page, or an absolute path
        path, _, anchor = target.partition("#")
        real = (source.parent / path).resolve()
        try:
            in_docs = real.relative_to(docs).as_posix()
        except ValueError:
            in_docs = None
        if in_docs is not None:  # a page or an image of the site: MkDocs checks it
            rel = posixpath.relpath(in_docs, page_dir or ".")
            return (f"{m.group(1)}({rel}{'#' + anchor if anchor else ''}"
                    f"{m.group('title') or ''})")
        try:
            repo_path = real.relative_to(ROOT).as_posix()
        except ValueError:
            repo_path = None
        if repo_path is None or not real.exists():
            log.warning("%s: link to %s: no such file in the repository",
                        source.relative_to(ROOT), target)
            return m.group(0)
        text = m.group("text")
        code = f"`{repo_path}`"
        return code if text.strip("`") == repo_path else f"{text} ({code} in the repository)"

    out, fenced = [], False
    for line in markdown.split("\n"):
        if FENCE.match(line.lstrip()):
            fenced = not fenced
        out.append(line if fenced else LINK.sub(fix, line))
    return "\n".join(out)
