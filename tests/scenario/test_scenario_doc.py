"""docs/scenario.md against the schema: the key tables in both directions, with defaults and
ranges, and the commented example (it loads, and a value that differs from the default says
so). A key removed from the schema, added to it, or given another default or range fails here.
"""

from __future__ import annotations

import math
import re
import tomllib
from pathlib import Path
from typing import Any

import pytest

from diffdrive.scenario import ScenarioError, load_scenario, validate

from .schema_keys import schema_keys

DOC = Path(__file__).resolve().parents[2] / "docs" / "scenario.md"
TEXT = DOC.read_text()


def _section(title: str) -> str:
    m = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## |\Z)", TEXT, re.S | re.M)
    assert m, f"docs/scenario.md has no section '## {title}'"
    return m.group(1)


def _tables(text: str) -> list[list[dict[str, str]]]:
    """Markdown tables as lists of rows, each a dict header → cell."""
    out, rows, header = [], [], None
    for line in [*text.splitlines(), ""]:
        if line.startswith("|"):
            cells = [c.strip().replace("\\|", "|") for c in line.strip().strip("|").split(" | ")]
            if header is None:
                header = cells
            elif not set(line) <= set("|- "):
                rows.append(dict(zip(header, cells, strict=True)))
        elif header is not None:
            out.append(rows)
            rows, header = [], None
    return out


def _doc_keys() -> tuple[dict[str, tuple[str, str]], dict[tuple[str, str], tuple[str, str]]]:
    keys: dict[str, tuple[str, str]] = {}
    ref: dict[tuple[str, str], tuple[str, str]] = {}
    for table in _tables(_section("Every key")):
        for row in table:
            key = row["key"].strip("`")
            val = (row["default"], row["range"])
            if "kind" in row:
                assert (row["kind"].strip("`"), key) not in ref, f"{key} twice"
                ref[(row["kind"].strip("`"), key)] = val
            else:
                assert key not in keys, f"{key} twice in docs/scenario.md"
                keys[key] = val
    return keys, ref


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, list) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, bool | str | dict) or isinstance(b, bool | str | dict):
        return a == b
    return math.isclose(a, b, rel_tol=1e-6) or a == b


def _parse_default(text: str) -> Any:
    return text if text in ("required", "unset") else tomllib.loads(f"v = {text}")["v"]


SCHEMA_KEYS, SCHEMA_REF = schema_keys()
DOC_KEYS, DOC_REF = _doc_keys()
EXCLUDES = re.compile(r"^(.*), ≠ (\S+)$")


def test_every_schema_key_is_documented_and_every_documented_key_exists():
    assert not sorted(set(SCHEMA_KEYS) - set(DOC_KEYS)), "keys the docs do not list"
    assert not sorted(set(DOC_KEYS) - set(SCHEMA_KEYS)), "documented keys the schema lacks"
    assert not sorted(set(SCHEMA_REF) - set(DOC_REF)), "reference keys the docs do not list"
    assert not sorted(set(DOC_REF) - set(SCHEMA_REF)), "documented reference keys not in schema"


@pytest.mark.parametrize("key", sorted(DOC_KEYS) + [f"{k}:{r}" for k, r in sorted(DOC_REF)])
def test_documented_default_and_range_are_the_schema_s(key):
    if ":" in key:
        kind, name = key.split(":")
        (doc_default, doc_range), (default, rng) = DOC_REF[(kind, name)], SCHEMA_REF[(kind, name)]
    else:
        if key not in SCHEMA_KEYS:
            pytest.fail(f"{key} is documented but not in the schema")
        (doc_default, doc_range), (default, rng) = DOC_KEYS[key], SCHEMA_KEYS[key]
    assert _same(_parse_default(doc_default), default), (key, doc_default, default)
    m = EXCLUDES.match(doc_range)
    if m:  # a value the field type allows and a check across keys refuses
        doc_range, excluded = m.groups()
        with pytest.raises(ScenarioError, match=re.escape(key)):
            load_scenario("paper-straight", [f"{key}={excluded}"])
    assert doc_range == rng, (key, doc_range, rng)


def _example() -> str:
    m = re.search(r"```toml\n(.*?)```", _section("A commented example"), re.S)
    assert m
    return m.group(1)


def test_the_commented_example_is_a_valid_scenario():
    validate(tomllib.loads(_example()), "docs/scenario.md example")


def test_the_example_says_where_it_departs_from_the_defaults():
    """Each value of the example either is the default or its comment gives the default as
    "(default X)"; X must be the schema's."""
    table, checked = "", 0
    kind = tomllib.loads(_example())["reference"]["kind"]
    for line in _example().splitlines():
        head = re.match(r"^\[+([\w.]+)\]+", line)
        if head:
            table = head.group(1) + "."
            continue
        m = re.match(r"^(\w+) = (.*?)(?:\s+#(.*))?$", line)
        if not m:
            continue
        name, raw, comment = m.group(1), m.group(2), m.group(3) or ""
        key = table + name
        default = SCHEMA_REF[(kind, key)][0] if key.startswith("reference.") else \
            SCHEMA_KEYS.get(key, SCHEMA_KEYS.get(re.sub(r"^sensors\.\w+\.", "sensors.<sensor>.",
                                                        key), (None,)))[0]
        value = tomllib.loads(f"v = {raw}")["v"]
        said = re.search(r"\(default (.*?)(?:: [^)]*)?\)", comment)
        if said:
            assert _same(_parse_default(said.group(1)), default), (key, said.group(1), default)
            assert not _same(value, default), f"{key}: says (default …) but is the default"
        else:
            assert _same(value, default), f"{key} = {raw} differs from the default {default!r}"
        checked += 1
    assert checked > 40


def test_the_readme_lists_the_sensors_a_scenario_accepts():
    from diffdrive.scenario.schema import SENSOR_KINDS, SensorsConfig

    readme = (DOC.parents[1] / "README.md").read_text()
    m = re.search(r"^- \*\*Sensors\*\* \(the `\[sensors\.\*\]` tables of a scenario\):(.*?)"
                  r"(?=^- \*\*)", readme, re.S | re.M)
    assert m, "README.md's sensor bullet has moved"
    named = re.findall(r"\(`(\w+)`\)", m.group(1))
    assert sorted(named) == sorted(SensorsConfig.model_fields) == sorted(SENSOR_KINDS)
