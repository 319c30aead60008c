"""Text formatting for the report: values, table cells, captions, and the TOML-like echo."""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from typing import Any

# (text, numeric): numeric cells are right-aligned.
Cell = tuple[str, bool]

SIG_DIGITS = 4
MAX_INLINE_ITEMS = 20
_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def is_scalar(v: Any) -> bool:
    return v is None or isinstance(v, str | int | float | bool)


def fmt_number(v: float | int) -> str:
    """4 significant digits for floats; integers (and bools) exactly."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if math.isnan(v):
        return "nan"
    if math.isinf(v):
        return "inf" if v > 0 else "−inf"
    return f"{v:.{SIG_DIGITS}g}"


def fmt_value(v: Any) -> str:
    """A JSON value as short readable text (numbers rounded, strings as they are)."""
    if v is None:
        return "—"  # JSON null: the results writer stores non-finite floats as null
    if isinstance(v, bool | int | float):
        return fmt_number(v)
    if isinstance(v, str):
        return v
    if isinstance(v, list | tuple):
        items = [fmt_value(x) for x in v[:MAX_INLINE_ITEMS]]
        more = f", … ({len(v)} items)" if len(v) > MAX_INLINE_ITEMS else ""
        return "[" + ", ".join(items) + more + "]"
    text = json.dumps(v, default=str)
    return text if len(text) <= 300 else text[:300] + " …"


def cell(v: Any) -> Cell:
    """A JSON value as a table cell."""
    numeric = isinstance(v, int | float) and not isinstance(v, bool)
    return fmt_value(v), numeric


def cell_from_text(s: str) -> Cell:
    """A CSV or Markdown cell: numbers are reformatted to 4 significant digits, integers and
    anything else kept as written."""
    t = s.strip()
    if not t:
        return "", False
    try:
        int(t)
        return t, True
    except ValueError:
        pass
    try:
        f = float(t)
    except ValueError:
        return t, False
    if "_" in t:  # float() accepts "1_000"; a table cell like that is a label, not a number
        return t, False
    return fmt_number(f), True


def caption_from_name(stem: str) -> str:
    """``position_error-envelope`` -> ``Position error envelope``."""
    words = re.sub(r"[_\s-]+", " ", stem).strip()
    return (words[:1].upper() + words[1:]) if words else stem


def _toml_key(k: Any) -> str:
    k = str(k)
    return k if _BARE_KEY.match(k) else json.dumps(k, ensure_ascii=False)


def _toml_value(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)  # an echo of the configuration: full precision, no rounding
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, Mapping):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return json.dumps(str(v))


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, Mapping) for x in v)


def toml_like(d: Mapping[str, Any], prefix: str = "") -> str:
    """A nested mapping as TOML-style text: scalars first, then ``[tables]`` and
    ``[[arrays of tables]]``. ``null`` stands for JSON null (TOML has none)."""
    lines: list[str] = []
    tables: list[tuple[str, Mapping[str, Any]]] = []
    arrays: list[tuple[str, list[Mapping[str, Any]]]] = []
    for k, v in d.items():
        name = prefix + _toml_key(k)
        if isinstance(v, Mapping):
            tables.append((name, v))
        elif _is_table_array(v):
            arrays.append((name, v))
        else:
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
    for name, sub in tables:
        lines += ["", f"[{name}]", toml_like(sub, name + ".")]
    for name, items in arrays:
        for item in items:
            lines += ["", f"[[{name}]]", toml_like(item, name + ".")]
    return "\n".join(lines).strip("\n")
