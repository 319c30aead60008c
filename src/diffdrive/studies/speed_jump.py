"""The speed-jump study: peak command, torque and settling time against the initial error.

Xu et al. (2020) motivate the shunting neuron by the speed jump of conventional backstepping:
v_r = C1 e_D + v_d cos e_θ starts at C1 e_D(0), so it grows linearly with the initial error,
while the bioinspired v_r = v_s + v_d cos e_θ stays within [−D − v_d, B + v_d] (model.md §4).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from diffdrive.scenario import load_scenario
from diffdrive.scenario.schema import Scenario
from diffdrive.sim.engine import Result, simulate

LAWS = ("backstepping", "bioinspired")


@dataclass
class SpeedJump:
    errors: NDArray[np.float64]  # (E,) initial longitudinal errors [m]
    results: dict[str, Result]  # law → batch over the errors
    scenario: Scenario

    def table(self) -> tuple[list[str], list[list[object]]]:
        header = ["initial error [m]"]
        for law in LAWS:
            header += [f"{law} peak |v_cmd|", f"{law} peak |tau|", f"{law} settling [s]"]
        rows: list[list[object]] = []
        for i, e in enumerate(self.errors):
            row: list[object] = [float(e)]
            for law in LAWS:
                m = self.results[law].metrics
                row += [float(m["max_abs_v_cmd"][i]), float(m["max_abs_torque"][i]),
                        float(m["settling_time_s"][i])]
            rows.append(row)
        return header, rows


def run_speed_jump(errors: NDArray[np.float64] | None = None, duration: float = 20.0,
                   overrides: list[str] | None = None) -> SpeedJump:
    """Sweep the initial error, 0.1 m to 20 m by default, for both laws, as one batch each.

    The robot starts at the origin at rest, the reference line starts ``e`` ahead of it, so
    e_D(0) = e, e_L(0) = e_θ(0) = 0.
    """
    errs = np.geomspace(0.1, 20.0, 12) if errors is None else np.asarray(errors, float)
    base = load_scenario("speed-jump", [f"duration={duration}", *(overrides or [])])
    results = {}
    for law in LAWS:
        s = base.model_copy(update={"controller": base.controller.model_copy(
            update={"kinematic": law})})
        # shifting the robot back by e is the same as starting the reference e ahead
        start = np.asarray(base.reference.start)  # type: ignore[union-attr]
        poses = np.column_stack([start[0] - errs, np.full_like(errs, start[1]),
                                 np.zeros_like(errs)])
        results[law] = simulate(s, seeds=[base.seed] * len(errs), initial_poses=poses,
                                keep=len(errs))
    return SpeedJump(errs, results, base)
