"""Gymnasium environments on the closed loop (docs/api.md, "Gymnasium environments").

``DiffDriveTracking-v0`` (one robot) and :class:`DiffDriveVectorEnv` (N robots in one batch of
the engine) let a policy set the command of :class:`diffdrive.sim.engine.Batch`; the rest of
the loop (plant, sensors, filters, metrics) is the scenario's. Needs the ``gym`` extra.
"""

from __future__ import annotations

try:
    import gymnasium
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    raise ImportError("diffdrive.envs needs gymnasium: pip install 'diffdrive[gym]'") from exc

from diffdrive.envs.policies import BioinspiredPolicy
from diffdrive.envs.tracking import (
    ACTIONS,
    OBS_DIM,
    OBS_FIELDS,
    DiffDriveTrackingEnv,
    DiffDriveVectorEnv,
    RewardFn,
    TrackingReward,
    episode_seed,
)

ENV_ID = "DiffDriveTracking-v0"

if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="diffdrive.envs.tracking:DiffDriveTrackingEnv",
                       vector_entry_point="diffdrive.envs.tracking:DiffDriveVectorEnv")

__all__ = ["ACTIONS", "ENV_ID", "OBS_DIM", "OBS_FIELDS", "BioinspiredPolicy",
           "DiffDriveTrackingEnv", "DiffDriveVectorEnv", "RewardFn", "TrackingReward",
           "episode_seed"]
