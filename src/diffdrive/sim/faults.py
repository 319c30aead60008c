"""Sensor and plant faults: dropouts, bursts, outliers, slip episodes, stuck wheels.

Fault draws come from a second random stream per member, derived from the member's seed, so a
scenario with faults sees the same sensor noise and disturbances as without them: switching a
fault or a defence on or off compares like with like.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.special import ndtr

from diffdrive.scenario.schema import PlantFaults, SensorFaults
from diffdrive.sim.noise import NoiseStream

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

# normals a sensor of dimension d uses per step: dropout, burst start, burst end, outlier,
# d for the spike, 3 for the Student-t denominator
def fault_dim(d: int) -> int:
    return 4 + d + 3


def fault_seeds(seeds: Sequence[int]) -> list[int]:
    """A second, independent seed per member for its fault stream."""
    return [int(np.random.SeedSequence([int(s), 0xFA]).generate_state(1, np.uint64)[0]
                >> np.uint64(1)) for s in seeds]


def any_sensor_faults(*faults: SensorFaults) -> bool:
    return any(f.dropout_prob > 0 or f.burst_prob > 0 or f.outlier_prob > 0 for f in faults)


class SensorFaultModel:
    """Dropouts (independent and in bursts) and outliers of one sensor, for N members.

    ``position_only`` restricts a fixed-size spike to the first two components (the pose
    sensor's x, y), so that "an outlier of 1 m" means a 1 m jump of the reported position.
    """

    def __init__(self, cfg: SensorFaults, dim: int, n: int, position_only: bool = False) -> None:
        self.cfg, self.dim, self.n = cfg, dim, n
        self.position_only = position_only
        self.in_burst = np.zeros(n, dtype=bool)
        self.dropouts = np.zeros(n, dtype=np.int64)
        self.outliers = np.zeros(n, dtype=np.int64)
        self.active = any_sensor_faults(cfg)

    def apply(self, z: Array, f: Array, alive: BoolArray) -> tuple[Array, BoolArray]:
        """Corrupt the due measurement z (N, dim) with this step's fault normals f (N, fault_dim).

        Returns the reported measurement and which members received one.
        """
        c = self.cfg
        if not self.active:
            return z, np.ones(self.n, dtype=bool)
        u = ndtr(f[:, :4])  # uniforms from normals
        # Gilbert-Elliott bursts: enter with burst_prob, leave with 1/burst_mean_steps
        leave = u[:, 2] < 1.0 / c.burst_mean_steps
        self.in_burst = np.where(self.in_burst, ~leave, u[:, 1] < c.burst_prob)
        lost = (u[:, 0] < c.dropout_prob) | self.in_burst
        spike_n = f[:, 4:4 + self.dim]
        if c.outlier_kind == "fixed":
            d = spike_n.copy()
            if self.position_only:
                d[:, 2:] = 0.0
            norm = np.linalg.norm(d, axis=1, keepdims=True)
            spike = c.outlier_size * d / np.where(norm > 0, norm, 1.0)
        else:
            chi = np.sum(f[:, 4 + self.dim:4 + self.dim + 3] ** 2, axis=1, keepdims=True)
            spike = c.outlier_size * spike_n / np.sqrt(np.maximum(chi, 1e-300) / 3.0)
        out = (u[:, 3] < c.outlier_prob) & ~lost
        z = np.where(out[:, None], z + spike, z)
        self.dropouts += lost & alive
        self.outliers += out & alive
        return z, ~lost


class FaultStream:
    """The per-member fault normals for every faulty sensor, one row a step."""

    def __init__(self, seeds: Sequence[int], dims: Sequence[int], steps: int) -> None:
        self.offsets = np.concatenate([[0], np.cumsum([fault_dim(d) for d in dims])])
        self.stream = NoiseStream(fault_seeds(seeds), int(self.offsets[-1]), steps)

    def step(self) -> list[Array]:
        row = self.stream.step()
        return [row[:, a:b] for a, b in zip(self.offsets[:-1], self.offsets[1:], strict=True)]


def slip_factor(faults: PlantFaults, t: float) -> tuple[float, float] | None:
    """(left, right) ground-speed factors from the slip episodes active at t, or None."""
    if not faults.slip:
        return None
    left = right = 1.0
    for e in faults.slip:
        if e.t_start <= t < e.t_end:
            if e.wheel in ("left", "both"):
                left *= 1.0 - e.fraction
            if e.wheel in ("right", "both"):
                right *= 1.0 - e.fraction
    return left, right


def stuck_wheels(faults: PlantFaults, t: float) -> tuple[bool, bool]:
    """(left stuck, right stuck) at t."""
    left = any(e.wheel == "left" and e.t_start <= t < e.t_end for e in faults.stuck)
    right = any(e.wheel == "right" and e.t_start <= t < e.t_end for e in faults.stuck)
    return left, right
