"""The paper's law as a policy on the environments' observations (a baseline, and the check
that an env-step is a loop step: this policy in the env reproduces ``simulate``)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from diffdrive.control import (
    TrackingError,
    kinematic_command,
    saturate,
    shunting_step,
    torque_law,
)
from diffdrive.scenario.schema import Scenario
from diffdrive.sim.engine import robot_params

Array = NDArray[np.float64]


class BioinspiredPolicy:
    """Bioinspired backstepping (and, for ``action="command"``, the torque law) through the
    batched :mod:`diffdrive.control` functions, with its own shunting neuron per env.

    Call it with observations (N, OBS_DIM) (or (OBS_DIM,)); it returns the actions for
    ``action`` = "velocity" (N, 2) or "command" (N, 4). An observation with t = 0 starts that
    env's neuron at rest (v_s = 0), so it follows the envs' resets by itself.
    """

    def __init__(self, scenario: Scenario, action: str = "velocity") -> None:
        if action not in ("velocity", "command"):
            raise ValueError(f"action: {action!r}; expected 'velocity' or 'command'")
        self.s, self.action = scenario, action
        self.p = robot_params(scenario)
        self.v_s: Array = np.zeros(0)

    def __call__(self, obs: Array) -> Array:
        o = np.atleast_2d(np.asarray(obs, dtype=np.float64))
        n = o.shape[0]
        if self.v_s.shape != (n,):
            self.v_s = np.zeros(n)
        self.v_s[o[:, 12] == 0.0] = 0.0
        c, p, inf = self.s.controller, self.p, np.inf
        e_D, e_L, e_th, v, w = o[:, 0], o[:, 1], o[:, 2], o[:, 3], o[:, 4]
        err = TrackingError(np.full(n, np.nan), np.full(n, np.nan), e_D, e_L, e_th)
        k = kinematic_command("bioinspired", err, self.v_s, v, w, o[:, 8], o[:, 9], o[:, 10],
                              o[:, 11], c.C1, c.C2, c.C3, c.A, c.B, c.D)
        v_r = saturate(k.v_r, c.v_max or inf)
        w_r = saturate(k.omega_r, c.omega_max or inf)
        # the neuron over the step with e_D held, as the loop steps its own (docs/step.md §8)
        self.v_s = shunting_step(self.v_s, e_D, c.A, c.B, c.D, self.s.dt)
        if self.action == "velocity":
            out = np.stack([v_r, w_r], axis=1)
        else:
            tau = saturate(torque_law(v_r, w_r, k.v_r_dot, k.omega_r_dot, v, w, c.C4, c.C5, p),
                           p.tau_max)
            out = np.concatenate([np.stack([v_r, w_r], axis=1), tau], axis=1)
        return out if np.ndim(obs) == 2 else out[0]
