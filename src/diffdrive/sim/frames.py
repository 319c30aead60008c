"""A :class:`~diffdrive.sim.engine.Result` as pandas DataFrames (the ``pandas`` extra).

pandas is imported only here, and only when a frame is asked for, so ``diffdrive`` runs without
it; a missing pandas gives one line naming the extra to install.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import NDArray

from diffdrive.estimation.detect import CATEGORIES

if TYPE_CHECKING:
    import pandas as pd

    from diffdrive.sim.engine import Result

PANDAS_HINT = "pip install 'diffdrive[pandas]'"


def _pandas(what: str) -> Any:
    try:
        import pandas
    except ImportError:
        raise ImportError(f"{what} needs pandas, which is not installed: {PANDAS_HINT}") from None
    return pandas


def metric_columns(res: Result) -> dict[str, NDArray[Any]]:
    """One (N,) column a quantity: ``seed`` (exact Python ints), ``status``, then every metric.
    A metric that does not exist for a member (never settled, no update) is NaN; a code
    (estimation.detect.CATEGORIES: the fault found) is its label."""
    cols: dict[str, NDArray[Any]] = {"seed": np.asarray(res.seeds, dtype=object),
                                     "status": res.status}
    for k, v in res.metrics.items():
        cols[k] = (np.array([CATEGORIES[k][int(c)] for c in v], dtype=object)
                   if k in CATEGORIES else v)
    return cols


def metrics_frame(res: Result) -> pd.DataFrame:
    """The per-member metrics: one row a member (index ``member``, 0 … N − 1), columns
    ``seed``, ``status``, ``stop_reason`` ("" when it ran to the end), then every metric of
    ``res.metrics`` (docs/scenario.md, Outputs)."""
    pd = _pandas("Result.metrics_frame()")
    cols = metric_columns(res)
    df = pd.DataFrame({"seed": cols.pop("seed").tolist(), "status": res.status.astype(str),
                       "stop_reason": res.reasons, **cols})
    df.index.name = "member"
    return df


def trajectory_frame(res: Result, format: Literal["long", "wide"] = "long"  # noqa: A002
                     ) -> pd.DataFrame:
    """The kept members' trajectories.

    ``"long"`` (tidy): one row a kept member and recorded row, columns ``member`` (its index in
    the batch), ``step`` (k of t_k = k dt), then every channel (``t``, ``x``, …, docs/scenario.md),
    (rows · K) rows. ``"wide"``: one row a recorded row, index ``t``, columns a MultiIndex
    (channel, member), so ``df["x"][3]`` is member 3's x over time. A member that stopped early
    repeats its frozen state after ``res.end_step`` (docs/step.md).
    """
    pd = _pandas("Result.to_dataframe()")
    if format not in ("long", "wide"):
        raise ValueError(f"format = {format!r}: expected 'long' or 'wide'")
    names = list(res.trajectories)
    t = res.trajectories["t"]                     # (rows, K)
    rows, k = t.shape
    members = res.kept.astype(np.int64) % max(res.n, 1)
    if format == "wide":
        data = {(c, int(m)): res.trajectories[c][:, j] for c in names if c != "t"
                for j, m in enumerate(members)}
        df = pd.DataFrame(data, index=pd.Index(t[:, 0] if k else np.zeros(0), name="t"))
        df.columns = pd.MultiIndex.from_tuples(list(data), names=["channel", "member"])
        return df
    long: dict[str, NDArray[Any]] = {
        "member": np.repeat(members, rows),
        "step": np.rint(t.T.reshape(-1) / res.scenario.dt).astype(np.int64)}
    long.update({c: res.trajectories[c].T.reshape(-1) for c in names})
    return pd.DataFrame(long)
