"""Load scenarios from presets or TOML files, apply ``--set`` overrides, report bad input.

Every problem becomes a :class:`ScenarioError` whose one-line message names the file, the key, the
value and what was expected; the CLI prints it and exits with code 2.
"""

from __future__ import annotations

import datetime
import difflib
import json
import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ValidationError

from diffdrive.scenario.schema import Scenario

# Words users reach for, and the schema's (paper's) names for them.
ALIASES = {"mass": "m", "inertia": "I", "radius": "r", "wheel_radius": "r", "half_track": "l",
           "pose": "initial_pose", "velocity": "initial_velocity", "law": "kinematic"}


class ScenarioError(ValueError):
    """Invalid scenario input; ``str()`` is the one-line message for the user."""


def preset_names() -> list[str]:
    """Names of the shipped presets, sorted."""
    root = resources.files("diffdrive.scenario") / "presets"
    return sorted(p.name.removesuffix(".toml") for p in root.iterdir()
                  if p.name.endswith(".toml"))


def preset_text(name: str) -> str:
    """The TOML text of a shipped preset."""
    return (resources.files("diffdrive.scenario") / "presets" / f"{name}.toml").read_text()


def parse_value(raw: str) -> Any:
    """Parse an override value as a TOML value; a bare word is a string."""
    try:
        return tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        return raw
    except RecursionError:
        raise ScenarioError(f"--set value {_short(raw)}: nested too deeply to read; "
                            "expected a number, a string, a boolean or a shallow array") from None


def _short(text: str, n: int = 40) -> str:
    return repr(text if len(text) <= n else text[:n - 3] + "...")




def _model_at(path: tuple[str, ...]) -> type[BaseModel] | None:
    """The schema model that holds the keys under ``path`` (None if it is not a table)."""
    model: type[BaseModel] = Scenario
    for part in path:
        field = model.model_fields.get(part)
        if field is None:
            return None
        ann = field.annotation
        if part == "reference":
            return None  # a union; suggestions come from the chosen kind
        cand = [a for a in getattr(ann, "__args__", (ann,)) if isinstance(a, type)
                and issubclass(a, BaseModel)]
        if not cand:
            return None
        model = cand[0]
    return model


def _suggest(loc: tuple[str, ...], data: dict[str, Any]) -> str:
    """A "did you mean" hint for an unknown key."""
    from diffdrive.scenario import schema

    parent, key = loc[:-1], loc[-1]
    if parent == ("reference",):
        kind = data.get("reference", {}).get("kind", "line")
        models: dict[str, type[BaseModel]] = {
            "line": schema.LineReference, "circle": schema.CircleReference,
            "figure8": schema.Figure8Reference, "waypoints": schema.WaypointReference,
            "wheel_rates": schema.WheelRateReference}
        model: type[BaseModel] | None = models.get(kind)
    else:
        model = _model_at(parent)
    if model is None:
        return ""
    close = [ALIASES[key]] if ALIASES.get(key) in model.model_fields else []
    close = close or difflib.get_close_matches(key, list(model.model_fields), n=1, cutoff=0.6)
    if close:
        return f"; did you mean '{'.'.join((*parent, close[0]))}'?"
    return f"; known keys here: {', '.join(model.model_fields)}"


def _format_error(source: str, err: Any, data: dict[str, Any]) -> str:
    loc = tuple(str(p) for p in err["loc"])
    # drop the discriminator tag pydantic puts in the location of a tagged union
    if len(loc) >= 2 and loc[0] == "reference" and loc[1] in {"line", "circle", "figure8",
                                                                "waypoints", "wheel_rates"}:
        loc = (loc[0], *loc[2:])
    key = ".".join(loc) if loc else "(top level)"
    value = err.get("input")
    if err["type"] == "extra_forbidden":
        return f"{source}: unknown key '{key}'{_suggest(loc, data)}"
    if err["type"] == "missing":
        return f"{source}: key '{key}' is missing"
    if not loc or isinstance(value, dict) and err["type"] == "value_error":
        # a check across keys: its message names them
        msg = err["msg"].removeprefix("Value error, ")
        where = f"[{key}] " if loc and not msg.startswith(key) else ""
        return f"{source}: {where}{msg}"
    shown = repr(value) if not isinstance(value, dict) else "{…}"
    if len(shown) > 60:
        shown = shown[:57] + "..."
    msg = err["msg"].removeprefix("Value error, ")
    return f"{source}: key '{key}' = {shown}: expected {msg[0].lower()}{msg[1:]}"


def set_key(data: dict[str, Any], dotted: str, value: Any) -> None:
    """Set ``data['a']['b'] = value`` for ``dotted = 'a.b'``, creating tables as needed."""
    parts = dotted.split(".")
    node = data
    for part in parts[:-1]:
        nxt = node.setdefault(part, {})
        if not isinstance(nxt, dict):
            raise ScenarioError(f"--set {dotted}: '{part}' is a value, not a table")
        node = nxt
    node[parts[-1]] = value


def _reject_non_finite(source: str, data: Any, path: str = "") -> None:
    """TOML allows nan and inf; no scenario key accepts them. Nor a TOML date or time."""
    if isinstance(data, dict):
        for k, v in data.items():
            _reject_non_finite(source, v, f"{path}.{k}" if path else k)
    elif isinstance(data, list):
        for v in data:
            _reject_non_finite(source, v, path)
    elif isinstance(data, float) and not math.isfinite(data):
        raise ScenarioError(f"{source}: key '{path}' = {data}: expected a finite number")
    elif isinstance(data, datetime.date | datetime.time):
        raise ScenarioError(f"{source}: key '{path}' = {data.isoformat()}: a TOML date or "
                            "time, expected a number, a string or a boolean")


def no_such_preset(spec: str, what: str = "no such preset") -> ScenarioError:
    """The one line for a name that is no preset: the closest preset when one is near (a typo
    such as paper-stright, or a .toml name of a preset), then the list."""
    names = preset_names()
    stem = Path(spec).name.removesuffix(".toml")
    close = difflib.get_close_matches(stem, names, n=1, cutoff=0.6)
    hint = f"; did you mean '{close[0]}'?" if close else ""
    return ScenarioError(f"{spec}: {what}{hint} (presets: {', '.join(names)})")


def read_scenario_data(spec: str) -> tuple[dict[str, Any], str]:
    """Read a preset name or a TOML path into a dict. Returns (data, source label)."""
    path = Path(spec)
    if spec in preset_names() and not path.is_file():
        return tomllib.loads(preset_text(spec)), f"preset '{spec}'"
    if path.is_dir():
        raise ScenarioError(f"{spec}: is a folder; expected a preset name or a TOML file")
    if not path.exists():
        raise no_such_preset(spec, "no such file or preset")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    except RecursionError:
        raise ScenarioError(f"{path}: nested too deeply to read; expected a scenario's "
                            "tables and arrays") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{path}: cannot read: {exc}") from None
    _inline_landmark_map(data, path)
    return data, str(path)


def _inline_landmark_map(data: dict[str, Any], path: Path) -> None:
    """``sensors.landmarks.map_file`` (a CSV of id, x, y[, σ] rows, a header line allowed,
    relative to the scenario file) read into ``sensors.landmarks.map``."""
    lm = data.get("sensors", {}).get("landmarks", {}) if isinstance(
        data.get("sensors"), dict) else {}
    if not isinstance(lm, dict) or "map_file" not in lm:
        return
    name = lm.pop("map_file")
    if "map" in lm:
        raise ScenarioError(f"{path}: sensors.landmarks has both map and map_file = {name!r}: "
                            "expected one of them")
    if not isinstance(name, str):
        raise ScenarioError(f"{path}: sensors.landmarks.map_file = {name!r}: expected a path")
    f = (path.parent / name) if not Path(name).is_absolute() else Path(name)
    rows: list[list[float]] = []
    try:
        lines = f.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{path}: sensors.landmarks.map_file = {name!r}: cannot read: "
                            f"{exc}") from None
    for n, line in enumerate(lines, 1):
        cells = [c.strip() for c in line.replace(";", ",").split(",") if c.strip()]
        if not cells or line.lstrip().startswith("#"):
            continue
        try:
            vals = [float(c) for c in cells]
        except ValueError:
            if not rows and n == 1:  # a header line
                continue
            raise ScenarioError(f"{f}: line {n}: {line.strip()!r}: expected id, x, y[, sigma]"
                                " numbers") from None
        if len(vals) not in (3, 4) or not all(math.isfinite(v) for v in vals):
            raise ScenarioError(f"{f}: line {n}: {line.strip()!r}: expected id, x, y[, sigma]"
                                " finite numbers")
        rows.append(vals)
    lm["map"] = rows


def validate(data: dict[str, Any], source: str) -> Scenario:
    """Validate a scenario dict; raise ScenarioError with the first problem on one line.

    Types are strict (pydantic's strict mode, on the data as JSON, so that an array is a
    tuple's value): a boolean is not a number (``dt = true``), a string is not one
    (``dt = "0.02"``), a number is not a boolean (``enabled = 1``), a float is not an integer
    (``seed = 1.0``); an integer is a float's value (``duration = 10``)."""
    try:
        _reject_non_finite(source, data)
        text = json.dumps(data)
    except RecursionError:
        raise ScenarioError(f"{source}: nested too deeply to read; expected a scenario's "
                            "tables and arrays") from None
    try:
        return Scenario.model_validate_json(text, strict=True)
    except ValidationError as exc:
        raise ScenarioError(_format_error(source, exc.errors()[0], data)) from None


def load_scenario(spec: str, overrides: list[str] | None = None) -> Scenario:
    """Load a preset or file and apply ``key.path=value`` overrides.

    Args:
        spec: a preset name (see :func:`preset_names`) or a path to a TOML file.
        overrides: strings like ``"controller.C2=4"`` or ``"robot.initial_pose=[0, 2, 0]"``.
    """
    data, source = read_scenario_data(spec)
    for item in overrides or []:
        if "=" not in item:
            raise ScenarioError(f"--set {item!r}: expected key.path=value")
        key, raw = item.split("=", 1)
        key = key.strip()
        if not key:
            raise ScenarioError(f"--set {item!r}: expected key.path=value")
        set_key(data, key, parse_value(raw.strip()))
    if overrides:
        source = f"{source} (with --set)"
    folder = Path(spec).resolve().parent if Path(spec).is_file() else Path.cwd()
    _anchor_component_files(data, folder)
    return validate(data, source)


#: the keys that name a component (docs/scenario.md); their "./file.py:attribute" values are
#: files of the scenario's folder
COMPONENT_KEYS = ("controller.kinematic", "controller.dynamic", "estimation.pose_filter",
                  "estimation.velocity_filter", "robot.plant", "reference.function")


def _anchor_component_files(data: dict[str, Any], folder: Path) -> None:
    """A component ``"./laws.py:my_law"`` (or ``"../…"``) is a file of the scenario file's
    folder (the current folder for a preset): its path made absolute, so that it names the
    same file from anywhere (a worker, a written scenario.json)."""
    for key in COMPONENT_KEYS:
        *parents, last = key.split(".")
        node: Any = data
        for part in parents:
            node = node.get(part) if isinstance(node, dict) else None
        value = node.get(last) if isinstance(node, dict) else None
        if isinstance(value, str) and value.startswith(("./", "../")) and ":" in value:
            file, _, attr = value.rpartition(":")
            node[last] = f"{(folder / file).resolve()}:{attr}"
