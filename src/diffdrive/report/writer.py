"""The report of a results folder: one self-contained HTML page.

The page loads nothing from anywhere: styles are inline, images are base64 data URIs, there is
no script, and a Content-Security-Policy forbids every fetch, so a stray reference would fail
visibly in the browser rather than quietly reach the network.
"""

from __future__ import annotations

import contextlib
import os
import re
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

from diffdrive import __version__
from diffdrive.report.blocks import (
    SHOWN_ROWS,
    ReportInputError,
    describe_error,
    esc,
    note,
    read_json,
    render_csv,
    render_figure,
    render_json_value,
    render_markdown,
    render_scenario,
    render_trajectory,
)
from diffdrive.report.fmt import caption_from_name

REPORT_NAME = "report.html"
MAX_DEPTH = 3                       # sub-folder levels shown below the report's folder
MAX_SUBFOLDERS = 200                # per folder
MAX_TOTAL_IMAGE_BYTES = 200 * 2**20  # images beyond this are listed, not embedded
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".gif")
ANIMATION = "animation.gif"
KNOWN = {"metrics.json", "scenario.json", "summary.json", "trajectory.csv", REPORT_NAME}

# Inline scripts stay allowed (the page has none) so that a test harness can be injected into a
# copy; every fetch, of any kind, is refused. Written unescaped: it holds no " or &.
CSP = ("default-src 'none'; img-src data:; style-src 'unsafe-inline'; "
       "script-src 'unsafe-inline'; base-uri 'none'; form-action 'none'")

CSS = """
:root { --fg:#1d2330; --muted:#5c6577; --line:#d9dde5; --bg:#ffffff; --soft:#f4f6f9;
        --ok:#1b7f3b; --bad:#b3261e; --accent:#2357a6; }
* { box-sizing: border-box; }
body { margin:0; font: 15px/1.45 system-ui, -apple-system, "Segoe UI", Roboto, "Helvetica Neue",
       Arial, sans-serif; color:var(--fg); background:var(--bg); }
header, main, footer, nav { max-width: 1180px; margin: 0 auto; padding: 0 20px; }
header { padding-top: 22px; border-bottom: 1px solid var(--line); }
h1 { margin: 0 0 4px; font-size: 26px; }
h2 { font-size: 20px; margin: 30px 0 8px; padding-bottom: 4px;
     border-bottom: 2px solid var(--line); }
h3 { font-size: 16px; margin: 20px 0 8px; color: var(--accent); }
h5 { font-size: 14px; margin: 12px 0 6px; }
.meta { color: var(--muted); margin: 0 0 14px; }
.badge { display:inline-block; padding: 1px 8px; border-radius: 10px; font-size: 12px;
         background: var(--soft); border: 1px solid var(--line); margin-right: 6px; }
.badge.ok { color: var(--ok); border-color: var(--ok); }
.badge.bad { color: var(--bad); border-color: var(--bad); }
nav.toc { margin-top: 14px; }
nav.toc ul { margin: 2px 0; padding-left: 20px; }
nav.toc a { color: var(--accent); text-decoration: none; }
section.folder { margin-left: calc(var(--depth, 0) * 14px); }
section.folder.sub { border-left: 3px solid var(--line); padding-left: 14px; }
.scroll { overflow: auto; max-width: 100%; max-height: 560px; }  /* long tables scroll */
thead th { position: sticky; top: 0; }
table { border-collapse: collapse; margin: 6px 0 10px; font-size: 13.5px; }
th, td { border: 1px solid var(--line); padding: 3px 8px; text-align: left; vertical-align: top; }
thead th { background: var(--soft); }
table.kv tbody th { font-weight: 600; background: #fafbfc; }
td.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
pre { background: var(--soft); border: 1px solid var(--line); padding: 10px; overflow-x: auto;
      font-size: 12.5px; max-height: 600px; }
details > summary { cursor: pointer; color: var(--muted); }
.note { padding: 6px 10px; border-radius: 4px; margin: 6px 0; }
.note.warn { background: #fff4e5; border: 1px solid #f0b25a; }
.note.info { background: var(--soft); border: 1px solid var(--line); color: var(--muted); }
.figs { display: flex; flex-wrap: wrap; gap: 16px; }
figure { margin: 0; flex: 1 1 520px; max-width: 100%; }
figure img { max-width: 100%; height: auto; display: block; border: 1px solid var(--line); }
figcaption { font-size: 13px; color: var(--muted); margin-top: 4px; }
figcaption .file { font-size: 11px; }
footer { margin-top: 40px; padding: 12px 20px 30px; border-top: 1px solid var(--line);
         color: var(--muted); font-size: 12.5px; }
@media print { section.folder { break-inside: avoid-page; } pre { max-height: none; } }
"""


@dataclass
class _Context:
    root: Path
    image_budget: int = MAX_TOTAL_IMAGE_BYTES
    ids: set[str] = field(default_factory=set)

    def new_id(self, base: str) -> str:
        slug = re.sub(r"[^A-Za-z0-9_-]+", "-", base).strip("-").lower() or "x"
        cand, i = slug, 2
        while cand in self.ids:
            cand, i = f"{slug}-{i}", i + 1
        self.ids.add(cand)
        return cand


@dataclass
class _Section:
    folder: Path
    depth: int
    id: str
    title: str
    kind: str = "folder"
    status: str | None = None
    scenario_name: str | None = None
    blocks: list[tuple[str, str, str]] = field(default_factory=list)  # (id, heading, html)
    children: list[_Section] = field(default_factory=list)


def _natural_key(p: Path) -> list[Any]:
    return [int(s) if s.isdigit() else s.lower() for s in re.split(r"(\d+)", p.name)]


def _listdir(folder: Path) -> list[Path]:
    return sorted((p for p in folder.iterdir() if not p.name.startswith((".", "_"))),
                  key=_natural_key)


def _is_results(folder: Path, depth_left: int = 2) -> bool:
    """Holds something the report shows, here or a few levels down."""
    try:
        entries = _listdir(folder)
    except OSError:
        return False
    for p in entries:
        if p.is_file() and p.suffix.lower() in (".json", ".csv", ".md", *IMAGE_SUFFIXES):
            return True
        if p.is_dir() and (p.name == "figures" or (depth_left > 0
                                                    and _is_results(p, depth_left - 1))):
            return True
    return False


def _guard(render: Callable[[], str], what: str) -> str:
    """The block's HTML, or a visible note if reading or rendering it failed."""
    try:
        return render()
    except ReportInputError as exc:
        return note(str(exc))
    except Exception as exc:  # a results file can be anything: show it, never crash
        return note(f"{what} could not be shown: {describe_error(exc)}")


def _figures(ctx: _Context, paths: list[Path]) -> str:
    out = ['<div class="figs">']
    for p in paths:
        try:
            size = p.stat().st_size
        except OSError as exc:
            out.append(note(f"{p.name}: {describe_error(exc)}"))
            continue
        if size > ctx.image_budget:
            out.append(note(f"{p.name} not embedded: the report's image budget "
                            f"({MAX_TOTAL_IMAGE_BYTES // 2**20} MiB) is spent"))
            continue
        html = render_figure(p, caption_from_name(p.stem))
        if "<img " in html:
            ctx.image_budget -= size
        out.append(html)
    out.append("</div>")
    return "".join(out)


def _build(ctx: _Context, folder: Path, depth: int) -> _Section:
    rel = folder.relative_to(ctx.root)
    sec = _Section(folder=folder, depth=depth, id=ctx.new_id("sec-" + (str(rel) if depth else
                                                                          "top")),
                   title=" / ".join(rel.parts) if depth else folder.name)

    def add(key: str, heading: str, html: str) -> None:
        sec.blocks.append((ctx.new_id(f"{sec.id}-{key}"), heading, html))

    try:
        entries = _listdir(folder)
    except OSError as exc:
        add("error", "Folder", note(f"the folder could not be listed: {describe_error(exc)}"))
        return sec
    files = {p.name: p for p in entries if p.is_file()}
    dirs = [p for p in entries if p.is_dir()]
    fig_dir = folder / "figures"
    fig_files: list[Path] = []
    if fig_dir.is_dir():
        try:
            fig_files = [p for p in _listdir(fig_dir)
                         if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES]
        except OSError as exc:
            add("figures-error", "Figures", note(f"figures/ could not be listed: "
                                                 f"{describe_error(exc)}"))

    if "metrics.json" in files:
        sec.kind = "run"
    elif "summary.json" in files:
        sec.kind = "study"

    if "scenario.json" in files:
        def scenario() -> str:
            scn = read_json(files["scenario.json"])
            if isinstance(scn, dict) and isinstance(scn.get("name"), str):
                sec.scenario_name = scn["name"]
            return render_scenario(scn)
        html = _guard(scenario, "scenario.json")
        opened = " open" if depth == 0 else ""
        add("scenario", "Scenario", f"<details{opened}><summary>scenario.json as TOML"
                                    f"</summary>{html}</details>")

    if "metrics.json" in files:
        def metrics() -> str:
            m = read_json(files["metrics.json"])
            if isinstance(m, dict) and "status" in m:
                sec.status = str(m["status"])
            return render_json_value(m)
        add("metrics", "Metrics", _guard(metrics, "metrics.json"))

    if "summary.json" in files:
        add("summary", "Summary", _guard(lambda: render_json_value(
            read_json(files["summary.json"])), "summary.json"))

    tables = sorted((p for p in files.values() if p.suffix.lower() in (".md", ".csv")
                     and p.name not in KNOWN), key=lambda p: (p.name != "table.md", p.name))
    for p in tables:
        if p.suffix.lower() == ".md":
            def md(p: Path = p) -> str:
                if p.stat().st_size > 2 * 2**20:
                    raise ReportInputError(f"{p.name} is too large to show")
                return render_markdown(p.read_text(encoding="utf-8"))
            add(p.stem, f"Table: {p.name}", _guard(md, p.name))
        else:
            def table(p: Path = p) -> str:
                if p.name == "runs.csv":  # one row per member: can be huge
                    return render_csv(p, max_rows=SHOWN_ROWS)
                return render_csv(p)
            add(p.stem, f"Table: {p.name}", _guard(table, p.name))

    if "trajectory.csv" in files:
        add("trajectory", "Trajectory", _guard(lambda: render_trajectory(
            files["trajectory.csv"]), "trajectory.csv"))

    for p in files.values():
        if p.suffix.lower() == ".json" and p.name not in KNOWN:
            def data(p: Path = p) -> str:
                return render_json_value(read_json(p))
            add(p.stem, f"Data: {p.name}", _guard(data, p.name))

    images = [p for p in files.values() if p.suffix.lower() in IMAGE_SUFFIXES]
    anim = [p for p in images + fig_files if p.name == ANIMATION]
    figs = [p for p in images + fig_files if p.name != ANIMATION]
    if figs:
        add("figures", "Figures", _figures(ctx, figs))
    if anim:
        add("animation", "Animation", _figures(ctx, anim[:1]))

    shown = {p.name for p in tables} | {p.name for p in images} | KNOWN
    other = [p.name for p in files.values() if p.name not in shown and p.suffix != ".json"]
    sub_dirs: list[Path] = []
    for d in dirs:
        if d.name == "figures":
            continue
        if _is_results(d):
            sub_dirs.append(d)
        else:
            other.append(d.name + "/")
    if other:
        add("other", "Other files", note(", ".join(other), "info"))

    if sub_dirs and depth >= MAX_DEPTH:
        add("deeper", "Sub-folders", note(
            f"{len(sub_dirs)} sub-folder(s) deeper than {MAX_DEPTH} levels not shown: "
            + ", ".join(d.name for d in sub_dirs[:20]), "info"))
    elif sub_dirs:
        if len(sub_dirs) > MAX_SUBFOLDERS:
            add("many", "Sub-folders", note(f"showing the first {MAX_SUBFOLDERS} of "
                                            f"{len(sub_dirs)} sub-folders", "info"))
        for d in sub_dirs[:MAX_SUBFOLDERS]:
            sec.children.append(_build(ctx, d, depth + 1))
    if not sec.blocks and not sec.children:
        add("empty", "Contents", note("nothing to show in this folder", "info"))
    return sec


def _badges(sec: _Section) -> str:
    out = [f'<span class="badge">{esc(sec.kind)}</span>']
    if sec.status is not None:
        good = sec.status.lower() in ("ok", "success", "converged", "done", "passed")
        out.append(f'<span class="badge {"ok" if good else "bad"}">status: '
                   f"{esc(sec.status)}</span>")
    if sec.scenario_name:
        out.append(f'<span class="badge">scenario: {esc(sec.scenario_name)}</span>')
    return "".join(out)


def _toc(sec: _Section) -> str:
    items = [f'<li><a href="#{esc(b_id)}">{esc(h)}</a></li>' for b_id, h, _ in sec.blocks]
    items += [f'<li><a href="#{esc(c.id)}">{esc(c.title)}</a> {_badges(c)}{_toc(c)}</li>'
              for c in sec.children]
    return f"<ul>{''.join(items)}</ul>" if items else ""


def _render_section(sec: _Section) -> str:
    out = []
    if sec.depth:
        out.append(f'<section class="folder sub" id="{esc(sec.id)}" '
                   f'style="--depth:{sec.depth - 1}"><h2>{esc(sec.title)}</h2>'
                   f'<p class="meta">{_badges(sec)}</p>')
    else:
        out.append(f'<section class="folder" id="{esc(sec.id)}">')
    for b_id, heading, html in sec.blocks:
        out.append(f'<div class="block" id="{esc(b_id)}"><h3>{esc(heading)}</h3>{html}</div>')
    out += [_render_section(c) for c in sec.children]
    out.append("</section>")
    return "".join(out)


def render_page(folder: Path, title: str | None = None) -> str:
    """The report page of ``folder`` as an HTML string (see :func:`write_report`)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"results folder not found: {folder}")
    ctx = _Context(root=folder)
    top = _build(ctx, folder, 0)
    if title is None:
        name = top.scenario_name
        title = f"{folder.name} / {name}" if name and name != folder.name else folder.name
    stamp = datetime.now().astimezone().isoformat(sep=" ", timespec="seconds")
    # results are written into a hidden temporary folder and renamed: do not show that name
    folder_badge = ("" if folder.name.startswith(".")
                    else f'<span class="badge">folder: {esc(folder.name)}</span>')
    return (
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        f'<meta http-equiv="Content-Security-Policy" content="{CSP}">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f'<meta name="generator" content="diffdrive {esc(__version__)}">'
        f"<title>{esc(title)}</title><style>{CSS}</style></head>\n<body>"
        f'<header><h1>{esc(title)}</h1><p class="meta">{_badges(top)}{folder_badge}</p></header>'
        f'<nav class="toc" aria-label="contents"><strong>Contents</strong>{_toc(top)}</nav>'
        f"<main>{_render_section(top)}</main>"
        f"<footer>Generated {esc(stamp)} by diffdrive {esc(__version__)}. "
        "Self-contained: the figures are embedded and the page loads nothing else."
        "</footer>\n</body></html>\n"
    )


def write_report(folder: Path, title: str | None = None) -> Path:
    """Write ``folder/report.html``, one self-contained page of everything in the folder.

    folder: a run (metrics.json, scenario.json, trajectory.csv, figures/*.png), a study
        (summary.json, table.md, *.csv, figures/), or a folder of those; sub-folders become
        sections, down to 3 levels, with a table of contents at the top. animation.gif is
        embedded too.
    title: the page title; default the folder's name (and the scenario's, when it differs).
    A file that is missing, malformed or too large becomes a visible note in the page. The
    page is written to a temporary file and renamed into place. Returns its path.
    Raises FileNotFoundError when ``folder`` is not an existing folder.
    """
    folder = Path(folder)
    page = render_page(folder, title)
    out = folder / REPORT_NAME
    fd, tmp = tempfile.mkstemp(prefix=f".{REPORT_NAME}.tmp-", dir=folder)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(page)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes it private; a report is meant to be shared
        os.replace(tmp, out)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return out
