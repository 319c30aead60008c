"""docs/architecture.md's layering, from the source's import lines: no two modules import each
other (imports inside functions included, ``if TYPE_CHECKING:`` ones left out, since they do
not run), and below ``sim`` no module imports ``sim`` when it is imported."""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
BELOW_SIM = ("angles", "_jit", "models", "references", "control", "sensors", "estimation",
             "filterpy", "scenario", "components", "plants", "analysis")


def _name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, top_level_only: bool) -> set[str]:
    tree = ast.parse(path.read_text())
    skip = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If)
            and "TYPE_CHECKING" in ast.unparse(node.test) for n in ast.walk(node)}
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    out: set[str] = set()
    for node in nodes:
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            out |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
    return out


def _graph(top_level_only: bool = False) -> dict[str, set[str]]:
    files = {_name(p): p for p in (SRC / "diffdrive").rglob("*.py")}
    graph = {}
    for mod, path in files.items():
        deps = _imports(path, top_level_only)
        # a package re-exporting its children, or a module importing its own package, is not
        # a cycle of interest
        graph[mod] = {d for d in deps if d in files and d != mod and not d.startswith(mod + ".")
                      and not mod.startswith(d + ".")}
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycles() -> None:
    assert _cycles(_graph()) == []


def test_the_finder_finds_a_cycle() -> None:
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_below_sim_nothing_imports_sim_at_import_time() -> None:
    graph = _graph(top_level_only=True)
    low = [m for m in graph if m.partition(".")[2].split(".")[0] in BELOW_SIM]
    assert len(low) > 40
    bad = {m: sorted(d for d in graph[m] if d.startswith("diffdrive.sim")) for m in low}
    assert not {m: d for m, d in bad.items() if d}
