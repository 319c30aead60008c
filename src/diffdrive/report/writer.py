"""The report of a results folder: one self-contained HTML page, answer first.

The page leads with the findings (report/findings.py: each a number read from the results'
JSON, the source's claim, pass or fail), then the key figures, then a section per results
folder: its variants side by side, its figures, and its tables collapsed. It is built as data
(report/blocks.py) and rendered by one Jinja2 template (report/templates/report.html.j2),
which escapes every string.

The page loads nothing from anywhere: styles are inline, images are base64 data URIs, there is
no script, and a Content-Security-Policy forbids every fetch, so a stray reference would fail
visibly in the browser rather than quietly reach the network.
"""

from __future__ import annotations

import contextlib
import os
import re
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from datetime import datetime
from functools import partial
from pathlib import Path
from typing import Any

from jinja2 import Environment, FileSystemLoader, StrictUndefined

from diffdrive import __version__
from diffdrive.report import findings as findings_mod
from diffdrive.report.blocks import (
    IMAGE_SUFFIXES,
    Block,
    Details,
    Figure,
    Note,
    ReportInputError,
    Table,
    csv_table,
    describe_error,
    embed_image,
    json_blocks,
    metrics_table,
    read_csv_columns,
    read_json,
    scenario_text,
    stats_table,
    trajectory_table,
)
from diffdrive.report.fmt import (
    FEW_PAIRS_NOTE,
    caption_from_name,
    display_unit,
    few_pairs,
    fmt_number,
    fmt_p,
    fmt_quantity,
    pairs_cell,
    quantity,
)

REPORT_NAME = "report.html"
MAX_DEPTH = 3                       # sub-folder levels shown below the report's folder
MAX_SUBFOLDERS = 200                # per folder
MAX_TOTAL_IMAGE_BYTES = 200 * 2**20  # images beyond this are listed, not embedded
KEY_FIGURES = 3
ANIMATION = "animation.gif"
KNOWN = {"metrics.json", "scenario.json", "summary.json", "trajectory.csv", REPORT_NAME}
# Tables a known kind shows from its JSON instead; the files stay in the folder for tools.
DERIVED = {"table.csv", "table.md", "paired.csv"}

# Inline scripts stay allowed (the page has none) so that a test harness can be injected into a
# copy; every fetch, of any kind, is refused. Written unescaped: it holds no " or &.
CSP = ("default-src 'none'; img-src data:; style-src 'unsafe-inline'; "
       "script-src 'unsafe-inline'; base-uri 'none'; form-action 'none'")

_TEMPLATES = Path(__file__).parent / "templates"


@dataclass
class Section:
    id: str
    title: str
    depth: int
    kind: str = "folder"
    subtitle: str = ""
    badges: list[tuple[str, str]] = field(default_factory=list)  # (text, "ok" | "bad" | "")
    lead: list[Block] = field(default_factory=list)     # shown open: the answer
    figures: list[Figure] = field(default_factory=list)
    animation: Figure | None = None
    details: list[Details] = field(default_factory=list)  # collapsed: the evidence
    notes: list[Note] = field(default_factory=list)
    children: list[Section] = field(default_factory=list)
    scenario_name: str | None = None


@dataclass
class _Context:
    root: Path
    image_budget: int = MAX_TOTAL_IMAGE_BYTES
    ids: set[str] = field(default_factory=set)
    key_figures: set[Path] = field(default_factory=set)  # shown under the findings already

    def new_id(self, base: str) -> str:
        slug = re.sub(r"[^A-Za-z0-9_-]+", "-", base).strip("-").lower() or "x"
        cand, i = slug, 2
        while cand in self.ids:
            cand, i = f"{slug}-{i}", i + 1
        self.ids.add(cand)
        return cand

    def figure(self, path: Path) -> Figure:
        """An embedded figure, within the report's image budget."""
        caption = caption_from_name(path.stem)
        try:
            size = path.stat().st_size
        except OSError as exc:
            return Figure(caption, path.name, error=f"{path.name}: {describe_error(exc)}")
        if size > self.image_budget:
            return Figure(caption, path.name, error=(
                f"{path.name} not embedded: the report's image budget "
                f"({MAX_TOTAL_IMAGE_BYTES // 2**20} MiB) is spent"))
        fig = embed_image(path, caption)
        if fig.uri is not None:
            self.image_budget -= size
        return fig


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
        if p.is_file() and p.suffix.lower() in (".json", ".csv", *IMAGE_SUFFIXES):
            return True
        if p.is_dir() and (p.name == "figures" or (depth_left > 0
                                                    and _is_results(p, depth_left - 1))):
            return True
    return False


def _guard(render: Callable[[], list[Block]], what: str) -> list[Block]:
    """The blocks, or a visible note if reading or rendering failed."""
    try:
        return render()
    except ReportInputError as exc:
        return [Note(str(exc))]
    except Exception as exc:  # a results file can be anything: show it, never crash
        return [Note(f"{what} could not be shown: {describe_error(exc)}")]


def _csv_blocks(path: Path, caption: str | None = None) -> list[Block]:
    return [csv_table(path, caption)]


def _json_file_blocks(path: Path) -> list[Block]:
    return json_blocks(read_json(path), path.name)


# ----------------------------------------------------------------------------- known kinds


def paired_table(paired: Mapping[str, Any]) -> Table:
    """compare's paired differences: each variant minus the baseline, run by run."""
    rows = []
    for r in paired.get("rows", []):
        q = quantity(str(r["metric"]))
        lo, hi = r["ci95"]
        unit, factor = display_unit(q.unit, [x for x in (r["mean_diff"], lo, hi)
                                             if x is not None])

        def num(x: Any, factor: float = factor) -> str:
            return "–" if x is None else fmt_number(float(x) * factor)

        rel = r.get("relative")
        rows.append([(str(r["variant"]), False),
                     (f"{q.label} [{unit}]" if unit else q.label, False),
                     (pairs_cell(r), True),
                     (num(r["mean_diff"]), True), (f"{num(lo)} to {num(hi)}", True),
                     ("–" if rel is None else f"{rel * 100:+.1f} %", True),
                     (f"{r['wins']} / {r['losses']} / {r['ties']}", True),
                     (fmt_p(r.get("p_value")), True),
                     (f"{num(r['ci95_unpaired'][0])} to {num(r['ci95_unpaired'][1])}", True)])
    return Table(
        f"By how much: each variant minus {paired.get('baseline', 'the baseline')}, run by run "
        "on the same seeds",
        ["variant", "metric", "pairs", "mean difference", "95 % CI (paired t)", "relative",
         "lower / higher / tied", "p (Wilcoxon)", "95 % CI if unpaired"], rows,
        note=("Negative is better for every metric here. The paired interval is what the "
              "shared seeds buy: the unpaired one treats the runs as independent."
              + (" " + FEW_PAIRS_NOTE if any(few_pairs(r) for r in paired.get("rows", []))
                 else "")))


def side_by_side(variants: Mapping[str, Mapping[str, Any]],
                 metrics: tuple[str, ...]) -> Table:
    """A row a metric, a column a variant: mean (p95), each row in its own unit."""
    labels = list(variants)
    runs = {int(v.get("runs", 0)) for v in variants.values()}
    n = next(iter(runs)) if len(runs) == 1 else None
    rows: list[list[tuple[str, bool]]] = []
    for m in metrics:
        stats = [variants[k].get("metrics", {}).get(m) for k in labels]
        if not any(isinstance(s, Mapping) for s in stats):
            continue
        q = quantity(m)
        vals = [s[k] for s in stats if isinstance(s, Mapping) for k in ("mean", "p95")
                if isinstance(s.get(k), int | float)]
        unit, factor = display_unit(q.unit, vals)

        def cell(s: Any, factor: float = factor) -> tuple[str, bool]:
            if not isinstance(s, Mapping) or not isinstance(s.get("mean"), int | float):
                return "–", True
            p95 = s.get("p95")
            tail = f" ({fmt_number(p95 * factor)})" if isinstance(p95, int | float) else ""
            return fmt_number(s["mean"] * factor) + tail, True

        rows.append([(f"{q.label} [{unit}]" if unit else q.label, False)]
                    + [cell(s) for s in stats])
    failed = [str(int(variants[k].get("failed", 0))) for k in labels]
    rows.append([("failed runs", False)] + [(f, True) for f in failed])
    runs_text = f"p95 of {n} runs" if n else "p95"
    return Table(f"Side by side: mean ({runs_text}) of each variant", ["metric", *labels],
                 rows, kind="kv")


SIDE_METRICS = ("final_position_error_m", "rmse_position_error_m", "max_abs_v_cmd",
                "max_abs_torque", "settling_time_s", "rmse_estimation_position_m", "nees_mean")


def _compare_section(ctx: _Context, sec: Section, folder: Path, s: Mapping[str, Any]) -> None:
    variants = {k: v for k, v in s["variants"].items() if isinstance(v, Mapping)}
    base = s.get("baseline")
    runs = {int(v.get("runs", 0)) for v in variants.values()}
    sec.kind = "comparison"
    sec.subtitle = (f"{len(variants)} variants of {s.get('scenario', '?')}, "
                    f"{'/'.join(str(r) for r in sorted(runs))} runs each on the same seeds"
                    + (f"; plant noise: {s['disturbances']}" if s.get("disturbances") else "")
                    + (f"; baseline {base}" if base else ""))
    if isinstance(s.get("paired"), Mapping):
        sec.lead.append(paired_table(s["paired"]))
    sec.lead.append(side_by_side(variants, SIDE_METRICS))
    for label, v in variants.items():
        blocks: list[Block] = [stats_table(v.get("metrics", {}), v.get("runs"),
                                           f"{label}: per-run metrics across the batch")]
        rel = v.get("runs_csv")
        if isinstance(rel, str) and (folder / rel).is_file():
            blocks += _guard(partial(_csv_blocks, folder / rel,
                                     f"{label}: one row a run (runs.csv)"), rel)
        sec.details.append(Details(f"{label}: statistics and runs", blocks))


def _montecarlo_section(ctx: _Context, sec: Section, s: Mapping[str, Any]) -> None:
    runs = s.get("runs")
    sec.kind = "Monte Carlo"
    sec.subtitle = f"{runs} runs of {s.get('scenario', '?')}, {s.get('failed', 0)} failed"
    sec.details.append(Details("Per-run metrics across the batch",
                               [stats_table(s.get("metrics", {}), runs)]))
    cats = s.get("categories")
    if isinstance(cats, Mapping) and cats:  # codes counted by label (the fault detector's)
        rows = [[(quantity(str(name)).label, False), (str(label), False), (str(n), True)]
                for name, counts in cats.items() if isinstance(counts, Mapping)
                for label, n in counts.items()]
        sec.details.append(Details("Runs by category", [Table(
            "Runs by category", ["metric", "value", "runs"], rows, kind="kv")]))
    c = s.get("consistency")
    if isinstance(c, Mapping):
        rows = []
        for key in ("nees", "nis"):
            d = c.get(key, {})
            lo, hi = d.get("band_95", [None, None])
            rows.append([(key.upper(), False), (str(d.get("dof")), True),
                         (fmt_number(d.get("mean", float("nan"))), True),
                         (f"{fmt_number(lo)} to {fmt_number(hi)}", True),
                         (f"{100 * d.get('steps_inside', 0):.0f} %", True)])
        sec.details.append(Details("Consistency: NEES and NIS against their χ² bands", [Table(
            "Run-averaged NEES and NIS", ["statistic", "dof", "mean", "95 % band",
                                          "steps inside"], rows, kind="kv")]))


def _speed_jump_section(sec: Section, s: Mapping[str, Any]) -> None:
    sec.kind = "study"
    bound = s.get("bound_B_plus_v_d")
    sec.subtitle = ("Peak speed, torque and settling time against the initial error, for both "
                    f"laws; the bioinspired law's bound B + v_d = {fmt_quantity(bound, 'm/s')}")
    laws = s.get("laws", {})
    errors = list(s.get("initial_error_m", []))
    header = ["initial error [m]"]
    cols: list[list[Any]] = []
    for key in ("max_abs_v_cmd", "max_abs_torque", "settling_time_s"):
        q = quantity(key)
        for law, d in laws.items():
            header.append(f"{law}: {q.label} [{q.unit}]")
            cols.append(list(d.get(key, [])))
    rows = [[(fmt_number(e), True)] + [(fmt_quantity(c[i] if i < len(c) else None, "",
                                                     with_unit=False), True) for c in cols]
            for i, e in enumerate(errors)]
    sec.details.append(Details("Table: both laws at each initial error", [
        Table("Both laws at each initial error", header, rows)]))


def _pset_section(sec: Section, s: Mapping[str, Any]) -> None:
    sec.kind = "study"
    h = s.get("headline", {})
    sec.subtitle = (f"The range-finder UKF (and an EKF on the same seeds) in "
                    f"{len(s.get('trials', {}))} noise trials, {s.get('runs')} runs each")
    rows = []
    for t, v in s.get("trials", {}).items():
        u, e = v.get("ukf", {}), v.get("ekf", {})
        lo, hi = u.get("pose", {}).get("nees_bounds_95", [None, None])
        rows.append([(f"trial {t}: {v.get('description', '')}", False),
                     (fmt_number(1e3 * u.get("max_position_error_after_1s_m", float("nan"))),
                      True),
                     (fmt_number(1e3 * e.get("max_position_error_after_1s_m", float("nan"))),
                      True),
                     (fmt_number(u.get("pose", {}).get("nees_mean", float("nan"))), True),
                     (f"{fmt_number(lo)} to {fmt_number(hi)}", True),
                     (str(u.get("pose", {}).get("verdict", "")).split(" (")[0], False),
                     (str(v.get("left_arena", 0)), True)])
    after = fmt_number(h.get("after_s", 1.0))
    table = Table("The trials: worst position error and the UKF's consistency",
                  ["trial", f"UKF worst error from t = {after} s [mm]",
                   f"EKF worst error from t = {after} s [mm]", "UKF pose NEES", "95 % band",
                   "UKF verdict", "runs that left the arena"], rows, kind="kv")
    sec.lead.append(table)


def _paper_section(sec: Section, s: Mapping[str, Any]) -> None:
    sec.kind = "study"
    sec.subtitle = ("The paper's experiment (Xu, Yang & Gadsden 2020): backstepping and "
                    "bioinspired laws, each with the true state or KF+UKF estimates fed back, "
                    "on the same seeds and the same noise (each scenario's comparison "
                    "follows)")
    for spec, sc in s.get("scenarios", {}).items():
        if isinstance(sc, Mapping):
            sec.notes.append(Note(f"{sc.get('label', spec)} ({spec}): plant noise "
                                  f"{sc.get('disturbances', '?')} in every variant, with or "
                                  "without the filter", "info"))


# ----------------------------------------------------------------------------- folders


def _build(ctx: _Context, folder: Path, depth: int) -> Section:
    rel = folder.relative_to(ctx.root)
    sec = Section(id=ctx.new_id("sec-" + (str(rel) if depth else "top")),
                  title=" / ".join(rel.parts) if depth else folder.name, depth=depth)
    try:
        entries = _listdir(folder)
    except OSError as exc:
        sec.notes.append(Note(f"the folder could not be listed: {describe_error(exc)}"))
        return sec
    files = {p.name: p for p in entries if p.is_file()}
    dirs = [p for p in entries if p.is_dir()]
    known_kind = False

    if "scenario.json" in files:
        def scenario() -> list[Block]:
            scn = read_json(files["scenario.json"])
            if isinstance(scn, Mapping) and isinstance(scn.get("name"), str):
                sec.scenario_name = scn["name"]
            return [scenario_text(scn)]
        sec.details.append(Details("Scenario", _guard(scenario, "scenario.json")))

    if "metrics.json" in files:
        sec.kind = "run"

        def metrics() -> list[Block]:
            m = read_json(files["metrics.json"])
            if not isinstance(m, Mapping):
                return json_blocks(m, "metrics.json")
            if "status" in m:
                good = str(m["status"]).lower() == "ok"
                sec.badges.append((f"status: {m['status']}", "ok" if good else "bad"))
            return [metrics_table(m)]
        sec.details.insert(0, Details("Metrics", _guard(metrics, "metrics.json")))

    if "summary.json" in files:
        def summary() -> list[Block]:
            nonlocal known_kind
            s = read_json(files["summary.json"])
            if not isinstance(s, Mapping):
                return json_blocks(s, "summary.json")
            study = s.get("study")
            if study == "speed-jump":
                _speed_jump_section(sec, s)
            elif study == "pset-trials":
                _pset_section(sec, s)
            elif study == "paper":
                _paper_section(sec, s)
            elif isinstance(s.get("variants"), Mapping):
                _compare_section(ctx, sec, folder, s)
            elif "runs" in s and isinstance(s.get("metrics"), Mapping):
                _montecarlo_section(ctx, sec, s)
            else:
                return json_blocks(s, "summary.json")
            known_kind = True
            return []
        blocks = _guard(summary, "summary.json")
        if blocks:
            sec.details.append(Details("Summary (summary.json)", blocks))

    if "trajectory.csv" in files:
        sec.details.append(Details("Trajectory channels", _guard(
            lambda: [trajectory_table(files["trajectory.csv"])], "trajectory.csv")))

    skip = KNOWN | (DERIVED if known_kind else set())
    for p in files.values():
        if p.name in skip:
            continue
        if p.suffix.lower() == ".csv":
            sec.details.append(Details(f"Table: {p.name}", _guard(
                partial(_csv_blocks, p), p.name)))
        elif p.suffix.lower() == ".json":
            sec.details.append(Details(f"Data: {p.name}", _guard(
                partial(_json_file_blocks, p), p.name)))

    fig_files: list[Path] = []
    fig_dir = folder / "figures"
    if fig_dir.is_dir():
        try:
            fig_files = [p for p in _listdir(fig_dir)
                         if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES]
        except OSError as exc:
            sec.notes.append(Note(f"figures/ could not be listed: {describe_error(exc)}"))
    images = [p for p in files.values() if p.suffix.lower() in IMAGE_SUFFIXES]
    # the paths first: they say what happened; then the rest in name order
    for p in sorted(images + fig_files, key=lambda p: not p.name.startswith(("path", "spag"))):
        if p.name == ANIMATION:
            if sec.animation is None:
                sec.animation = ctx.figure(p)
        elif p.resolve() not in ctx.key_figures:
            sec.figures.append(ctx.figure(p))

    shown = {p.name for p in images} | KNOWN | {p.name for p in files.values() if p.name not in
                                                 skip and p.suffix.lower() in (".csv", ".json")}
    other = [p.name for p in files.values() if p.name not in shown]
    sub_dirs: list[Path] = []
    for d in dirs:
        if d.name == "figures" or (d.name == "variants" and sec.kind == "comparison"):
            continue
        if _is_results(d):
            sub_dirs.append(d)
        else:
            other.append(d.name + "/")
    if other:
        sec.notes.append(Note("Other files: " + ", ".join(other), "info"))
    if sec.scenario_name:
        sec.badges.append((f"scenario: {sec.scenario_name}", ""))

    if sub_dirs and depth >= MAX_DEPTH:
        sec.notes.append(Note(f"{len(sub_dirs)} sub-folder(s) deeper than {MAX_DEPTH} levels "
                              "not shown: " + ", ".join(d.name for d in sub_dirs[:20]), "info"))
    elif sub_dirs:
        if len(sub_dirs) > MAX_SUBFOLDERS:
            sec.notes.append(Note(f"showing the first {MAX_SUBFOLDERS} of {len(sub_dirs)} "
                                  "sub-folders", "info"))
        for d in sub_dirs[:MAX_SUBFOLDERS]:
            sec.children.append(_build(ctx, d, depth + 1))
    if not (sec.lead or sec.figures or sec.details or sec.children or sec.notes
            or sec.animation):
        sec.notes.append(Note("nothing to show in this folder", "info"))
    return sec


def _environment() -> Environment:
    env = Environment(loader=FileSystemLoader(str(_TEMPLATES)), autoescape=True,
                      undefined=StrictUndefined, trim_blocks=True, lstrip_blocks=True)
    env.globals.update(Table=Table, Note=Note, verdict=findings_mod.verdict_word)
    env.tests["table"] = lambda b: isinstance(b, Table)
    env.tests["note"] = lambda b: isinstance(b, Note)
    return env


def render_page(folder: Path, title: str | None = None, intro: str | None = None) -> str:
    """The report page of ``folder`` as an HTML string (see :func:`write_report`)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"results folder not found: {folder}")
    ctx = _Context(root=folder)
    found, problems = findings_mod.collect(folder)
    key_figures: list[Figure] = []
    # the figures of the findings held against a claim first: they carry the answer
    for f in sorted(found, key=lambda f: f.claim is None):
        if f.figure and len(key_figures) < KEY_FIGURES and all(
                k.file != f.figure for k in key_figures):
            fig = ctx.figure(folder / f.figure)
            fig.caption = f.figure_caption or fig.caption
            fig.file = f.figure
            key_figures.append(fig)
            ctx.key_figures.add((folder / f.figure).resolve())
    top = _build(ctx, folder, 0)
    if title is None:
        name = top.scenario_name
        title = f"{folder.name} / {name}" if name and name != folder.name else folder.name
    stamp = datetime.now().astimezone().isoformat(sep=" ", timespec="seconds")
    # results are written into a hidden temporary folder and renamed: do not show that name
    folder_name = None if folder.name.startswith(".") else folder.name
    return _environment().get_template("report.html.j2").render(
        title=title, csp=CSP, version=__version__, stamp=stamp, folder_name=folder_name,
        findings=found, problems=problems, key_figures=key_figures, top=top, intro=intro)


def write_report(folder: Path, title: str | None = None, intro: str | None = None) -> Path:
    """Write ``folder/report.html``, one self-contained page of everything in the folder.

    folder: a run (metrics.json, scenario.json, trajectory.csv, figures/*.png), a study
        (summary.json, *.csv, figures/), or a folder of those; sub-folders become sections,
        down to 3 levels. The page opens with the findings read from the summaries, then the
        key figures; each section shows its variants side by side, its figures, and its
        tables collapsed. animation.gif is embedded too.
    title: the page title; default the folder's name (and the scenario's, when it differs).
    intro: a paragraph under the title, before the findings: what was run, in words.
    A file that is missing, malformed or too large becomes a visible note in the page. The
    page is written to a temporary file and renamed into place. Returns its path.
    Raises FileNotFoundError when ``folder`` is not an existing folder.
    """
    folder = Path(folder)
    page = render_page(folder, title, intro)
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


__all__ = ["render_page", "write_report", "read_csv_columns"]
