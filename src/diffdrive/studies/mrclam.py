"""`diffdrive study mrclam DATA [DATA2]`: real robots calibrated once, then used.

For each robot of a UTIAS MRCLAM dataset (Leung, Halpern, Barfoot and Liu, IJRR 30(8):969–974,
2011): the noise of the imported model (its ``[fit] params``) is fitted on the first ``split``
seconds of the robot's log, from the innovations alone (no truth read), then the fitted model
filters and smooths the rest of the log, started at the Vicon pose there (the dataset's
convention), and is scored against Vicon. With two dataset folders the noise is fitted on the
first (its whole log) and used on the second (a robot calibrated on one day, used on another).
The FilterPy EKF peer (:mod:`diffdrive.studies.mrclam_peer`, the textbook σ's), without and
with its 99 % gate, runs on the same rows in the same process.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from diffdrive.datasets.mrclam import MrclamError
from diffdrive.datasets.mrclam_import import MrclamImport, check_folder, import_mrclam
from diffdrive.logs.estimate import Estimate, estimate_log
from diffdrive.logs.fit import FitResult, decorrelated, fit_noise, written_values
from diffdrive.logs.offline import scenario_noise
from diffdrive.scenario import Scenario
from diffdrive.scenario.loader import validate
from diffdrive.studies.tables import write_table

#: the robots of a published MRCLAM dataset
ROBOTS = (1, 2, 3, 4, 5)
#: seconds of a log the noise is fitted on (the rest is the test part)
SPLIT_S = 450.0
#: what the study holds its filter to (the real-robots issue's bar): the position RMSE at most
#: this share of the better peer's, the mean NEES at most NEES_MAX, the smoother's RMSE at most
#: SMOOTHER_SHARE of the filter's
PEER_SHARE = 0.85
NEES_MAX = 9.0
SMOOTHER_SHARE = 0.7


@dataclass
class RobotResult:
    """One robot: where it was fitted and tested, the fitted values, the scores."""

    robot: int
    fit_on: str
    test_on: str
    fitted: dict[str, float]
    fit_seconds: float
    estimate_seconds: float
    engine: dict[str, float]
    peer: dict[str, dict[str, float]] = field(default_factory=dict)
    test_rows: int = 0
    estimate: Estimate | None = None
    log: Any = None
    landmarks: Any = None
    #: the reading σ's scaling for correlated readings (logs.fit.decorrelated): name → τ
    correlation_factor: dict[str, float] = field(default_factory=dict)

    @property
    def best_peer_rmse(self) -> float:
        return min(p["position_rmse"] for p in self.peer.values())

    def checks(self) -> dict[str, bool]:
        e = self.engine
        return {"rmse_vs_peer": e["rmse_position_filter_m"] <= PEER_SHARE * self.best_peer_rmse,
                "nees": e["nees_mean_filter"] <= NEES_MAX,
                "smoother": e["rmse_position_smoother_m"]
                <= SMOOTHER_SHARE * e["rmse_position_filter_m"]}


def model_of(imp: MrclamImport) -> Scenario:
    """The imported robot's scenario (its TOML text), validated."""
    import tomllib

    return validate(tomllib.loads(imp.scenario), f"{imp.record.folder} robot {imp.record.robot}")


def prepare(data: list[Path], robots: list[int], split: float) -> None:
    """One line (MrclamError) unless every folder holds every robot and the split is usable."""
    if not 1 <= len(data) <= 2:
        raise MrclamError(f"study mrclam: {len(data)} dataset folders, expected one (fit on "
                          "its first part, test on the rest) or two (fit on the first, test "
                          "on the second)")
    for d in data:
        for r in robots:
            check_folder(d, r)
    if len(data) == 1 and not split > 0:
        raise MrclamError(f"study mrclam: --split {split!r}: expected a positive number of "
                          "seconds to fit on")


def run_robot(data: list[Path], robot: int, split: float) -> RobotResult:
    """Fit on the first part (or the first dataset), estimate and score on the rest."""
    from diffdrive.studies.mrclam_peer import peer_ekf

    if len(data) == 1:
        fit_imp = import_mrclam(data[0], robot, end=split)
        test_imp = import_mrclam(data[0], robot, start=split)
        fit_on, test_on = f"{data[0].name} 0–{split:g} s", f"{data[0].name} {split:g} s–end"
    else:
        fit_imp, test_imp = import_mrclam(data[0], robot), import_mrclam(data[1], robot)
        fit_on, test_on = data[0].name, data[1].name
    fit_model, test_model = model_of(fit_imp), model_of(test_imp)
    params = list(fit_model.fit.params) if fit_model.fit is not None else []
    t0 = time.perf_counter()
    fit: FitResult = fit_noise([fit_imp.log], fit_model, params)
    if fit_model.fit is not None and fit_model.fit.correlated_readings:
        fit = decorrelated(fit, [fit_imp.log], fit_model)
    fit_s = time.perf_counter() - t0
    # what fitted_params.toml would hold: the estimates, or the model's value where the log
    # leaves a side open (logs.fit.written_values), as a user's --overlay would lay them
    noise = dict(zip(fit.names, written_values(fit, scenario_noise(fit_model)).tolist(),
                     strict=True))
    t0 = time.perf_counter()
    est = estimate_log(test_imp.log, test_model, noise)
    est_s = time.perf_counter() - t0
    s = est.summary
    engine = {k: float(s[k]) for k in ("rmse_position_filter_m", "rmse_position_smoother_m",
                                       "nees_mean_filter", "nees_mean_smoother",
                                       "max_position_error_filter_m", "gate_recoveries",
                                       "gate_rejections")}
    landmarks = {int(r[0]): (float(r[1]), float(r[2]))
                 for r in test_model.sensors.landmarks.map}
    peer = {}
    for tag, gate in (("no_gate", False), ("gate_99", True)):
        p = peer_ekf(test_imp.log, gate, landmarks)
        peer[tag] = {"position_rmse": float(p["position_rmse"]),
                     "mean_nees": float(p["mean_nees"]), "seconds": float(p["seconds"])}
    return RobotResult(robot, fit_on, test_on, {k: float(v) for k, v in noise.items()}, fit_s,
                       est_s, engine, peer, int(test_imp.log.t.size), est, test_imp.log,
                       landmarks, dict(fit.extra.get("correlation_factor", {})))


def run_study(data: list[Path], robots: list[int], split: float = SPLIT_S) -> list[RobotResult]:
    return [run_robot(data, r, split) for r in robots]


HEADER = ["robot", "fit on", "test on", "filter RMSE m", "smoother RMSE m", "filter NEES",
          "smoother NEES", "peer RMSE m", "peer NEES", "peer gated RMSE m", "peer gated NEES",
          "RMSE / better peer", "filter max error m", "recoveries", "fit s"]


def rows(results: list[RobotResult]) -> list[list[object]]:
    out: list[list[object]] = []
    for r in results:
        e, p = r.engine, r.peer
        out.append([r.robot, r.fit_on, r.test_on, e["rmse_position_filter_m"],
                    e["rmse_position_smoother_m"], e["nees_mean_filter"], e["nees_mean_smoother"],
                    p["no_gate"]["position_rmse"], p["no_gate"]["mean_nees"],
                    p["gate_99"]["position_rmse"], p["gate_99"]["mean_nees"],
                    e["rmse_position_filter_m"] / r.best_peer_rmse,
                    e["max_position_error_filter_m"], int(e["gate_recoveries"]), r.fit_seconds])
    return out


def summary(results: list[RobotResult]) -> dict[str, Any]:
    return {"study": "mrclam",
            "bars": {"rmse_share_of_better_peer": PEER_SHARE, "nees_max": NEES_MAX,
                     "smoother_share_of_filter": SMOOTHER_SHARE},
            "robots": [{"robot": r.robot, "fit_on": r.fit_on, "test_on": r.test_on,
                        "fitted": r.fitted, "correlation_factor": r.correlation_factor,
                        "fit_seconds": r.fit_seconds,
                        "estimate_seconds": r.estimate_seconds, "test_rows": r.test_rows,
                        **r.engine, "peer": r.peer, "best_peer_rmse_m": r.best_peer_rmse,
                        "checks": r.checks()} for r in results]}


def write(folder: Path, results: list[RobotResult]) -> dict[str, Any]:
    from diffdrive.report import write_report
    from diffdrive.sim.output import write_json
    from diffdrive.viz.logs import error_figure, path_figure

    write_table(folder, "table", HEADER, rows(results))
    doc = summary(results)
    write_json(folder / "summary.json", doc)
    figs = folder / "figures"
    figs.mkdir()
    for r in results:
        assert r.estimate is not None and r.log is not None
        marks = np.array(list(r.landmarks.values()))
        path_figure(r.log, r.estimate, figs / f"robot{r.robot}_path.png", landmarks=marks,
                    title=f"robot {r.robot}, {r.test_on}: the path over Vicon, 2σ ellipses")
        error_figure(r.log, r.estimate, figs / f"robot{r.robot}_errors.png",
                     f"robot {r.robot}, {r.test_on}: errors against Vicon, ±2σ")
    write_report(folder, title="UTIAS MRCLAM: noise fitted on one part, used on another, "
                               "scored against Vicon")
    return {"summary": doc}


def text(results: list[RobotResult]) -> str:
    from diffdrive.studies.tables import text as table_text

    return table_text(HEADER, rows(results))
