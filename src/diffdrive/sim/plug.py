"""Users' components resolved for one run, and which loop runs them.

The compiled loop runs the built-in components and users' compiled laws (function pointers);
anything else (a Python law, estimator, plant) runs on the step-by-step loop of
:mod:`diffdrive.sim.engine`, which calls the same stage kernels. ``Plug.engine`` names the loop
and ``Plug.reason`` says why it is not the compiled one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from diffdrive.components import (
    USER_ERRORS,
    Component,
    ComponentError,
    Context,
    MeasurementModel,
    error_line,
    resolve,
)
from diffdrive.control.kernels import NO_KINEMATIC_LAW, NO_TORQUE_LAW
from diffdrive.models import RobotParams
from diffdrive.scenario.schema import DYNAMIC_LAWS, KINEMATIC_LAWS, Scenario
from diffdrive.sensors.models import sensor_models
from diffdrive.sim.build import robot_vector
from diffdrive.sim.loop import Constants, LoopParams

Array = NDArray[np.float64]
@dataclass
class Plug:
    """The components of one run.

    Attributes:
        kin, tq: the user's kinematic / torque law (None: built-in).
        kp, tp: their parameter vectors; ks, ts: (N, S) their states.
        pose_est, vel_est, plant: the user's objects (None: built-in).
        engine: "compiled" or "python"; reason: why not compiled ("" if compiled).
    """

    kin: Component | None = None
    tq: Component | None = None
    kp: Array = field(default_factory=lambda: np.zeros(1))
    tp: Array = field(default_factory=lambda: np.zeros(1))
    ks: Array = field(default_factory=lambda: np.zeros((1, 1)))
    ts: Array = field(default_factory=lambda: np.zeros((1, 1)))
    pose_est: Any = None
    vel_est: Any = None
    plant: Any = None
    reference: Any = None  # a reference given as an object: t → the seven signals
    reasons: list[str] = field(default_factory=list)
    #: slot → how the user's object there is named (a failure's line names it)
    names: dict[str, str] = field(default_factory=dict)

    @property
    def engine(self) -> str:
        return "python" if self.reasons else "compiled"

    @property
    def reason(self) -> str:
        return "; ".join(self.reasons)

    @property
    def kin_python(self) -> bool:
        return self.kin is not None and not self.kin.compiled

    @property
    def tq_python(self) -> bool:
        return self.tq is not None and not self.tq.compiled

    def pointers(self) -> tuple[Any, Any]:
        """The function pointers the compiled stages call (placeholders for built-ins and
        Python laws)."""
        kin = self.kin.pointer() if self.kin is not None and self.kin.compiled \
            else NO_KINEMATIC_LAW
        tq = self.tq.pointer() if self.tq is not None and self.tq.compiled else NO_TORQUE_LAW
        return kin, tq


def build_plug(s: Scenario, p: RobotParams, seeds: list[int],
               given: dict[str, Any] | None = None) -> Plug:
    """Resolve the scenario's component references (and ``given`` objects, slot → object,
    from the Python API) into a :class:`Plug` for N = len(seeds) members."""
    n = len(seeds)
    given = dict(given or {})
    out = Plug()
    robot = robot_vector(p)
    c = s.controller

    def law(slot: str, name: str, params: dict[str, float]) -> tuple[Component | None, Array,
                                                                     Array]:
        obj = given.pop(slot, None)
        if obj is None and name in KINEMATIC_LAWS + DYNAMIC_LAWS:
            return None, np.zeros(1), np.zeros((n, 1))
        comp = obj if isinstance(obj, Component) else (
            Component(slot, obj, name=getattr(obj, "__name__", slot)) if obj is not None
            else resolve(name, slot))
        key = "params" if slot == "kinematic" else "dynamic_params"
        vec = comp.parameter_vector(params, f"controller.{key}")
        if vec.size == 0:
            vec = np.zeros(1)
        if not comp.compiled:
            out.reasons.append(f"the {slot} law {comp.name!r} is plain Python")
        return comp, vec, comp.states(n, vec)

    out.kin, out.kp, out.ks = law("kinematic", c.kinematic, dict(c.params))
    out.tq, out.tp, out.ts = law("dynamic", c.dynamic, dict(c.dynamic_params))

    def obj(slot: str, name: str, builtins: tuple[str, ...], params: dict[str, float]) -> Any:
        thing = given.pop(slot, None)
        if thing is None:
            if name in builtins:
                return None
            thing = resolve(name, slot)
        factory = thing.target if isinstance(thing, Component) else thing
        label = thing.name if isinstance(thing, Component) else getattr(thing, "__name__",
                                                                         slot)
        try:
            made = factory(Context(s, n, dict(params), robot, float(s.dt), list(seeds)))
        except USER_ERRORS as exc:  # a factory's own error, as a law's dry call's
            raise ComponentError(f"the {slot.replace('_', ' ')} {label!r}: its factory failed "
                                 f"({error_line(exc)})") from None
        out.reasons.append(f"the {slot.replace('_', ' ')} {label!r} is a Python component")
        out.names[slot] = label
        return made

    e = s.estimation
    if e.enabled:
        # "pf", the particle filter, is a compiled stage of the loop like the UKF and EKF
        out.pose_est = obj("pose_estimator", e.pose_filter, ("ukf", "ekf", "pf"),
                           dict(e.params))
        out.vel_est = obj("velocity_estimator", e.velocity_filter, ("kf",), dict(e.params))
    if s.robot.plant == "mujoco" and "plant" not in given:
        from diffdrive.plants.mujoco import from_context

        given["plant"] = Component("plant", from_context, name="mujoco")
    if s.robot.faults.kidnap and "plant" in given and not (
            isinstance(given["plant"], Component) and given["plant"].name == "mujoco"):
        raise ComponentError("robot.faults.kidnap with a user's plant: it keeps its own state, "
                             "which the loop cannot move; expected the model or the MuJoCo "
                             "plant")
    out.plant = obj("plant", s.robot.plant, ("model",), dict(s.robot.plant_params))
    if "reference" in given:  # sampled ahead of the steps: the compiled loop keeps it
        thing = given.pop("reference")
        factory = thing.target if isinstance(thing, Component) else thing
        params = dict(getattr(s.reference, "params", {}) or {})
        label = thing.name if isinstance(thing, Component) else getattr(thing, "__name__",
                                                                         "reference")
        try:
            out.reference = factory(Context(s, n, params, robot, float(s.dt), list(seeds)))
        except USER_ERRORS as exc:
            raise ComponentError(f"the reference {label!r}: its factory failed "
                                 f"({error_line(exc)})") from None
        out.names["reference"] = label
    if given:
        raise ValueError(f"unknown component slot(s) {sorted(given)}")
    return out


def measurement_models(lp: LoopParams, cs: Constants) -> list[MeasurementModel]:
    """What a user's estimator is told of each sensor (SENSOR_KINDS order): the loop's own
    measurement models (diffdrive.sensors.models)."""
    out = []
    for kind, m in sensor_models(lp, cs).items():
        out.append(MeasurementModel(kind, m.dim, m.h, m.sigma, m.angular, m.max_range))
    return out
