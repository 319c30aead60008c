"""Objectives over a batch's per-run metrics, e.g.
``"p95:final_position_error_m + 0.01*max:max_abs_torque"``.

A *term* is ``STAT:METRIC``; STAT is one of :func:`diffdrive.analysis.stats.describe`'s
statistics (mean, std, p5, p50, p95, max) of the metric's finite values over the batch's runs.
``failed`` is the share of runs that did not finish "ok" (diverged, left the arena, or in a
failed chunk). Terms combine with numbers, + − × / ** and parentheses. The same evaluator
gives the sweep's ``--metric/--stat`` value and the tuner's objective.
"""

from __future__ import annotations

import ast
import math
import operator
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from diffdrive.analysis.stats import describe

STATS = ("mean", "std", "p5", "p50", "p95", "max")
_TERM = re.compile(r"\b([A-Za-z_][A-Za-z0-9_]*)\s*:\s*([A-Za-z_][A-Za-z0-9_]*)")
_OPS: dict[type, Callable[..., float]] = {
    ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul,
    ast.Div: operator.truediv, ast.Pow: operator.pow, ast.USub: operator.neg,
    ast.UAdd: operator.pos}


class ObjectiveError(ValueError):
    """An objective that cannot be parsed; the message names the text and what was expected."""


@dataclass(frozen=True)
class Objective:
    """A parsed objective: its text, its terms (stat, metric) and the expression over them."""

    text: str
    terms: tuple[tuple[str, str], ...]
    tree: ast.Expression

    @classmethod
    def parse(cls, text: str, metrics: Mapping[str, Any] | None = None) -> Objective:
        """Parse ``text``; with ``metrics`` (the names a batch records), check every metric."""
        terms: list[tuple[str, str]] = []

        def name(m: re.Match[str]) -> str:
            stat, metric = m.group(1), m.group(2)
            if stat not in STATS:
                raise ObjectiveError(f"{text!r}: statistic {stat!r}: expected one of "
                                     f"{', '.join(STATS)}")
            if metrics is not None and metric not in metrics:
                raise ObjectiveError(f"{text!r}: metric {metric!r}: expected one of "
                                     f"{', '.join(sorted(metrics))}")
            if (stat, metric) not in terms:
                terms.append((stat, metric))
            return f"_t{terms.index((stat, metric))}"

        src = _TERM.sub(name, text)
        try:
            tree = ast.parse(src, mode="eval")
        except SyntaxError:
            raise ObjectiveError(f"{text!r}: expected terms STAT:METRIC combined with numbers, "
                                 "+ - * / ** and parentheses") from None
        for node in ast.walk(tree):
            ok = isinstance(node, ast.Expression | ast.BinOp | ast.UnaryOp | ast.Load
                            | ast.operator | ast.unaryop)
            ok |= isinstance(node, ast.Constant) and isinstance(node.value, int | float)
            ok |= isinstance(node, ast.Name) and (node.id == "failed" or node.id.startswith("_t"))
            ok &= not isinstance(node, ast.operator) or type(node) in _OPS
            if not ok:
                what = node.id if isinstance(node, ast.Name) else type(node).__name__
                raise ObjectiveError(f"{text!r}: {what!r} is not allowed: expected terms "
                                     "STAT:METRIC (e.g. p95:final_position_error_m), 'failed', "
                                     "numbers and + - * / **")
        if not terms and "failed" not in src:
            raise ObjectiveError(f"{text!r}: expected at least one term STAT:METRIC")
        return cls(text, tuple(terms), tree)

    def term_values(self, metrics: Mapping[str, NDArray[Any]]) -> dict[str, float]:
        """Each term's value, keyed ``stat:metric``."""
        return {f"{s}:{m}": describe(metrics[m])[s] for s, m in self.terms}

    def __call__(self, metrics: Mapping[str, NDArray[Any]], status: NDArray[Any]) -> float:
        """The objective of a batch (NaN if a term has no finite value)."""
        env = {f"_t{i}": v for i, v in enumerate(self.term_values(metrics).values())}
        env["failed"] = failed_share(status)
        try:
            return float(_eval(self.tree.body, env))
        except (ZeroDivisionError, OverflowError):
            return math.nan


def failed_share(status: NDArray[Any]) -> float:
    s = np.asarray(status)
    return float(np.mean(s != "ok")) if s.size else math.nan


def _eval(node: ast.AST, env: Mapping[str, float]) -> float:
    if isinstance(node, ast.Constant) and isinstance(node.value, int | float):
        return float(node.value)
    if isinstance(node, ast.Name):
        return env[node.id]
    if isinstance(node, ast.UnaryOp):
        return _OPS[type(node.op)](_eval(node.operand, env))
    if isinstance(node, ast.BinOp):
        return _OPS[type(node.op)](_eval(node.left, env), _eval(node.right, env))
    raise ObjectiveError(f"cannot evaluate {type(node).__name__}")


def metric_names(scenario: Any) -> list[str]:
    """The per-run metrics a batch of ``scenario`` records (from a one-step run)."""
    from diffdrive.sim.engine import simulate

    short = scenario.model_copy(update={"duration": scenario.dt})
    return list(simulate(short, seeds=[0], keep=0).metrics)
