"""Users' own components in the one closed loop: the protocols.

A scenario names a component by ``"package.module:attribute"`` or by a name registered under
the ``diffdrive.components`` entry-point group. The loop carries each component's state and
hands it its parameters from the scenario. Two kinds of component exist:

* **compiled**: a numba function with the documented scalar signature of its slot (one member
  per call, see :data:`KINEMATIC_SIGNATURE`). The compiled loop calls it through a function
  pointer, so the run stays on the compiled path and keeps its speed.
* **Python**: a callable or object working on (N, …) arrays. The loop then runs step by step
  from Python (``Result.engine == "python"``), calling the same layer kernels for every stage
  the user did not replace, and ``Result.engine_reason`` says why.

The slots and their Python-side protocols:

=================  ==================================================================
slot               Python protocol
=================  ==================================================================
kinematic law      :class:`KinematicLaw`: errors, reference, velocity, state → command
dynamic law        :class:`TorqueLaw`: command, velocity, state → torques (τ_R, τ_L)
pose estimator     :class:`PoseEstimator`: predict from the velocity, update per sensor
velocity estimator :class:`VelocityEstimator`: predict from the torques, update per sensor
reference          :class:`Reference`: t → (x_d, y_d, θ_d, v_d, ω_d, v̇_d, ω̇_d)
plant              :class:`Plant`: command, faults, normals → the next true state
=================  ==================================================================

Shapes are per batch of N members. docs/api.md has a worked example of each.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np
from numba import types
from numpy.typing import NDArray

Array = NDArray[np.float64]

# The compiled kinematic law, per member:
#   (t, e_D, e_L, e_θ, v_d, ω_d, v̇_d, ω̇_d, v, ω, state, params, dt) → (v_r, ω_r, v̇_r, ω̇_r)
# state: float64[::1], the member's own state, updated in place (it is the state of the next
# step); params: float64[::1], the law's parameters in its declared order.
KINEMATIC_SIGNATURE = types.UniTuple(types.float64, 4)(
    types.float64, types.float64, types.float64, types.float64, types.float64, types.float64,
    types.float64, types.float64, types.float64, types.float64, types.float64[::1],
    types.float64[::1], types.float64)
# The compiled dynamic law, per member:
#   (t, v_r, ω_r, v̇_r, ω̇_r, v, ω, state, params, robot, dt) → (τ_R, τ_L)
# robot: float64[::1] = (m, I, l, r, τ_max).
TORQUE_SIGNATURE = types.UniTuple(types.float64, 2)(
    types.float64, types.float64, types.float64, types.float64, types.float64, types.float64,
    types.float64, types.float64[::1], types.float64[::1], types.float64[::1], types.float64)


@runtime_checkable
class KinematicLaw(Protocol):
    """A tracking law on (N, …) arrays.

    Args (of ``__call__``):
        t: time of the step, s.
        e: (N, 3) the errors (e_D, e_L, e_θ) in the robot's frame, from the feedback pose.
        ref: (N, 4) the reference's (v_d, ω_d, v̇_d, ω̇_d).
        V: (N, 2) the feedback velocity (v, ω).
        state: (N, S) the law's own state; the law updates it in place.
        params: the law's parameters (a float array in its declared order).
        dt: the step, s.
    Returns:
        (N, 4) the command (v_r, ω_r, v̇_r, ω̇_r).
    """

    def __call__(self, t: float, e: Array, ref: Array, V: Array, state: Array, params: Array,
                 dt: float) -> Array: ...


@runtime_checkable
class TorqueLaw(Protocol):
    """A dynamic law on (N, …) arrays: (t, cmd (N, 4), V (N, 2), state (N, S), params, robot
    (5,) = (m, I, l, r, τ_max), dt) → (N, 2) torques (τ_R, τ_L)."""

    def __call__(self, t: float, cmd: Array, V: Array, state: Array, params: Array,
                 robot: Array, dt: float) -> Array: ...


class MeasurementModel(NamedTuple):
    """What an estimator needs to know of one sensor.

    Attributes:
        kind: "encoders", "wheel_rates", "gyro", "pose", "heading" or "ranges".
        dim: the reading's length m.
        h: the noise-free reading of states: (..., 3) poses or (..., 2) velocities →
            (..., m), through the same sensor kernels the loop uses.
        sigma: the filter's assumed σ per component of readings (..., m) → (..., m) (the range
            finders' σ depends on the range).
        angular: (m,) which components are angles (wrap their residuals).
        max_range: a range reading at or beyond it is saturated and carries no information.
    """

    kind: str
    dim: int
    h: Callable[[Array], Array]
    sigma: Callable[[Array], Array]
    angular: NDArray[np.bool_]
    max_range: float


@runtime_checkable
class PoseEstimator(Protocol):
    """A batched pose filter. The loop calls ``reset`` once, then per step ``predict`` and
    ``update`` once per sensor sampled at that step, and reads ``x`` and ``P`` for the
    controller and the metrics.

    Attributes:
        x: (N, 3) the estimate (x, y, θ).
        P: (N, 3, 3) its covariance.
    """

    x: Array
    P: Array

    def reset(self, x0: Array, P0: Array) -> None:
        """x0: (N, 3), P0: (N, 3, 3)."""

    def predict(self, k: int, u: Array, Q_u: Array, dt: float) -> None:
        """u: (N, 2) the input: the estimated (v, ω) (dynamic mode) or the commanded wheel
        rates (φ̇_L, φ̇_R) (kinematic mode); Q_u: (N, 2, 2) or (N, 4, 4) its noise."""

    def update(self, k: int, z: Array, ok: NDArray[np.bool_],
               model: MeasurementModel) -> NDArray[np.int64]:
        """z: (N, m) readings, ok: (N,) which members have one this step. Returns (N,) codes:
        0 used, 1 used after a covariance repair, 2 nothing to use, 3 rejected by a gate."""


@runtime_checkable
class VelocityEstimator(Protocol):
    """A batched velocity filter on V = (v, ω), as :class:`PoseEstimator` with
    ``predict(k, tau (N, 2), dt)``."""

    x: Array
    P: Array

    def reset(self, x0: Array, P0: Array) -> None: ...

    def predict(self, k: int, tau: Array, dt: float) -> None: ...

    def update(self, k: int, z: Array, ok: NDArray[np.bool_],
               model: MeasurementModel) -> NDArray[np.int64]: ...


@runtime_checkable
class Reference(Protocol):
    """t: (T,) → seven (T,) arrays (x_d, y_d, θ_d, v_d, ω_d, v̇_d, ω̇_d)."""

    def __call__(self, t: Array) -> tuple[Array, ...]: ...


class PlantStep(NamedTuple):
    """The plant's state at the end of a step, for N members.

    Attributes:
        pose: (N, 3) true pose.
        V: (N, 2) the body velocity of the wheels' rotation (what encoders see).
        Vg: (N, 2) the ground velocity (what a gyro sees); differs from V under slip.
        u: (N, 2) commanded wheel rates after limits (kinematic mode; zeros otherwise).
    """

    pose: Array
    V: Array
    Vg: Array
    u: Array


@runtime_checkable
class Plant(Protocol):
    """A batched plant. The loop calls ``reset`` once, then ``step`` once per control step
    with the command held over it.

    ``step(k, cmd, faults, eps)``: cmd (N, 4) = (v_r, ω_r, τ_R, τ_L); faults (4,) = (left
    stuck, right stuck, left slip factor, right slip factor) over this step; eps (N, D) the
    step's standard normals (docs/step.md, random-row layout), so that a plant can reuse the
    model plant's disturbance columns on common random numbers.

    A plant may also define ``ranges(beams (B,), max_range) -> (N, B)``: the true distances
    along the beams from the current poses; the range finders then use it instead of the
    map's ray cast.
    """

    kinematic: bool

    def reset(self, pose: Array, V: Array) -> None: ...

    def step(self, k: int, cmd: Array, faults: Array, eps: Array) -> PlantStep: ...
