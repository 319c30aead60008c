"""HTML building blocks of the report. Every piece of text from a results file goes through
:func:`esc`; every image is inlined as a data URI, so the page fetches nothing.
"""

from __future__ import annotations

import base64
import csv
import html
import io
import json
import re
import struct
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from diffdrive.report.fmt import Cell, cell, cell_from_text, fmt_number, is_scalar, toml_like

MAX_IMAGE_BYTES = 40 * 2**20
MAX_JSON_BYTES = 20 * 2**20
MAX_TEXT_BYTES = 2 * 2**20
MAX_TABLE_ROWS = 200      # a mapping or CSV with more rows than this is cut ...
SHOWN_ROWS = 50           # ... to its first SHOWN_ROWS rows, with a note
MAX_STATS_BYTES = 64 * 2**20  # trajectory.csv larger than this: row count only
MAX_DEPTH = 5             # nesting of JSON shown as tables; deeper is shown as JSON text

_MIME = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".gif": "image/gif"}


class ReportInputError(Exception):
    """A results file that cannot be shown; its message goes into the page as a note."""


def esc(s: Any) -> str:
    return html.escape(str(s), quote=True)


def note(msg: str, kind: str = "warn") -> str:
    """A visible remark in the page: ``warn`` for a file that could not be read, ``info``."""
    icon = "⚠ " if kind == "warn" else ""
    return f'<p class="note {esc(kind)}">{icon}{esc(msg)}</p>'


def describe_error(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def html_table(header: Sequence[str], rows: Iterable[Sequence[Cell]],
               cls: str = "data") -> str:
    """A table; each cell is (text, numeric) and numeric cells are right-aligned."""
    out = [f'<div class="scroll"><table class="{esc(cls)}"><thead><tr>']
    out += [f"<th>{esc(h)}</th>" for h in header]
    out.append("</tr></thead><tbody>")
    for row in rows:
        out.append("<tr>")
        for i, (text, numeric) in enumerate(row):
            tag = "th" if i == 0 and cls == "kv" else "td"
            attr = ' class="num"' if numeric else ""
            out.append(f"<{tag}{attr}>{esc(text)}</{tag}>")
        out.append("</tr>")
    out.append("</tbody></table></div>")
    return "".join(out)


# ----------------------------------------------------------------------------- JSON values


def read_json(path: Path) -> Any:
    size = path.stat().st_size
    if size > MAX_JSON_BYTES:
        raise ReportInputError(f"{path.name} is {size / 2**20:.1f} MiB; not shown")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ReportInputError(f"{path.name} is not valid JSON ({describe_error(exc)})") from exc


def _is_record(v: Any) -> bool:
    """A mapping of scalars: one row of a wide table."""
    return isinstance(v, Mapping) and bool(v) and all(is_scalar(x) for x in v.values())


def _is_inline(v: Any) -> bool:
    """Shown in one cell: a scalar or a short list of scalars."""
    return is_scalar(v) or (isinstance(v, list) and len(v) <= 50
                            and all(is_scalar(x) for x in v))


def _cut(n: int) -> int:
    return n if n <= MAX_TABLE_ROWS else SHOWN_ROWS


def render_records(records: Mapping[str, Mapping[str, Any]], key_header: str = "") -> str:
    """Rows of scalar mappings (e.g. metric → {mean, std, p5, …}) as one wide table."""
    cols: list[str] = []
    for rec in records.values():
        cols += [c for c in rec if c not in cols]
    items = list(records.items())
    shown = items[: _cut(len(items))]
    rows = [[(str(k), False)] + [cell(rec[c]) if c in rec else ("", False) for c in cols]
            for k, rec in shown]
    out = html_table([key_header] + cols, rows)
    if len(shown) < len(items):
        out += note(f"showing the first {len(shown)} of {len(items)} rows", "info")
    return out


def render_list(v: list[Any], depth: int) -> str:
    if v and all(_is_record(x) for x in v):
        return render_records({str(i): x for i, x in enumerate(v)}, "#")
    return f"<pre>{esc(json_preview(v))}</pre>"


def json_preview(v: Any, limit: int = 4000) -> str:
    text = json.dumps(v, indent=1, default=str)
    return text if len(text) <= limit else text[:limit] + "\n… (cut)"


def render_mapping(d: Mapping[str, Any], depth: int = 0) -> str:
    """Any nested mapping, readably: its scalars as a key/value table, its mappings of scalars
    as one wide table (a row each), and deeper values as titled sub-blocks."""
    if not d:
        return note("empty", "info")
    inline = {k: v for k, v in d.items() if _is_inline(v)}
    records = {k: v for k, v in d.items() if k not in inline and _is_record(v)}
    rest = {k: v for k, v in d.items() if k not in inline and k not in records}
    out: list[str] = []
    if inline:
        items = list(inline.items())
        shown = items[: _cut(len(items))]
        out.append(html_table(["name", "value"], [[(str(k), False), cell(v)] for k, v in shown],
                              "kv"))
        if len(shown) < len(items):
            out.append(note(f"showing the first {len(shown)} of {len(items)} entries", "info"))
    if records:
        out.append(render_records(records))
    for k, v in rest.items():
        out.append(f'<div class="sub"><h5>{esc(k)}</h5>')
        if isinstance(v, Mapping) and depth < MAX_DEPTH:
            out.append(render_mapping(v, depth + 1))
        elif isinstance(v, list):
            out.append(render_list(v, depth + 1))
        else:
            out.append(f"<pre>{esc(json_preview(v))}</pre>")
        out.append("</div>")
    return "".join(out)


def render_json_value(v: Any) -> str:
    if isinstance(v, Mapping):
        return render_mapping(v)
    if isinstance(v, list):
        return render_list(v, 0)
    return html_table(["value"], [[cell(v)]])


def render_scenario(scn: Any) -> str:
    if not isinstance(scn, Mapping):
        return note("scenario.json is not a JSON object; shown as it is") + \
            f"<pre>{esc(json_preview(scn))}</pre>"
    return f'<pre class="scenario">{esc(toml_like(scn))}</pre>'


# ----------------------------------------------------------------------------- tables


def render_csv(path: Path, shown_if_long: int = SHOWN_ROWS,
               max_rows: int = MAX_TABLE_ROWS) -> str:
    """A CSV file as a table; one longer than ``max_rows`` rows shows its first
    ``shown_if_long`` rows with a note. Read as a stream: a big file is not loaded whole."""
    rows: list[list[str]] = []
    n = 0
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            return note(f"{path.name} is empty")
        for row in reader:
            if not row:
                continue
            n += 1
            if len(rows) <= max_rows:
                rows.append(row)
    shown = rows if n <= max_rows else rows[:shown_if_long]
    width = max([len(header)] + [len(r) for r in shown])
    header = header + [""] * (width - len(header))
    body = [[cell_from_text(c) for c in r] + [("", False)] * (width - len(r)) for r in shown]
    out = html_table(header, body)
    if len(shown) < n:
        out += note(f"{path.name}: showing the first {len(shown)} of {n} rows", "info")
    return out


def render_trajectory(path: Path) -> str:
    """trajectory.csv in brief: its size and, per channel, first / last / min / max."""
    size = path.stat().st_size
    with path.open(newline="", encoding="utf-8") as fh:
        header = next(csv.reader(fh), None)
    if not header:
        return note(f"{path.name} is empty")
    if size > MAX_STATS_BYTES:
        with path.open("rb") as fb:
            n = sum(1 for _ in fb) - 1
        return note(f"{path.name}: {n} samples × {len(header)} channels "
                    f"({size / 2**20:.0f} MiB; statistics not computed)", "info")
    with path.open(encoding="utf-8") as fh:
        data = np.loadtxt(fh, delimiter=",", skiprows=1, ndmin=2)  # (T, C)
    if data.shape[0] == 0:
        return note(f"{path.name} has a header but no samples")
    if data.shape[1] != len(header):
        raise ReportInputError(f"{path.name}: {data.shape[1]} columns for "
                               f"{len(header)} names")
    with np.errstate(all="ignore"):
        finite = np.where(np.isfinite(data), data, np.nan)
        all_nan = np.all(np.isnan(finite), axis=0)
        safe = np.where(all_nan[None, :], 0.0, finite)  # nanmin warns on all-NaN columns
        lo = np.where(all_nan, np.nan, np.nanmin(safe, axis=0))
        hi = np.where(all_nan, np.nan, np.nanmax(safe, axis=0))
    rows = [[(name, False), cell(float(data[0, j])), cell(float(data[-1, j])),
             cell(float(lo[j])), cell(float(hi[j]))] for j, name in enumerate(header)]
    intro = (f"<p>{data.shape[0]} samples × {len(header)} channels"
             + (f", t from {fmt_number(float(data[0, 0]))} to {fmt_number(float(data[-1, 0]))}"
                " s" if header[0] == "t" else "") + ".</p>")
    return intro + html_table(["channel", "first", "last", "min", "max"], rows, "kv")


_SEP = re.compile(r"^\s*\|?\s*:?-{2,}:?\s*(\|\s*:?-{2,}:?\s*)*\|?\s*$")


def _split_row(line: str) -> list[str]:
    s = line.strip()
    if s.startswith("|"):
        s = s[1:]
    if s.endswith("|") and not s.endswith("\\|"):
        s = s[:-1]
    return [c.strip().replace("\\|", "|") for c in re.split(r"(?<!\\)\|", s)]


def render_markdown(text: str) -> str:
    """The Markdown the results writers produce: pipe tables, headings, fenced code and plain
    paragraphs. Inline markup is shown as it is (escaped), never interpreted as HTML."""
    out: list[str] = []
    lines = text.splitlines()
    i = 0
    para: list[str] = []

    def flush() -> None:
        if para:
            out.append(f"<p>{esc(' '.join(para))}</p>")
            para.clear()

    while i < len(lines):
        line = lines[i]
        s = line.strip()
        if s.startswith("```"):
            flush()
            j = i + 1
            while j < len(lines) and not lines[j].strip().startswith("```"):
                j += 1
            out.append(f"<pre>{esc(chr(10).join(lines[i + 1:j]))}</pre>")
            i = j + 1
            continue
        if s.startswith("|") or (i + 1 < len(lines) and "|" in s and _SEP.match(lines[i + 1])):
            flush()
            block = []
            while i < len(lines) and "|" in lines[i] and lines[i].strip():
                block.append(lines[i])
                i += 1
            rows = [_split_row(b) for b in block if not _SEP.match(b)]
            has_header = len(block) > 1 and bool(_SEP.match(block[1]))
            header = rows[0] if has_header else [""] * max(len(r) for r in rows)
            body = rows[1:] if has_header else rows
            width = max([len(header)] + [len(r) for r in body])
            header = header + [""] * (width - len(header))
            cells = [[cell_from_text(c) for c in r] + [("", False)] * (width - len(r))
                     for r in body[: _cut(len(body))]]
            out.append(html_table(header, cells))
            if len(cells) < len(body):
                out.append(note(f"showing the first {len(cells)} of {len(body)} rows", "info"))
            continue
        m = re.match(r"^(#{1,6})\s+(.*)$", s)
        if m:
            flush()
            out.append(f"<h5>{esc(m.group(2))}</h5>")
        elif not s:
            flush()
        else:
            para.append(s)
        i += 1
    flush()
    return "".join(out)


# ----------------------------------------------------------------------------- images


def _png_size(head: bytes) -> tuple[int, int]:
    if head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        raise ReportInputError("not a PNG file")
    return struct.unpack(">II", head[16:24])


def _gif_size(head: bytes) -> tuple[int, int]:
    if head[:6] not in (b"GIF87a", b"GIF89a"):
        raise ReportInputError("not a GIF file")
    return struct.unpack("<HH", head[6:10])


def _jpeg_size(data: bytes) -> tuple[int, int]:
    if data[:2] != b"\xff\xd8":
        raise ReportInputError("not a JPEG file")
    i = 2
    while i + 9 < len(data):
        if data[i] != 0xFF:
            i += 1
            continue
        marker = data[i + 1]
        if marker in (0xC0, 0xC1, 0xC2, 0xC3):
            h, w = struct.unpack(">HH", data[i + 5:i + 9])
            return w, h
        i += 2 + struct.unpack(">H", data[i + 2:i + 4])[0]
    raise ReportInputError("JPEG without a frame header")


def _verify(data: bytes) -> None:
    """A full decode check where Pillow is there (it comes with matplotlib): a truncated image
    would otherwise show as a broken picture."""
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - Pillow is a matplotlib dependency
        return
    try:
        with Image.open(io.BytesIO(data)) as im:
            im.verify()
        with Image.open(io.BytesIO(data)) as im:
            im.load()
    except Exception as exc:
        raise ReportInputError(f"the image does not decode ({describe_error(exc)})") from exc


def image_data_uri(path: Path) -> tuple[str, int, int]:
    """(data URI, width, height) of a PNG, GIF or JPEG file, after checking it decodes."""
    mime = _MIME.get(path.suffix.lower())
    if mime is None:
        raise ReportInputError(f"{path.name}: not an image type the report embeds")
    size = path.stat().st_size
    if size > MAX_IMAGE_BYTES:
        raise ReportInputError(f"{path.name} is {size / 2**20:.1f} MiB; not embedded")
    data = path.read_bytes()
    if mime == "image/png":
        w, h = _png_size(data[:24])
    elif mime == "image/gif":
        w, h = _gif_size(data[:10])
    else:
        w, h = _jpeg_size(data)
    if w <= 0 or h <= 0:
        raise ReportInputError(f"{path.name}: image of size {w}×{h}")
    _verify(data)
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}", w, h


def render_figure(path: Path, caption: str, cls: str = "fig") -> str:
    try:
        uri, w, h = image_data_uri(path)
    except (OSError, ReportInputError) as exc:
        msg = str(exc) if isinstance(exc, ReportInputError) else describe_error(exc)
        return (f'<figure class="{esc(cls)} missing">'
                + note(f"{path.name} could not be embedded: {msg}")
                + f"<figcaption>{esc(caption)}</figcaption></figure>")
    return (f'<figure class="{esc(cls)}"><img src="{uri}" width="{w}" height="{h}" '
            f'alt="{esc(caption)}" loading="eager"><figcaption>{esc(caption)} '
            f'<span class="file">({esc(path.name)})</span></figcaption></figure>')
