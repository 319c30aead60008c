"""A scenario as TOML (the fitted scenario of `diffdrive fit`, ready for `run`)."""

from __future__ import annotations

import json
from typing import Any


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v) if v == v and abs(v) != float("inf") else ("nan" if v != v else
                                                                   ("inf" if v > 0 else "-inf"))
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def to_toml(doc: dict[str, Any], prefix: str = "") -> str:
    """Nested dicts → TOML tables; None values (unset keys) are left out."""
    # non-finite values are the schema's defaults (e.g. an unlimited range): left out too
    scalars = [(k, v) for k, v in doc.items() if not isinstance(v, dict) and v is not None
               and not (isinstance(v, float) and not abs(v) < float("inf"))
               and not (isinstance(v, list) and any(isinstance(x, dict) for x in v))]
    tables = [(k, v) for k, v in doc.items() if isinstance(v, dict)]
    out = []
    if prefix and scalars:
        out.append(f"[{prefix}]")
    out += [f"{k} = {_value(v)}" for k, v in scalars]
    if out:
        out.append("")
    for k, v in tables:
        out.append(to_toml(v, f"{prefix}.{k}" if prefix else k))
    return "\n".join(out)
