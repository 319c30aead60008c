"""Every scenario key with its default and range, read from the schema's JSON Schema (pydantic's
own account of the types and constraints), written the way docs/scenario.md's key tables write
them. Used by tests/scenario/test_scenario_doc.py."""

from __future__ import annotations

import math
from typing import Any

from diffdrive.scenario.schema import SENSOR_KINDS, Scenario

SENSOR = "<sensor>"  # docs/scenario.md's placeholder for each of SENSOR_KINDS


def _num(x: float) -> str:
    if math.isinf(x):
        return "∞" if x > 0 else "-∞"
    return f"{x:g}".replace("e+0", "e").replace("e-0", "e-").replace("e+", "e")


def range_text(node: dict[str, Any], defs: dict[str, Any]) -> str:
    """The range of a leaf, e.g. ``(0, 1e+09]``, ``"a", "b"``, ``3 × [0, 1e+09]``."""
    node = _resolve(node, defs)
    if "anyOf" in node:
        parts = [p for p in node["anyOf"] if p.get("type") != "null"]
        return range_text(parts[0], defs)
    if "const" in node:
        return f'"{node["const"]}"'
    if "enum" in node:
        return ", ".join(f'"{v}"' for v in node["enum"])
    t = node.get("type")
    if t == "boolean":
        return "true, false"
    if t == "string":
        return "text"
    if t in ("number", "integer"):
        lo = ("(", node["exclusiveMinimum"]) if "exclusiveMinimum" in node else \
            ("[", node["minimum"]) if "minimum" in node else ("(", -math.inf)
        hi = (")", node["exclusiveMaximum"]) if "exclusiveMaximum" in node else \
            ("]", node["maximum"]) if "maximum" in node else (")", math.inf)
        text = f"{lo[0]}{_num(lo[1])}, {_num(hi[1])}{hi[0]}"
        return text + (" integer" if t == "integer" else "")
    if t == "object" and isinstance(node.get("additionalProperties"), dict):
        return f"table of {range_text(node['additionalProperties'], defs)}"
    if t == "array":
        if "prefixItems" in node:
            each = [range_text(p, defs) for p in node["prefixItems"]]
            if len(set(each)) > 1:  # a tuple of differing ranges: each in turn
                return "(" + "; ".join(each) + ")"
            return f"{len(each)} × {each[0]}"
        lo, hi = node.get("minItems"), node.get("maxItems")
        count = (f"{lo}–{hi}" if hi is not None else f"≥ {lo}") if lo is not None else "any"
        return f"{count} × {range_text(node['items'], defs)}"
    raise AssertionError(f"no range notation for {node}")


def _resolve(node: dict[str, Any], defs: dict[str, Any]) -> dict[str, Any]:
    while "$ref" in node:
        node = defs[node["$ref"].rsplit("/", 1)[-1]]
    return node


def _model(node: dict[str, Any], defs: dict[str, Any]) -> dict[str, Any] | None:
    """The object schema a property holds (through $ref and Optional), else None."""
    node = _resolve(node, defs)
    for part in node.get("anyOf", [node]):
        part = _resolve(part, defs)
        if part.get("type") == "object" and "properties" in part:
            return part
        if part.get("type") == "array" and "items" in part:
            inner = _resolve(part["items"], defs)
            if inner.get("type") == "object":
                return inner
    return None


def _default(prop: dict[str, Any], required: bool) -> Any:
    if required:
        return "required"
    if prop.get("default", 0) is None:
        return "unset"
    return prop["default"]


def schema_keys() -> tuple[dict[str, tuple[Any, str]], dict[tuple[str, str], tuple[Any, str]]]:
    """(key → (default, range)) for every key but the reference's, and ((kind, key) → (default,
    range)) for the reference's. Sensor keys that every sensor shares with the same default and
    range appear once, under ``sensors.<sensor>.``."""
    js = Scenario.model_json_schema()
    defs = js["$defs"]
    keys: dict[str, tuple[Any, str]] = {}
    ref: dict[tuple[str, str], tuple[Any, str]] = {}

    def walk(model: dict[str, Any], prefix: str) -> None:
        for name, prop in model["properties"].items():
            key = f"{prefix}{name}"
            if key == "reference":
                for variant in prop["oneOf"]:
                    v = _resolve(variant, defs)
                    kind = v["properties"]["kind"]["const"]
                    for rname, rprop in v["properties"].items():
                        ref[(kind, f"reference.{rname}")] = (
                            _default(rprop, rname in v.get("required", [])),
                            range_text(rprop, defs))
                continue
            sub = _model(prop, defs)
            if sub is not None:
                walk(sub, key + ".")
            else:
                keys[key] = (_default(prop, name in model.get("required", [])),
                             range_text(prop, defs))

    walk(js, "")
    # fold the keys every sensor shares (same default and range) into sensors.<sensor>.…
    per = [{k.split(".", 2)[2]: v for k, v in keys.items() if k.startswith(f"sensors.{s}.")}
           for s in SENSOR_KINDS]
    for rest, val in per[0].items():
        if all(p.get(rest) == val for p in per):
            for s in SENSOR_KINDS:
                del keys[f"sensors.{s}.{rest}"]
            keys[f"sensors.{SENSOR}.{rest}"] = val
    return keys, ref
