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

import importlib
import importlib.metadata
import os
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Protocol, runtime_checkable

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

    The sensors read the state the plant returns. A plant may also define
    ``ranges(beams (B,), max_range) -> (N, B)``, the true distances along the beams (mount
    angles from the heading) from its current poses: the range finders then take them (noise
    and faults added as always) instead of casting on the scenario's arena.
    """

    kinematic: bool

    def reset(self, pose: Array, V: Array) -> None: ...

    def step(self, k: int, cmd: Array, faults: Array, eps: Array) -> PlantStep: ...


# ----------------------------------------------------------------------------------------------
# Declaring and resolving components

SLOTS = ("kinematic", "dynamic", "pose_estimator", "velocity_estimator", "reference", "plant")
# Entry-point group under which packages register components by name.
ENTRY_POINT_GROUP = "diffdrive.components"
_SIGNATURES = {"kinematic": KINEMATIC_SIGNATURE, "dynamic": TORQUE_SIGNATURE}


class ComponentError(ValueError):
    """A component reference that cannot be used, or a component that failed; the message is
    one line."""


class UntrustedCode(ComponentError):
    """A component whose code the user has not allowed to run (:func:`check_allowed`)."""


#: what a user's code may raise that ends in one line: any Exception, and SystemExit (a law's
#: ``sys.exit(0)`` must not end the run with status 0 and nothing written)
USER_ERRORS = (Exception, SystemExit)


def error_line(exc: BaseException) -> str:
    """``Type: first line of the message``."""
    lines = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {lines[0]}" if lines else type(exc).__name__


@dataclass(frozen=True)
class Component:
    """A user's component, as the loop sees it.

    Attributes:
        slot: one of :data:`SLOTS`.
        target: the law (a function), or for the other slots a factory called with a
            :class:`Context` that returns the object.
        params: the parameter names in the order a compiled law receives them, with defaults.
        state_size: floats of per-member state a law keeps (the loop carries them).
        initial_state: (n, params) → (n, state_size) initial state; zeros when None.
        name: how the scenario named it.
    """

    slot: str
    target: Any
    params: dict[str, float] = field(default_factory=dict)
    state_size: int = 0
    initial_state: Callable[[int, Array], Array] | None = None
    name: str = ""

    @property
    def compiled(self) -> bool:
        """A numba function (or C callback) for a law slot: it runs on the compiled loop."""
        return self.slot in _SIGNATURES and _is_numba(self.target)

    def pointer(self) -> Any:
        """The law as a function pointer of its slot's signature (compiled laws only)."""
        return _pointer(self.target, self.slot)

    def parameter_vector(self, given: dict[str, float], where: str) -> Array:
        """The parameters in declared order: the defaults updated by ``given``."""
        unknown = sorted(set(given) - set(self.params))
        if unknown and self.params:
            raise ComponentError(f"{where}: unknown parameter {unknown[0]!r} of {self.name!r}; "
                                 f"it takes {sorted(self.params)}")
        values = dict(self.params)
        values.update(given)
        return np.array([float(v) for v in values.values()], dtype=np.float64)

    def call(self, k: int, t: float, rows: int, *args: Any) -> Array:
        """A Python law's command at step ``k`` (time ``t``) for ``rows`` members: the law
        called with ``args``, its output checked for the slot's shape (rows, 4) or (rows, 2).
        Raises :class:`ComponentError` (one line naming the law, the step and the error) for
        an error of the law's own (``SystemExit`` included) or a wrong shape."""
        want = (rows, 4 if self.slot == "kinematic" else 2)
        where = f"the {self.slot} law {self.name!r}, called at step {k} (t = {t:g} s),"
        try:
            out = np.asarray(self.target(*args), dtype=np.float64)
        except USER_ERRORS as exc:
            raise ComponentError(f"{where} failed ({error_line(exc)}); the {self.slot} protocol is "
                                 "in docs/api.md") from None
        if out.shape != want:
            raise ComponentError(f"{where} returned shape {out.shape}, expected {want}")
        return out

    def states(self, n: int, params: Array) -> Array:
        """(n, max(state_size, 1)) initial states (a placeholder column when stateless)."""
        if self.initial_state is None:
            return np.zeros((n, max(self.state_size, 1)))
        out = np.asarray(self.initial_state(n, params), dtype=np.float64)
        return np.ascontiguousarray(out.reshape(n, -1))


@dataclass(frozen=True)
class Context:
    """What a component factory is given: the validated scenario, the batch size, the
    component's own parameters (``params``) and the robot's (m, I, l, r, τ_max)."""

    scenario: Any
    n: int
    params: dict[str, float]
    robot: Array
    dt: float
    seeds: list[int]


def _declare(slot: str) -> Callable[..., Callable[[Any], Component]]:
    def declare(params: dict[str, float] | None = None, state_size: int = 0,
                initial_state: Callable[[int, Array], Array] | None = None,
                name: str = "") -> Callable[[Any], Component]:
        def wrap(target: Any) -> Component:
            return Component(slot, target, dict(params or {}), int(state_size), initial_state,
                             name or getattr(target, "__name__", slot))
        return wrap
    declare.__doc__ = f"Declare a {slot} component: its parameters with defaults and state."
    return declare


kinematic_law = _declare("kinematic")
torque_law = _declare("dynamic")
pose_estimator = _declare("pose_estimator")
velocity_estimator = _declare("velocity_estimator")
reference = _declare("reference")
plant = _declare("plant")


def _is_numba(f: Any) -> bool:
    from numba.core.ccallback import CFunc
    from numba.core.registry import CPUDispatcher

    return isinstance(f, CPUDispatcher | CFunc)


_POINTERS: dict[tuple[int, str], Any] = {}


def _pointer(f: Any, slot: str) -> Any:
    """A numba function as a C callback of the slot's signature (compiled once per process,
    and cached on disk), which the compiled loop calls through a pointer."""
    import numba
    from numba.core.ccallback import CFunc

    if isinstance(f, CFunc):
        return f
    key = (id(f), slot)
    if key not in _POINTERS:
        try:
            cf = numba.cfunc(_SIGNATURES[slot], cache=True)(f.py_func)
        except RuntimeError as exc:
            if "cannot cache" not in str(exc):
                raise
            # a law defined where numba keeps no cache (exec'd code, ``python -c``, stdin):
            # compiled in each process instead of refused
            cf = numba.cfunc(_SIGNATURES[slot])(f.py_func)
        _POINTERS[key] = (f, cf)
    return _POINTERS[key][1]


# ----------------------------------------------------------------------------------------------
# Trust: which code a scenario may run

#: the environment variable that allows modules outside diffdrive (comma-separated), as
#: ``--allow-code MODULE`` does; never read from a scenario file
ALLOW_ENV = "DIFFDRIVE_ALLOW_CODE"
#: a component in a file of the scenario's own folder: ``"./laws.py:my_law"``
FILE_SUFFIX = ".py"


def allowed_code() -> list[str]:
    """The modules (and files) allowed to run as components: :data:`ALLOW_ENV`'s entries."""
    return [a.strip() for a in os.environ.get(ALLOW_ENV, "").split(",") if a.strip()]


@contextmanager
def allowing(modules: Sequence[str]) -> Iterator[None]:
    """Allow ``modules`` (module names, or paths of component files) inside the block, on top
    of :data:`ALLOW_ENV`. They are added to the environment variable itself, so that worker
    processes started inside the block (``--workers``) allow them too; it is restored after.
    This is the trusted caller's decision (the command line's ``--allow-code``), never a
    scenario's."""
    old = os.environ.get(ALLOW_ENV)
    given = [str(Path(m).resolve()) if m.endswith(FILE_SUFFIX) else m
             for m in (m.strip() for m in modules) if m]
    if given:
        os.environ[ALLOW_ENV] = ",".join([*allowed_code(), *given])
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(ALLOW_ENV, None)
        else:
            os.environ[ALLOW_ENV] = old


def _is_allowed(module: str, path: Path | None) -> bool:
    """diffdrive's own modules always; another module when it or a package holding it is
    allowed; a file when its path or its module name (the file's stem) is allowed."""
    if path is None and (module == "diffdrive" or module.startswith("diffdrive.")):
        return True
    for a in allowed_code():
        if a.endswith(FILE_SUFFIX):
            if path is not None and Path(a).resolve() == path:
                return True
        elif module == a or module.startswith(a + "."):
            return True
    return False


def check_allowed(module: str, name: str, path: Path | None = None) -> None:
    """Raise :class:`ComponentError` unless the user allowed ``module`` (``path``: the file of
    a scenario-folder component) to run; the message says how to allow it."""
    if _is_allowed(module, path):
        return
    flag = module if path is None else path.stem
    what = f"module {module!r}" if path is None else f"file {str(path)!r}"
    raise UntrustedCode(f"a module you allow: {what} is outside diffdrive, and a scenario runs "
                        f"such code only when you allow it: pass --allow-code {flag} or set "
                        f"{ALLOW_ENV}={flag} (docs/api.md, Trust)")


def _import_file(path: Path) -> Any:
    """A component file of a scenario's folder, imported once per process under a name of its
    own (``diffdrive_scenario_<stem>_<hash of the path>``)."""
    import hashlib
    import importlib.util
    import sys

    key = f"diffdrive_scenario_{path.stem}_{hashlib.sha1(str(path).encode()).hexdigest()[:8]}"
    if key in sys.modules:
        return sys.modules[key]
    spec = importlib.util.spec_from_file_location(key, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"{path} is not a Python file")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[key] = mod
    try:
        spec.loader.exec_module(mod)
    except BaseException:
        del sys.modules[key]
        raise
    return mod


def resolve(name: str, slot: str) -> Component:
    """The component a scenario names: ``"package.module:attribute"``, a file
    ``"/path/laws.py:attribute"`` (the loader makes a scenario's ``"./laws.py:…"`` absolute,
    from the scenario file's folder) or an entry point of :data:`ENTRY_POINT_GROUP`. Code
    outside diffdrive runs only when allowed (:func:`check_allowed`). Raises
    :class:`ComponentError` (one line)."""
    if ":" in name:
        module, _, attr = name.rpartition(":") if name.count(":") > 1 else name.partition(":")
        path = Path(module) if module.endswith(FILE_SUFFIX) else None
        if path is not None and not path.is_absolute():
            raise ComponentError(f"{name!r}: a component file must be given from the "
                                 "scenario's folder as './file.py:attribute'")
        check_allowed(path.stem if path is not None else module, name, path)
        try:
            mod = (_import_file(path) if path is not None
                   else importlib.import_module(module))
        except USER_ERRORS as exc:  # ImportError, or the module's own error
            raise ComponentError(f"cannot import module {module!r} ({error_line(exc)})"
                                 ) from None
        obj: Any = mod
        for part in attr.split("."):
            if not hasattr(obj, part):
                raise ComponentError(f"module {module!r} has no attribute {attr!r}")
            obj = getattr(obj, part)
    else:
        eps = [ep for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)
               if ep.name == name]
        if not eps:
            raise ComponentError(f"{name!r} is neither a built-in, nor 'module:attribute', nor "
                                 f"a registered {ENTRY_POINT_GROUP!r} entry point")
        check_allowed(eps[0].module, name)
        try:
            obj = eps[0].load()
        except USER_ERRORS as exc:
            raise ComponentError(f"entry point {name!r} does not load ({exc})") from None
    comp = obj if isinstance(obj, Component) else Component(slot, obj, name=name)
    if comp.slot != slot:
        raise ComponentError(f"{name!r} is a {comp.slot} component, not a {slot} one")
    if not callable(comp.target):
        raise ComponentError(f"{name!r} is not callable")
    return Component(comp.slot, comp.target, comp.params, comp.state_size, comp.initial_state,
                     name)


def check_law(comp: Component, params: Array, robot: Array) -> None:
    """A dry call of a law with N = 1 (zeros in, finite shapes out). Raises
    :class:`ComponentError` naming what was expected."""
    S = max(comp.state_size, 1)
    state = comp.states(1, params)
    if state.shape != (1, S) and comp.state_size:
        raise ComponentError(f"initial_state gave shape {state.shape}, expected (1, {S})")
    if comp.compiled:
        try:
            f = comp.pointer()
        except Exception as exc:
            first = str(exc).strip().splitlines()
            raise ComponentError(f"does not compile for the documented {comp.slot} signature "
                                 f"({first[-1] if first else type(exc).__name__})") from None
        try:
            if comp.slot == "kinematic":
                out = f(0.0, 0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0, state[0], params, 0.01)
            else:
                out = f(0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0, state[0], params, robot, 0.01)
        except USER_ERRORS as exc:
            raise ComponentError(f"a dry call failed ({error_line(exc)})") from None
        return
    try:
        if comp.slot == "kinematic":
            out = comp.target(0.0, np.zeros((1, 3)), np.array([[0.1, 0.0, 0.0, 0.0]]),
                              np.zeros((1, 2)), state, params, 0.01)
            want = (1, 4)
        else:
            out = comp.target(0.0, np.array([[0.1, 0.0, 0.0, 0.0]]), np.zeros((1, 2)), state,
                              params, robot, 0.01)
            want = (1, 2)
    except USER_ERRORS as exc:
        raise ComponentError(f"a dry call with N = 1 failed ({error_line(exc)}); the "
                             f"{comp.slot} protocol is in docs/api.md") from None
    shape = np.shape(out)
    if shape != want:
        raise ComponentError(f"a dry call with N = 1 returned shape {shape}, expected {want}")
