"""What the controller sees: the true state, or the estimators' view of it.

A feedback object has a small life cycle that the loop drives::

    start(pose0, V0, eps0)  → estimate(pose, V) → after_plant(step, pose, V, tau, eps, alive) → …
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from diffdrive.models import RobotParams
from diffdrive.scenario.schema import Scenario

Array = NDArray[np.float64]


class TrueStateFeedback:
    """The controller uses the true pose and velocity."""

    is_truth = True
    noise_dim = 0
    channels: tuple[str, ...] = ()

    def start(self, pose: Array, V: Array, eps0: Array, nominal: Array | None = None) -> None:
        """Nothing to initialise."""

    def estimate(self, pose: Array, V: Array) -> tuple[Array, Array]:
        return pose, V

    def after_plant(self, step: int, pose: Array, V: Array, tau: Array, eps: Array,
                    alive: NDArray[np.bool_]) -> None:
        """Nothing to update."""

    def accumulate(self, step: int, st: Any, alive: NDArray[np.bool_]) -> None:
        """No estimation metrics."""

    def metrics(self) -> dict[str, Array]:
        return {}

    def failed(self) -> NDArray[np.bool_] | None:
        return None

    def log(self) -> dict[str, Array]:
        return {}

    def extras(self) -> dict[str, Any]:
        return {}


def make_feedback(s: Scenario, p: RobotParams, n: int, seeds: Any = None) -> Any:
    """The feedback the scenario asks for."""
    if s.estimation.enabled:
        from diffdrive.sim.estimator_feedback import EstimatorFeedback

        return EstimatorFeedback(s, p, n, seeds)
    return TrueStateFeedback()
