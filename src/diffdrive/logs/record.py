"""`diffdrive record`: one member of a scenario, step by step through
:meth:`Batch.python_step`, logged. The readings are the loop's own (``Batch.Zm`` where
``Batch.code`` is READING): no second sensor model."""

from __future__ import annotations

import numpy as np

from diffdrive.logs.bag import ros_representable
from diffdrive.logs.format import VERSION, VERSION_TIMED, Log
from diffdrive.scenario.schema import Scenario
from diffdrive.sensors.kernels import LANDMARK_SLOTS, LANDMARKS, SENSOR_KINDS
from diffdrive.sim import loop
from diffdrive.sim.engine import Batch


def record_log(scenario: Scenario, seed: int | None = None, ros: bool = True,
               ended: list[str] | None = None) -> Log:
    """Run ``scenario`` (one member, its seed or ``seed``) and log its inputs, every sensor's
    readings and the truth. Estimation must be enabled (the sensors are only read then).

    With ``ros`` (the default, and what ``diffdrive record`` writes in every format) the
    values are those a ROS 2 bag carries (:func:`~diffdrive.logs.bag.ros_representable`):
    ranges through float32 (≤ 6e-8 relative), angles through the bag's quaternion (wrapped
    to [−π, π], ≤ 1 ulp), far below any sensor's σ, so the CSV, Parquet and bag of one run
    are the same log and give identical estimates. ``ros=False``: the loop's float64 values
    as they are (truth θ unwrapped). A run that stops early ("diverged", "left_arena") gives
    the log of its steps so far; ``ended``, if given, gets the run's status appended.
    """
    s = scenario
    if not s.estimation.enabled:
        raise ValueError(f"{s.name}: estimation.enabled = false: the loop reads no sensors; "
                         "expected a scenario with estimation on")
    b = Batch(s, [s.seed if seed is None else int(seed)])
    T, kin = b.T, b.lp.plant.kinematic
    odometry = b.lp.est.odometry  # velocity inputs: the log's inputs are the odometry's (v, ω)
    t = np.arange(T + 1, dtype=np.float64) * float(s.dt)
    inputs = np.full((T + 1, 2), np.nan)
    # a step's landmark readings go into the log's slots (id, range, bearing) as the loop
    # packed them after their count
    dims = {kind: (3 * LANDMARK_SLOTS if j == LANDMARKS else b.lp.sensors[j].dim)
            for j, kind in enumerate(SENSOR_KINDS)}
    on = {kind: b.lp.sensors[j].enabled and dims[kind] > 0 and not (kin and j <= 2)
          for j, kind in enumerate(SENSOR_KINDS)}
    readings = {kind: np.full((T + 1, dims[kind]), np.nan) for kind in SENSOR_KINDS if on[kind]}
    truth = np.full((T + 1, 5), np.nan)
    truth[0, :3], truth[0, 3:] = b.st.pose[0], b.st.V[0]
    last = T
    k0 = 0
    while k0 <= T:
        size = b.load_chunk(k0)
        for kk in range(size):
            k = k0 + kk
            b.python_step(kk)
            if k == T:
                break
            # PS[:, 7:9] the limited command wheel rates (u_L, u_R); CMD[:, 4:6] (τ_R, τ_L)
            inputs[k] = b.st.Vh[0] if odometry else (b.PS[0, 7:9] if kin else b.CMD[0, 4:6])
            if not b.st.alive[0]:
                last = k
                break
            truth[k + 1, :3], truth[k + 1, 3:] = b.st.pose[0], b.st.V[0]
            for j, kind in enumerate(SENSOR_KINDS):
                if on[kind] and b.code[0, j] == loop.READING:
                    if j == LANDMARKS:
                        n_read = int(b.Zm[0, j, 0])
                        readings[kind][k + 1, :3 * n_read] = b.Zm[0, j, 1:1 + 3 * n_read]
                    else:
                        readings[kind][k + 1] = b.Zm[0, j, :dims[kind]]
        b.close_chunk()
        if last < T:
            break
        k0 += size
    n = last + 1
    if ended is not None:
        ended.append(loop.STATUSES[int(b.st.status[0])])
    log = Log("kinematic" if kin else "dynamic", float(s.dt), t[:n], inputs[:n],
              {k: z[:n] for k, z in readings.items()}, truth[:n], f"record:{s.name}",
              VERSION_TIMED if odometry else VERSION, "velocity" if odometry else "commands")
    return ros_representable(log) if ros else log
