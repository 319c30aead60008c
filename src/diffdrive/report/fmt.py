"""Text for the report: numbers formatted by what they mean, human labels of the metrics,
captions, and the TOML-like echo of a scenario.

One place decides how a quantity reads: a position error of 0.0142 m is "14.2 mm", a speed
"1.18 m/s", a count "20", a p-value "2e-15". Tables put the unit in the column header and format
a whole column in one unit, so a column reads down.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

MAX_INLINE_ITEMS = 20
#: an open side of a fitted interval, as the CLI and the report say it
OPEN_SIDES = {"low": "below", "high": "above", "both": "on either side"}
_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


@dataclass(frozen=True)
class Quantity:
    """How a metric reads: its label, the unit its value is stored in, and whether it is a
    length shown in mm when small."""

    label: str
    unit: str = ""
    integer: bool = False


# The metrics of metrics.json / summary.json, by name. A metric missing here gets a label from
# its name (suffix _m → metres, _s → seconds, _rad → radians).
METRICS: dict[str, Quantity] = {
    "final_position_error_m": Quantity("final position error", "m"),
    "rmse_position_error_m": Quantity("RMS position error", "m"),
    "peak_position_error_m": Quantity("peak position error", "m"),
    "max_abs_v_cmd": Quantity("peak commanded speed", "m/s"),
    "max_abs_omega_cmd": Quantity("peak commanded turn rate", "rad/s"),
    "max_abs_torque": Quantity("peak wheel torque", "N m"),
    "lyapunov_max_increase": Quantity("largest rise of V1"),
    "settling_time_s": Quantity("settling time", "s"),
    "v_s_min": Quantity("neuron state v_s, min"),
    "v_s_max": Quantity("neuron state v_s, max"),
    "steps_run": Quantity("steps run", integer=True),
    "rmse_estimation_position_m": Quantity("RMS estimation error, position", "m"),
    "max_estimation_position_error_m": Quantity("peak estimation error, position", "m"),
    "rmse_estimation_heading_rad": Quantity("RMS estimation error, heading", "rad"),
    "nees_mean": Quantity("mean NEES (pose)"),
    "nis_mean": Quantity("mean NIS"),
    "covariance_repairs": Quantity("covariance repairs", integer=True),
    "dropouts": Quantity("dropouts", integer=True),
    "outliers_injected": Quantity("outliers injected", integer=True),
    "gate_rejections": Quantity("gate rejections", integer=True),
    "fault_detection_time_s": Quantity("fault detected at", "s"),
    "fault_class": Quantity("fault found"),
    "fault_sensor": Quantity("fault seen by"),
    "fault_alarms": Quantity("fault alarms", integer=True),
    "fault_switches": Quantity("model switches", integer=True),
}
_SUFFIX_UNITS = (("_m", "m"), ("_s", "s"), ("_rad", "rad"))
#: the adaptive noise's metrics' prefix (sim.engine.adapted_metrics)
ADAPTED = "adapted_sigma_ratio_"


def quantity(name: str) -> Quantity:
    """The label and unit of a metric (or of any column name)."""
    if name in METRICS:
        return METRICS[name]
    if name.startswith(ADAPTED):  # estimation.adaptive's, one per sensor component
        return Quantity(f"learnt σ / prior σ, {name[len(ADAPTED):].replace('_', ' ')}")
    for suffix, unit in _SUFFIX_UNITS:
        if name.endswith(suffix):
            return Quantity(name[: -len(suffix)].replace("_", " "), unit)
    return Quantity(name.replace("_", " "))


def display_unit(unit: str, values: Iterable[Any]) -> tuple[str, float]:
    """(unit shown, factor from the stored unit): lengths under a metre are shown in mm."""
    if unit != "m":
        return unit, 1.0
    finite = [abs(float(v)) for v in values if isinstance(v, int | float)
              and not isinstance(v, bool) and math.isfinite(v)]
    return ("mm", 1e3) if finite and max(finite) < 1.0 else ("m", 1.0)


def fmt_number(v: float | int, digits: int = 3) -> str:
    """A number for a reader: integers exactly, floats to ``digits`` significant figures,
    thousands without an exponent, tiny values with one."""
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if math.isnan(v):
        return "–"
    if math.isinf(v):
        return "∞" if v > 0 else "−∞"
    if v == 0:
        return "0"
    a = abs(v)
    if a >= 10 ** digits:
        return f"{v:,.0f}".replace(",", " ").replace("-", "−")
    if a < 1e-3:
        return f"{v:.{max(digits - 1, 1)}e}".replace("-", "−")
    return f"{v:.{digits}g}".replace("-", "−")


def fmt_quantity(v: Any, unit: str, with_unit: bool = True) -> str:
    """``0.0142, "m"`` → ``14.2 mm``; ``1.18, "m/s"`` → ``1.18 m/s``; None → ``–``."""
    if v is None or isinstance(v, str):
        return "–" if v is None else v
    shown, factor = display_unit(unit, [v])
    text = fmt_number(float(v) * factor)
    return f"{text} {shown}" if with_unit and shown else text


def fmt_p(p: Any) -> str:
    """A p-value: two figures, and a floor rather than a spurious tiny number."""
    if p is None or not isinstance(p, int | float) or not math.isfinite(p):
        return "–"
    return "< 0.001" if p < 1e-3 else f"{p:.2g}"


# compare's paired rows (the CLI's table and the report's)
FEW_PAIRS_NOTE = ("* on fewer than half of the pairs: the metric is not defined in the "
                  "other runs (a run that never settles has no settling time, a diverged one "
                  "no final error), so the difference speaks for the runs that have it only")


def few_pairs(row: Mapping[str, Any]) -> bool:
    """A paired row that rests on fewer than half of the pairs (the rest dropped: the metric
    was not finite in one of the two runs)."""
    total = int(row["n"]) + int(row.get("n_dropped", 0))
    return 2 * int(row["n"]) < total


def pairs_cell(row: Mapping[str, Any]) -> str:
    """``50 of 50``; ``12 of 50 *`` for a row on fewer than half (see FEW_PAIRS_NOTE)."""
    total = int(row["n"]) + int(row.get("n_dropped", 0))
    return f"{row['n']} of {total}" + (" *" if few_pairs(row) else "")


def fmt_value(v: Any) -> str:
    """Any JSON value as short readable text (numbers by :func:`fmt_number`)."""
    if v is None:
        return "–"  # JSON null: the results writer stores non-finite floats as null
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


def fmt_text_cell(s: str) -> str:
    """A CSV cell: numbers reformatted, integers and anything else as written."""
    t = s.strip()
    try:
        int(t)
        return t
    except ValueError:
        pass
    if "_" in t:  # float() accepts "1_000"; a cell like that is a label, not a number
        return t
    try:
        return fmt_number(float(t))
    except ValueError:
        return t


def is_number_text(s: str) -> bool:
    try:
        float(s.replace("−", "-").replace(" ", ""))
        return "_" not in s
    except ValueError:
        return False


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
