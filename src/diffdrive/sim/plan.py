"""One plan per run: a scenario, its seeds and optional per-member values turned into everything
a batch needs, once.

The plan holds the loop's parameters and constant arrays (:mod:`diffdrive.sim.build`), each
member's own numbers (``MP``, :func:`diffdrive.sim.loop.member_params`), the reference, the
arena, the noise layout and the start (true pose spread, initial estimate and covariance).
:class:`~diffdrive.sim.engine.Batch`, ``record``, the log replay and ``fit`` all start from a
plan; nothing else builds those pieces.

**Parameters per member.** ``values`` maps scenario keys (as ``--set`` writes them) to one value
per member. Member i then runs the scenario with those values, and gives the same bits as a
batch of that scenario alone: its row of ``MP`` holds exactly the numbers
:func:`~diffdrive.sim.build.loop_params` makes of it. A key may vary per member when it changes
only numbers: noise, sensors' σ's and fault probabilities, gates, gains, limits, the filters'
Q and R, the robot's constants, the start. Keys that change which stages run, a rate, a
dimension, the reference, the arena or the sigma-point weights cannot; the plan says so in one
line (:class:`PlanError`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import ValidationError

from diffdrive.control.kernels import USER
from diffdrive.models import RobotParams
from diffdrive.scenario.loader import set_key
from diffdrive.scenario.schema import Scenario
from diffdrive.sensors.kernels import MIN_STD
from diffdrive.sensors.walls import WallMap
from diffdrive.sim import loop
from diffdrive.sim.build import (
    any_faults,
    build_arena,
    fault_row_dim,
    loop_params,
    noise_dim,
    pf_params,
    replay_params,
    robot_params,
    robot_vector,
)

Array = NDArray[np.float64]


class PlanError(ValueError):
    """Per-member values the loop cannot run as one batch (one line, naming the keys)."""


@dataclass
class Plan:
    """Everything a batch of N members needs, built once.

    Attributes:
        scenario: the batch's scenario (member i's is ``member(i)``).
        seeds: (N,) the members' seeds.
        robot: the robot's constants (of the batch's scenario).
        lp, cs: the loop's parameters and constant arrays.
        MP: (N, MEMBER_WIDTH) the members' own numbers, or (1, MEMBER_WIDTH) when they share
            them.
        values: key → the (N,) values given per member.
        arena: the wall map, or None.
        pose: (N, 3) nominal initial poses; pose_std (N, 3) the true pose's spread about them.
        error_std: (N, 3) the initial estimate's error σ; P0 (N, 3, 3) its covariance;
            PV0 (N, 2, 2) the velocity KF's; V0 (N, 2) the initial velocity.
        noise_dim, fault_dim: normals per member and step of the plant and sensors, and of
            the faults (0 when no fault is on).
        robots: (N or 1, 5) the members' (m, I, l, r, τ_max), what the torque laws are given.
        detect: (N or 1, 3) the members' fault detector settings (estimation.detect: drift,
            threshold, clip; :meth:`detector`).
        adaptive: (N or 1, 4) the members' adaptive noise settings (estimation.adaptive:
            forgetting, floor, ceiling, prior_readings; :meth:`adaptive_noise`).
        rp, RP: the replay's own numbers (:class:`~diffdrive.sim.loop.ReplayParams`: the
            dt-free factors for a log's own intervals, the velocity inputs' noise), and the
            members' rows of them (N or 1, REPLAY_WIDTH).
        pf: the particle filter's settings (off unless ``estimation.pose_filter = "pf"``).
    """

    scenario: Scenario
    seeds: list[int]
    robot: RobotParams
    lp: loop.LoopParams
    cs: loop.Constants
    MP: Array
    values: dict[str, list[Any]]
    members: list[Scenario] | None
    arena: WallMap | None
    pose: Array
    pose_std: Array
    error_std: Array
    P0: Array
    PV0: Array
    V0: Array
    noise_dim: int
    fault_dim: int
    robots: Array
    rp: loop.ReplayParams
    RP: Array
    pf: loop.PFParams
    detect: Array
    adaptive: Array

    def state(self, pose: Array, xh: Array) -> loop.LoopState:
        """The loop's state at the start: true poses and estimates (N, 3), copied (the loop
        writes them in place), the plan's P0, the initial velocity with its P_V, every member
        alive."""
        n = self.n
        return loop.LoopState(
            pose=np.array(pose, dtype=np.float64), V=self.V0.copy(), Vg=self.V0.copy(),
            v_s=np.zeros(n), xh=np.array(xh, dtype=np.float64), P=self.P0.copy(),
            Vh=self.V0.copy(),
            PV=self.PV0.copy(), burst=np.zeros((n, loop.N_SENSORS), dtype=np.bool_),
            alive=np.ones(n, dtype=np.bool_), status=np.zeros(n, dtype=np.int64),
            reason=np.zeros(n, dtype=np.int64), end=np.full(n, -1, dtype=np.int64))

    def detector(self) -> loop.Detector:
        """The fault detector of the batch (estimation.detect; a placeholder when it is off),
        its state zeroed."""
        d = self.scenario.estimation.detect
        on = bool(self.scenario.estimation.enabled and d.enabled)
        return loop.new_detector(on, d.switch, self.detect, self.n)

    def adaptive_noise(self) -> loop.Adaptive:
        """The adaptive R of the batch (estimation.adaptive; a placeholder when it is off),
        every scale 1."""
        on = bool(self.scenario.estimation.enabled and self.scenario.estimation.adaptive.enabled)
        return loop.new_adaptive(on, self.adaptive, self.n)

    def particles(self, st: loop.LoopState) -> loop.PFState:
        """The particle filter's particles about the estimates of ``st`` (a placeholder of one
        particle unless the particle filter runs)."""
        return loop.new_pf_state(self.pf, self.seeds, self.scenario.estimation.particles,
                                 st.xh, st.P)

    @property
    def n(self) -> int:
        return len(self.seeds)

    def member(self, i: int) -> Scenario:
        """Member i's scenario."""
        return self.scenario if self.members is None else self.members[i]


def with_values(s: Scenario, values: Mapping[str, Any]) -> Scenario:
    """``s`` with the keys ``values`` set (dotted, as ``--set`` writes them), validated."""
    if not values:
        return s
    data = s.model_dump(mode="python")
    for key, v in values.items():
        set_key(data, key, v.tolist() if isinstance(v, np.ndarray) else v)
    try:
        return Scenario.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(p) for p in err["loc"])
        given = ", ".join(f"{k} = {v!r}" for k, v in values.items())
        raise PlanError(f"{s.name} with {given}: key '{where}': "
                        f"{err['msg'].removeprefix('Value error, ')}") from None


def start_of(s: Scenario, unfloored: bool = False) -> tuple[Array, Array, Array]:
    """(nominal pose (3,), the initial estimate's error σ (3,), P0 (3, 3)) of ``s``:
    P0 = diag(robot.initial_pose_std² + initial_error_std²), floored at
    ``estimation.initial_variance_floor`` (docs/step.md), or with ``unfloored`` at MIN_STD²
    only (a fitted initial σ: the floor would make the likelihood flat below it)."""
    e = s.estimation
    var0 = np.asarray(s.robot.initial_pose_std, float) ** 2 + np.asarray(
        e.initial_error_std, float) ** 2
    floor = MIN_STD ** 2 if unfloored else e.initial_variance_floor
    return (np.asarray(s.robot.initial_pose, float), np.asarray(e.initial_error_std, float),
            np.diag(np.maximum(var0, floor)))


def make_plan(scenario: Scenario, seeds: Sequence[int] | None = None,
              values: Mapping[str, Sequence[Any]] | None = None, *, envelope: bool = False,
              decimate: int = 1, stream: int = -1, replay: bool = False,
              user_law: bool = False, user_torque: bool = False,
              scenarios: Sequence[Scenario] | None = None,
              unfloored_start: bool = False) -> Plan:
    """The plan of a batch: ``scenario`` for members with ``seeds`` (default the scenario's
    seed), member i with ``values[key][i]`` for each key given, or with its own scenario
    ``scenarios[i]`` (variants of ``scenario`` that differ in numbers only, such as a sweep's
    grid points).

    ``envelope``, ``decimate``, ``stream``: what the loop records (see ``simulate``);
    ``replay``: the estimation stages on a log (the log-likelihood summed);
    ``user_law``, ``user_torque``: a user's compiled law takes the law's slot;
    ``unfloored_start``: P0 floored at MIN_STD² only (:func:`start_of`).
    """
    s = scenario
    seeds = [s.seed] if seeds is None else [int(x) for x in seeds]
    N = len(seeds)
    given = {k: list(v) for k, v in (values or {}).items()}
    for k, v in given.items():
        if len(v) != N:
            raise PlanError(f"{k}: {len(v)} values per member, expected {N} (one per seed)")

    def params(sc: Scenario) -> tuple[loop.LoopParams, loop.Constants]:
        lp, cs = loop_params(sc, robot_params(sc), envelope, max(1, int(decimate)), stream)
        control = lp.control
        if user_law:
            control = control._replace(law=USER)
        if user_torque:
            control = control._replace(user_torque=True)
        return lp._replace(control=control, replay=replay), cs

    if s.robot.inputs == "velocity" and s.estimation.pose_filter == "pf":
        raise PlanError(f"{s.name}: robot.inputs = \"velocity\" with estimation.pose_filter = "
                        "\"pf\": expected the ukf or the ekf")
    if s.sensors.landmarks.enabled and s.estimation.enabled and s.estimation.pose_filter not in (
            "ukf", "ekf", "pf"):
        raise PlanError(f"{s.name}: sensors.landmarks with estimation.pose_filter = "
                        f"{s.estimation.pose_filter!r}: a user's pose estimator is not handed "
                        "landmark readings; expected the ukf, the ekf or the pf")
    lp, cs = params(s)

    def own(sc: Scenario, lpi: loop.LoopParams) -> tuple[Array, ...]:
        """A member's numbers: its loop row, start (nominal pose, error σ, P0), true pose
        spread, P_V floor, initial velocity, robot constants, replay row, fault detector and
        adaptive noise settings."""
        pose, err, P0 = start_of(sc, unfloored_start)
        d = sc.estimation.detect
        a = sc.estimation.adaptive
        return (loop.member_row(lpi), pose, err, P0, np.asarray(sc.robot.initial_pose_std, float),
                np.asarray(sc.estimation.initial_variance_floor, float),
                np.asarray(sc.robot.initial_velocity, float),
                robot_vector(robot_params(sc)), loop.replay_row(replay_params(sc)),
                np.array([d.drift, d.threshold, d.clip], dtype=np.float64),
                np.array([a.forgetting, a.floor, a.ceiling, a.prior_readings],
                         dtype=np.float64))

    if scenarios is not None and len(scenarios) != N:
        raise PlanError(f"{len(scenarios)} member scenarios, expected {N} (one per seed)")
    members: list[Scenario] | None = None
    if (given or scenarios is not None) and N:
        cache: dict[Any, tuple[Scenario, tuple[Array, ...]]] = {}
        members, parts = [], []
        shared = loop.member_structure(lp)
        for i in range(N):
            mine = {k: v[i] for k, v in given.items()}
            tag: Any = (tuple(repr(v) for v in mine.values()) if scenarios is None
                        else id(scenarios[i]))
            if tag not in cache:  # each distinct member once
                si = with_values(s if scenarios is None else scenarios[i], mine)
                lpi, csi = params(si)
                _check_shared(s, si, lpi, cs, csi, shared,
                              list(given) or ["the member scenarios"])
                cache[tag] = (si, own(si, lpi))
            members.append(cache[tag][0])
            parts.append(cache[tag][1])
        cols = [np.ascontiguousarray(np.stack(c)) for c in zip(*parts, strict=True)]
        MP, pose, err, P0, pose_std, floor, V0, robots, RP, det, ada = cols
    else:  # one row of numbers for all; the start per member
        row, p0, e0, P00, sd0, f0, v0, rob, rrow, drow, arow = own(s, lp)
        MP, robots, RP, det = row[None, :], rob[None, :], rrow[None, :], drow[None, :]
        ada = arow[None, :]
        pose, err, P0, pose_std, V0 = (np.tile(a, (N,) + (1,) * a.ndim)
                                       for a in (p0, e0, P00, sd0, v0))
        floor = np.full(N, float(f0))
    PV0 = floor[:, None, None] * np.eye(2)
    rp = replay_params(s)
    return Plan(s, seeds, robot_params(s), lp, cs, MP, given, members, build_arena(s), pose,
                pose_std, err, P0, PV0, V0, noise_dim(s),
                fault_row_dim(s) if any_faults(s) else 0, robots, rp, RP, pf_params(s), det,
                ada)


def _check_shared(s: Scenario, si: Scenario, lpi: loop.LoopParams, cs: loop.Constants,
                  csi: loop.Constants, shared: tuple, keys: list[str]) -> None:
    """A member's values may change numbers only (module docstring)."""
    what = ""
    if loop.member_structure(lpi) != shared:
        what = "which stages run, a rate or a dimension"
    elif any(not np.array_equal(a, b, equal_nan=True) for a, b in zip(cs, csi, strict=True)):
        what = "the sigma-point weights, the beams, the walls or the landmark map"
    elif si.reference != s.reference or si.robot.faults != s.robot.faults:
        what = "the reference or the plant's fault timeline"
    elif si.arena != s.arena:
        what = "the arena"
    elif (si.estimation.detect.enabled, si.estimation.detect.switch) != (
            s.estimation.detect.enabled, s.estimation.detect.switch):
        what = "whether the fault detector runs or switches the model"
    elif si.estimation.adaptive.enabled != s.estimation.adaptive.enabled:
        what = "whether the noise is adapted"
    if what:
        raise PlanError(f"{', '.join(keys)}: these values change {what}; they cannot differ "
                        "between the members of one batch (run them as separate batches)")


def batchable(scenario: Scenario, variants: Sequence[Scenario]) -> bool:
    """Whether ``variants`` of ``scenario`` differ in numbers only, so that their members can
    run as one batch (:func:`make_plan` with ``scenarios``)."""
    try:
        make_plan(scenario, [0] * len(variants), scenarios=variants)
    except PlanError:
        return False
    return True
