"""The pieces of a report page as data (tables, figures, text blocks) and the readers that
make them from results files. The template (templates/report.html.j2) turns them into HTML and
escapes every string; images are embedded as data URIs, so the page fetches nothing.
"""

from __future__ import annotations

import base64
import csv
import io
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from diffdrive.report.fmt import (
    display_unit,
    fmt_number,
    fmt_value,
    is_number_text,
    quantity,
    toml_like,
)

MAX_IMAGE_BYTES = 40 * 2**20
MAX_JSON_BYTES = 20 * 2**20
MAX_TABLE_ROWS = 200      # a table with more rows than this is cut ...
SHOWN_ROWS = 50           # ... to its first SHOWN_ROWS rows, with a note
MAX_DEPTH = 4             # nesting of JSON shown as tables; deeper is shown as JSON text

_FORMATS = {"PNG": "image/png", "JPEG": "image/jpeg", "GIF": "image/gif"}
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".gif")


class ReportInputError(Exception):
    """A results file that cannot be shown; its message goes into the page as a note."""


def describe_error(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


# (text, numeric): numeric cells are right-aligned.
Cell = tuple[str, bool]


@dataclass
class Table:
    caption: str
    header: list[str]
    rows: list[list[Cell]]
    note: str | None = None
    kind: str = "data"       # "data" or "kv" (first column is a row label)


@dataclass
class Text:
    """Preformatted text (the scenario echo, a JSON fragment)."""

    caption: str
    text: str


@dataclass
class Note:
    text: str
    kind: str = "warn"       # "warn" for a file that could not be read, "info" otherwise


@dataclass
class Figure:
    caption: str
    file: str
    uri: str | None = None   # None when the image could not be embedded (see error)
    width: int = 0
    height: int = 0
    error: str | None = None
    size: int = 0


Block = Table | Text | Note


@dataclass
class Details:
    """A collapsed block: its summary line and its content."""

    summary: str
    blocks: list[Block] = field(default_factory=list)
    open: bool = False


# ----------------------------------------------------------------------------- reading


def read_json(path: Path) -> Any:
    size = path.stat().st_size
    if size > MAX_JSON_BYTES:
        raise ReportInputError(f"{path.name} is {size / 2**20:.1f} MiB; not shown")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ReportInputError(f"{path.name} is not valid JSON ({describe_error(exc)})") from exc


def read_csv_columns(path: Path, max_rows: int | None = None) -> tuple[dict[str, list[str]], int]:
    """(column → cells as text, total row count); only the first ``max_rows`` rows are kept,
    and the file is read as a stream."""
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            raise ReportInputError(f"{path.name} is empty")
        cols: dict[str, list[str]] = {h: [] for h in header}
        n = 0
        for row in reader:
            if not row:
                continue
            if len(row) != len(header):
                raise ReportInputError(f"{path.name}: row {n + 1} has {len(row)} cells for "
                                       f"{len(header)} columns")
            n += 1
            if max_rows is None or n <= max_rows:
                for h, c in zip(header, row, strict=True):
                    cols[h].append(c)
    return cols, n


def as_float(s: str) -> float:
    """A CSV cell as a number; an empty cell (a non-finite value) is NaN."""
    return float(s) if s.strip() else math.nan


# ----------------------------------------------------------------------------- tables


def header_label(name: str, unit: str) -> str:
    """``final position error [mm]``."""
    q = quantity(name)
    return f"{q.label} [{unit}]" if unit else q.label


def columns_table(columns: Mapping[str, Sequence[Any]], caption: str, total: int | None = None,
                  label_columns: Sequence[str] = ()) -> Table:
    """Columns of values (numbers or text) as a table with human headers and units; each
    numeric column is shown in one unit (mm for small lengths)."""
    names = list(columns)
    n = max((len(v) for v in columns.values()), default=0)
    header: list[str] = []
    formatted: list[list[Cell]] = []
    for name in names:
        raw = list(columns[name])
        nums = [_number(v) for v in raw]
        numeric = name not in label_columns and all(x is not None or _blank(v)
                                                   for x, v in zip(nums, raw, strict=True))
        if numeric and any(x is not None for x in nums):
            q = quantity(name)
            unit, factor = display_unit(q.unit, [x for x in nums if x is not None])
            header.append(header_label(name, unit))
            formatted.append([(fmt_number(x * factor) if isinstance(x, float)
                               else ("–" if x is None else str(x)), True) for x in nums])
        else:
            header.append(quantity(name).label if name not in label_columns else name)
            formatted.append([(fmt_value(v) if not isinstance(v, str) else v, False)
                              for v in raw])
    rows = [[col[i] if i < len(col) else ("", False) for col in formatted] for i in range(n)]
    note = None
    if total is not None and total > n:
        note = f"showing the first {n} of {total} rows"
    return Table(caption, header, rows, note)


def _blank(v: Any) -> bool:
    return v is None or (isinstance(v, str) and not v.strip())


def _number(v: Any) -> float | int | None:
    """A cell's number: ints stay ints; text is parsed; blanks and text are None."""
    if isinstance(v, bool):
        return None
    if isinstance(v, int):
        return v
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, str) and v.strip():
        t = v.strip()
        try:
            return int(t)
        except ValueError:
            pass
        if is_number_text(t):
            f = float(t)
            return f if math.isfinite(f) else None
    return None


def csv_table(path: Path, caption: str | None = None) -> Table:
    """A CSV file as a table (its first SHOWN_ROWS rows when it is long; runs.csv, one row a
    run, always its first SHOWN_ROWS)."""
    cols, n = read_csv_columns(path, MAX_TABLE_ROWS)
    if n > (SHOWN_ROWS if path.name == "runs.csv" else MAX_TABLE_ROWS):
        cols = {k: v[:SHOWN_ROWS] for k, v in cols.items()}
    labels = [k for k in cols if k in ("variant", "metric", "status", "law", "filter")]
    t = columns_table(cols, caption or path.name, total=n, label_columns=labels)
    if t.note:
        t.note = f"{path.name}: {t.note}"
    return t


def metrics_table(metrics: Mapping[str, Any], caption: str = "Metrics") -> Table:
    """A run's metrics, one a row: label, value in its unit."""
    rows: list[list[Cell]] = []
    for name, v in metrics.items():
        q = quantity(name)
        if isinstance(v, int | float) and not isinstance(v, bool):
            unit, factor = display_unit(q.unit, [v])
            text = fmt_number(v * factor if isinstance(v, float) else v)
            rows.append([(q.label, False), (f"{text} {unit}".strip(), True)])
        else:
            rows.append([(q.label, False), (fmt_value(v), False)])
    return Table(caption, ["metric", "value"], rows, kind="kv")


STATS = ("mean", "std", "p5", "p50", "p95", "max")


def stats_table(metrics: Mapping[str, Mapping[str, Any]], runs: int | None,
                caption: str = "Per-run metrics across the batch") -> Table:
    """Metric → {mean, std, p5, p50, p95, max}: a row a metric, in its own unit."""
    runs_note = f" (of {runs} runs)" if runs else ""
    header = ["metric", "unit", "mean", "std", "p5", "median", f"p95{runs_note}", "max"]
    rows: list[list[Cell]] = []
    for name, d in metrics.items():
        if not isinstance(d, Mapping):
            continue
        q = quantity(name)
        vals = [d.get(k) for k in STATS]
        unit, factor = display_unit(q.unit, vals)
        rows.append([(q.label, False), (unit, False)]
                    + [(fmt_number(float(v) * factor) if isinstance(v, int | float) else "–",
                        True) for v in vals])
    return Table(caption, header, rows, kind="kv")


def json_blocks(v: Any, caption: str, depth: int = 0) -> list[Block]:
    """Any JSON value, readably: a mapping's scalars as a key/value table, its mappings of
    scalars as one wide table, deeper values as their own captioned blocks."""
    if isinstance(v, Mapping):
        if not v:
            return [Note(f"{caption}: empty", "info")]
        inline = {k: x for k, x in v.items() if _is_inline(x)}
        records = {k: x for k, x in v.items() if k not in inline and _is_record(x)}
        rest = {k: x for k, x in v.items() if k not in inline and k not in records}
        out: list[Block] = []
        if inline:
            items = list(inline.items())
            rows: list[list[Cell]] = [[(str(k), False), _cell(x)]
                                      for k, x in items[:MAX_TABLE_ROWS]]
            out.append(Table(caption, ["name", "value"], rows, kind="kv",
                             note=_cut_note(len(rows), len(items))))
        if records:
            out.append(records_table(records, caption if not inline else f"{caption}: records"))
        for k, x in rest.items():
            if depth < MAX_DEPTH and isinstance(x, Mapping | list):
                out += json_blocks(x, f"{caption} / {k}", depth + 1)
            else:
                out.append(Text(f"{caption} / {k}", json_preview(x)))
        return out
    if isinstance(v, list) and v and all(_is_record(x) for x in v):
        return [records_table({str(i): x for i, x in enumerate(v)}, caption, "#")]
    if _is_inline(v):
        return [Table(caption, ["value"], [[_cell(v)]])]
    return [Text(caption, json_preview(v))]


def records_table(records: Mapping[str, Mapping[str, Any]], caption: str,
                  key_header: str = "") -> Table:
    cols: list[str] = []
    for rec in records.values():
        cols += [c for c in rec if c not in cols]
    items = list(records.items())
    shown = items[:MAX_TABLE_ROWS] if len(items) <= MAX_TABLE_ROWS else items[:SHOWN_ROWS]
    rows = [[(str(k), False)] + [_cell(rec[c]) if c in rec else ("", False) for c in cols]
            for k, rec in shown]
    return Table(caption, [key_header] + cols, rows, kind="kv",
                 note=_cut_note(len(shown), len(items)))


def _cut_note(shown: int, total: int) -> str | None:
    return f"showing the first {shown} of {total} rows" if shown < total else None


def _cell(v: Any) -> Cell:
    return fmt_value(v), isinstance(v, int | float) and not isinstance(v, bool)


def _is_scalar(v: Any) -> bool:
    return v is None or isinstance(v, str | int | float | bool)


def _is_record(v: Any) -> bool:
    return isinstance(v, Mapping) and bool(v) and all(_is_scalar(x) for x in v.values())


def _is_inline(v: Any) -> bool:
    return _is_scalar(v) or (isinstance(v, list) and len(v) <= 50
                             and all(_is_scalar(x) for x in v))


def json_preview(v: Any, limit: int = 4000) -> str:
    text = json.dumps(v, indent=1, default=str)
    return text if len(text) <= limit else text[:limit] + "\n… (cut)"


def scenario_text(scn: Any) -> Text | Note:
    if not isinstance(scn, Mapping):
        return Note("scenario.json is not a JSON object")
    return Text("Scenario (scenario.json, as TOML)", toml_like(scn))


def trajectory_table(path: Path) -> Table:
    """trajectory.csv in brief: per channel, first / last / min / max (read as a stream)."""
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if not header:
            raise ReportInputError(f"{path.name} is empty")
        first: list[float] = []
        last: list[float] = []
        lo = [math.inf] * len(header)
        hi = [-math.inf] * len(header)
        n = 0
        for row in reader:
            if not row:
                continue
            if len(row) != len(header):
                raise ReportInputError(f"{path.name}: row {n + 1} has {len(row)} cells for "
                                       f"{len(header)} columns")
            try:
                vals = [as_float(c) for c in row]
            except ValueError as exc:
                raise ReportInputError(f"{path.name}: row {n + 1} is not numbers") from exc
            if n == 0:
                first = vals
            last = vals
            for j, x in enumerate(vals):
                if math.isfinite(x):
                    lo[j], hi[j] = min(lo[j], x), max(hi[j], x)
            n += 1
    if n == 0:
        raise ReportInputError(f"{path.name} has a header but no samples")
    rows: list[list[Cell]] = [[(name, False)] + [(fmt_number(v) if math.isfinite(v) else "–",
                                                  True) for v in (first[j], last[j], lo[j],
                                                                  hi[j])]
                              for j, name in enumerate(header)]
    return Table(f"Trajectory: {n} samples × {len(header)} channels", ["channel", "first",
                                                                        "last", "min", "max"],
                 rows, kind="kv")


# ----------------------------------------------------------------------------- images


def embed_image(path: Path, caption: str) -> Figure:
    """An image as a data URI, with its size from Pillow after a full decode (a truncated
    image would show as a broken picture); a failure is kept as the figure's error."""
    from PIL import Image

    fig = Figure(caption=caption, file=path.name)
    try:
        size = path.stat().st_size
        if size > MAX_IMAGE_BYTES:
            raise ReportInputError(f"{size / 2**20:.1f} MiB, over the report's "
                                   f"{MAX_IMAGE_BYTES // 2**20} MiB per image")
        data = path.read_bytes()
        with Image.open(io.BytesIO(data)) as im:
            fmt = im.format or ""
            im.verify()
        with Image.open(io.BytesIO(data)) as im:
            im.load()
            w, h = im.size
        if fmt not in _FORMATS:
            raise ReportInputError(f"{fmt or 'unknown'} is not an image type the report embeds")
    except (OSError, ReportInputError, ValueError, SyntaxError) as exc:
        # Pillow raises OSError (and a few others) on a file that does not decode
        fig.error = f"{path.name} could not be embedded: {exc}"
        return fig
    fig.uri = f"data:{_FORMATS[fmt]};base64,{base64.b64encode(data).decode('ascii')}"
    fig.width, fig.height, fig.size = w, h, size
    return fig
