"""``diffdrive study plant-gap``: the same scenarios on the model plant and on MuJoCo, on common
random numbers (the same seeds, so the same disturbance and sensor noise), and what changed.

Cases: the paper's line and circle with the KF + UKF (`paper-straight-ukf`,
`paper-circle-ukf`), a TurtleBot3 Burger on a 2 m figure-eight, and the problem set's trial 5.
The presets' per-step slip (`robot.slip_std`) is set to 0 on both plants: on physics the slip
comes from friction, and common random numbers need the same noise on both sides.

Per case and plant: the final position error, the peak torque, the slip (largest |v_wheels −
v_ground|, MuJoCo only), the motor saturation (MuJoCo only), the NEES where an estimator runs;
between the plants: the path gap, the largest distance between the two true paths of a seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from diffdrive.scenario import load_scenario
from diffdrive.scenario.schema import Scenario

Array = np.ndarray

# (name, preset, overrides): the scenario each case runs, before robot.plant is set
CASES: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    ("paper-line", "paper-straight-ukf", ("robot.slip_std=0",)),
    ("paper-circle", "paper-circle-ukf", ("robot.slip_std=0",)),
    ("turtlebot-figure8", "figure8", (
        "robot.preset=turtlebot3-burger", "reference.a=1.0", "reference.b=1.0",
        "reference.period=60", "duration=60", "robot.initial_pose=[0.1, -0.1, 0.5]")),
    ("pset-trial-5", "pset-trial-5", ("robot.slip_std=0",)),
)
PLANTS = ("model", "mujoco")
METRICS = ("final_position_error_m", "max_abs_torque", "max_slip_speed",
           "motor_saturated_fraction", "nees_mean")


@dataclass
class CaseResult:
    name: str
    scenarios: dict[str, Scenario]
    results: dict[str, Any]  # plant -> Result
    seeds: list[int]

    def gap(self) -> Array:
        """(T + 1, R) distance between the two plants' true paths, per kept seed."""
        a, b = self.results["model"], self.results["mujoco"]
        return np.hypot(a.trajectories["x"] - b.trajectories["x"],
                        a.trajectories["y"] - b.trajectories["y"])


def case_scenarios(overrides: list[str] | None = None) -> dict[str, dict[str, Scenario]]:
    """case → plant → scenario (validates everything before any run)."""
    extra = list(overrides or [])
    return {name: {plant: load_scenario(spec, [*over, f"robot.plant={plant}", *extra])
                   for plant in PLANTS} for name, spec, over in CASES}


def run_plant_gap(runs: int = 5, overrides: list[str] | None = None,
                  prepared: dict[str, dict[str, Scenario]] | None = None) -> list[CaseResult]:
    """Run every case on both plants with seeds seed … seed + runs − 1, all kept."""
    from diffdrive.sim.engine import simulate

    out = []
    for name, scns in (prepared or case_scenarios(overrides)).items():
        seeds = [scns["model"].seed + i for i in range(runs)]
        res = {plant: simulate(s, seeds=seeds, keep=runs) for plant, s in scns.items()}
        out.append(CaseResult(name, scns, res, seeds))
    return out


def table(cases: list[CaseResult]) -> tuple[list[str], list[list[object]]]:
    """One row per case and plant: the metrics' means over the seeds, and the path gap."""
    header = ["case", "plant", "path gap max [m]"] + [f"{m} mean" for m in METRICS]
    rows: list[list[object]] = []
    for c in cases:
        g = float(np.nanmax(c.gap()))
        for plant in PLANTS:
            m = c.results[plant].metrics
            row: list[object] = [c.name, plant, g if plant == "mujoco" else float("nan")]
            row += [float(np.nanmean(m[k])) if k in m else float("nan") for k in METRICS]
            rows.append(row)
    return header, rows


def summary(cases: list[CaseResult]) -> dict[str, Any]:
    doc: dict[str, Any] = {}
    for c in cases:
        d: dict[str, Any] = {"seeds": c.seeds, "path_gap_max_m": float(np.nanmax(c.gap()))}
        for plant in PLANTS:
            m = c.results[plant].metrics
            d[plant] = {k: m[k].tolist() for k in METRICS if k in m}
            d[plant]["engine"] = c.results[plant].engine
        doc[c.name] = d
    return doc


def write_figures(folder: Path, cases: list[CaseResult]) -> None:
    from diffdrive.viz.study_figures import plot_overlaid_paths, plot_overlaid_series

    for c in cases:
        figs = folder / c.name
        figs.mkdir(parents=True, exist_ok=True)
        tr = {p: c.results[p].member_trajectory(0) for p in PLANTS}
        ref = (tr["model"]["x_ref"], tr["model"]["y_ref"])
        plot_overlaid_paths({f"{p} plant": (tr[p]["x"], tr[p]["y"]) for p in PLANTS}, ref,
                            figs / "paths.png", f"{c.name}: seed {c.seeds[0]}")
        t = tr["model"]["t"]
        gap = c.gap()
        plot_overlaid_series({f"seed {s}": (t, gap[:, i]) for i, s in enumerate(c.seeds)},
                             figs / "path_gap.png", "|p_mujoco − p_model| [m]",
                             f"{c.name}: path gap between the plants")
        plot_overlaid_series({f"{p} plant": (t, tr[p]["position_error"]) for p in PLANTS},
                             figs / "position_error.png", "position error [m]",
                             f"{c.name}: tracking error, seed {c.seeds[0]}", logy=True)
