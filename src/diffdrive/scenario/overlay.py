"""``--overlay FILE``: a TOML file of scenario keys laid over a scenario, as ``--set`` lays one
key (the keys of ``fit``'s ``fitted_params.toml``, a shared sensor calibration, …).

An overlay is turned into ``key.path=value`` items (:func:`overlay_items`), one per leaf key of
its tables, that go before the command line's ``--set`` items: each replaces the scenario's
value of that key and leaves the rest of the scenario standing (a table in an overlay is not a
whole table: ``[sensors.landmarks] sigma_range = 0.1`` changes that σ only). A bad overlay
file is a :class:`~diffdrive.scenario.loader.ScenarioError` of one line naming the file.
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path
from typing import Any

from diffdrive.scenario.loader import ScenarioError, read_scenario_data, set_key, validate

__all__ = ["check_overlays", "overlay_items", "toml_value"]


def toml_value(v: Any, where: str = "value") -> str:
    """``v`` as a TOML inline value (what ``--set key=…`` parses back to ``v``): booleans,
    integers, finite floats (repr: exact), strings, arrays, inline tables."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ScenarioError(f"{where} = {v}: expected a finite number")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x, where) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {toml_value(x, f'{where}.{k}')}"
                               for k, x in v.items()) + "}"
    raise ScenarioError(f"{where} = {v!r}: a {type(v).__name__}, expected a number, string, "
                        "boolean, array or table")


def _leaves(data: dict[str, Any], prefix: str, src: str) -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for k, v in data.items():
        if not k or any(c in k for c in ".= "):
            raise ScenarioError(f"{src}: key {prefix + k!r}: expected a scenario key (letters, "
                                "digits, '_'), not one with '.', '=' or a space")
        if isinstance(v, dict) and v:
            out += _leaves(v, f"{prefix}{k}.", src)
        else:
            out.append((prefix + k, v))
    return out


def overlay_items(path: str | Path) -> list[str]:
    """The ``key.path=value`` items of the overlay file ``path``, in its order; a file that
    cannot be read, is not TOML, or holds a value no scenario key takes is one line."""
    path = Path(path)
    src = f"--overlay {path}"
    if not path.is_file():
        raise ScenarioError(f"{src}: no such file; expected a TOML file of scenario keys "
                            "(e.g. fit's fitted_params.toml)")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{src}: not valid TOML: {exc}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{src}: cannot read: {exc}") from None
    return [f"{k}={toml_value(v, f'{src}: key {k!r}')}" for k, v in _leaves(data, "", src)]


def check_overlays(spec: str, paths: list[Path]) -> list[str]:
    """Every overlay's items, in order, each overlay checked on its own over the scenario
    ``spec`` so that a key the schema does not take is reported with the overlay's name."""
    items: list[str] = []
    for p in paths:
        own = overlay_items(p)
        data, source = read_scenario_data(spec)
        for it in own:
            key, raw = it.split("=", 1)
            set_key(data, key, tomllib.loads(f"v = {raw}")["v"])
        validate(data, f"{source} with --overlay {p}")
        items += own
    return items
