"""The MuJoCo plant: N robots stepped by ``mujoco.rollout`` under the loop's controllers,
sensors and estimators (the :class:`diffdrive.components.Plant` protocol; docs/model.md, "The
MuJoCo plant").

What the plant supplies, and where from:

* pose (x, y, θ): the chassis body (its yaw for θ);
* V = (v, ω): the wheel joints' rates through the wheel kinematics, so encoders see slip;
* Vg: the body's ground velocity (forward speed and yaw rate), what a gyro sees;
* ranges: ``mj_multiRay`` from the chassis' axle centre against the arena's walls (their own
  geom group, the robot excluded).

The command is held over the control step's ``dt / timestep`` physics steps. Every member is
one rollout from its own full physics state with a zero solver warm start, so its result does
not depend on N, on the thread count or on the other members, to the last bit.

Faults map to physics and, being on the scenario's timeline, to every member alike: a stuck
wheel is its joint locked by a dry friction (``frictionloss``) far above any torque, a
constraint the solver handles together with the contacts, so that the ground holds the wheel
that the joint holds, and by a damping far above any motor's (MuJoCo integrates damping
implicitly, so this is stable, and the wheel's rate is zero to rounding); a slip episode scales
that wheel's friction coefficient by its factor (1 − fraction) over the window; a kidnap
(``robot.faults.kidnap``, :meth:`MujocoPlant.kidnap`) moves the chassis in the physics state
before its step, its position by (dx, dy) and its yaw by dθ (qpos), its world-frame velocity
turned by dθ with it.
"""

from __future__ import annotations

import ctypes
import glob
import math
import os
import threading
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from diffdrive.components import PlantStep
from diffdrive.models.params import RobotParams
from diffdrive.plants import MISSING
from diffdrive.plants.mjcf import (
    WALL_GROUP,
    MujocoOptions,
    MujocoTrapWarning,
    build_mjcf,
    check,
    options_from,
)

if TYPE_CHECKING:
    from diffdrive.sensors.walls import WallMap

__all__ = ["MujocoPlant", "from_context", "from_scenario", "import_mujoco"]

Array = NDArray[np.float64]
# a locked wheel joint: its damping [N m s/rad] (integrated implicitly) and dry friction [N m].
# The damping alone is not seen by the constraint solver, which takes the light wheel as free to
# spin: at a 2 ms timestep the ground then let a locked wheel slide at 5 cm/s in a pivot.
_LOCK = 1e9


def import_mujoco() -> Any:
    """Import mujoco, or fail with one line saying how to get it."""
    try:
        import mujoco
        import mujoco.rollout  # noqa: F401
    except ImportError as exc:
        raise ImportError(MISSING) from exc
    return mujoco


class _RolloutHooks:
    """MuJoCo's process-wide hooks, held while the plant's rollouts run and put back by the
    last one out (counted, so that plants on several threads restore them once).

    * The profiler's clock off: the Python bindings install a clock as ``mjcb_time`` when they
      load, and MuJoCo then reads it at every stage of every step to fill ``mjData.timer``; on
      this model that is a quarter of ``mj_step``'s time (docs/performance.md, "The MuJoCo
      plant"). The plant reads no timer. ``mujoco.set_mjcb_time(None)`` does not clear the
      pointer (the bindings put their clock back), so it is set to NULL through ctypes; where
      the library's symbol cannot be found (another layout of the package) the clock stays.
    * MuJoCo's warnings (a member gone unstable) collected instead of going to its default
      handler, which writes MUJOCO_LOG.TXT into the working directory.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._depth = 0
        self._clock: int | None = None
        self._warn: Any = None
        self._ptr: ctypes.c_void_p | None = None
        self._found = False
        self.messages: list[str] = []

    def _find(self, mj: Any) -> ctypes.c_void_p | None:
        if not self._found:
            self._found = True
            root = os.path.dirname(mj.__file__)
            names = ("libmujoco.so*", "libmujoco*.dylib", "mujoco.dll")
            for path in sorted(p for n in names for p in glob.glob(os.path.join(root, n))):
                try:
                    self._ptr = ctypes.c_void_p.in_dll(ctypes.CDLL(path), "mjcb_time")
                    break
                except (OSError, ValueError):
                    continue
        return self._ptr

    @contextmanager
    def held(self, mj: Any) -> Iterator[list[str]]:
        """Within: no profiler clock, MuJoCo's warnings appended to the yielded list."""
        ptr = self._find(mj)
        with self._lock:
            if self._depth == 0:
                self.messages = []
                self._warn = mj.get_mju_user_warning()
                mj.set_mju_user_warning(self.messages.append)
                if ptr is not None:
                    self._clock = ptr.value
                    ptr.value = None
            self._depth += 1
            messages = self.messages
        try:
            yield messages
        finally:
            with self._lock:
                self._depth -= 1
                if self._depth == 0:
                    mj.set_mju_user_warning(self._warn)
                    if ptr is not None:
                        ptr.value = self._clock


HOOKS = _RolloutHooks()


def mujoco_ctrl(mj: Any) -> int:
    """The rollout's control specification: the actuators' controls."""
    return int(mj.mjtState.mjSTATE_CTRL.value)


def _yaw(q: Array) -> Array:
    """Yaw of unit quaternions (..., 4) = (w, x, y, z)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


class MujocoPlant:
    """N differential-drive robots in MuJoCo.

    Args:
        robot: the robot's parameters; m and I are its effective inertia (mjcf module).
        opts: the physics settings.
        dt: the control step [s], a whole number of ``opts.timestep``.
        n: the number of members N.
        kinematic: wheel-rate commands through velocity servos (else torques).
        walls: the arena, for :meth:`ranges`.
        torque_std, motor_std: the model plant's τ_d and motor-noise σ, applied from the same
            columns of eps (docs/step.md) so that both plants see the same disturbances.
        threads: rollout threads; None: all cores.
    """

    def __init__(self, robot: RobotParams, opts: MujocoOptions, dt: float, n: int, *,
                 kinematic: bool = False, walls: WallMap | None = None,
                 torque_std: float = 0.0, motor_std: float = 0.0,
                 threads: int | None = None) -> None:
        mj = import_mujoco()
        check(robot, opts, dt, kinematic=kinematic)
        self._mj = mj
        self.robot, self.opts, self.dt, self.n = robot, opts, float(dt), int(n)
        self.kinematic = kinematic
        self.torque_std, self.motor_std = float(torque_std), float(motor_std)
        self.nsub = int(round(dt / opts.timestep))
        verts = None if walls is None else walls.vertices
        if opts.mjcf is not None:
            self.model = mj.MjModel.from_xml_path(opts.mjcf)
            self.model.opt.timestep = opts.timestep
        else:
            self.model = mj.MjModel.from_xml_string(build_mjcf(robot, opts, kinematic=kinematic,
                                                               walls=verts))
        m = self.model
        # a member gone unstable keeps its state, which the loop then stops as diverged; MuJoCo
        # would reset it to the model's rest pose and the run go on from the origin (the flag
        # is MuJoCo ≥ 3.2.1's)
        m.opt.disableflags |= int(getattr(mj.mjtDisableBit, "mjDSBL_AUTORESET", 0))
        jid = [mj.mj_name2id(m, mj.mjtObj.mjOBJ_JOINT, j) for j in opts.joints]
        aid = [mj.mj_name2id(m, mj.mjtObj.mjOBJ_ACTUATOR, a) for a in opts.actuators]
        bid = mj.mj_name2id(m, mj.mjtObj.mjOBJ_BODY, opts.chassis_body)
        if min(jid) < 0 or min(aid) < 0 or bid < 0:
            raise ValueError(f"robot.mujoco: the model needs joints {opts.joints}, actuators "
                             f"{opts.actuators} and a body {opts.chassis_body!r}")
        self._body = bid
        self._act = np.array(aid)  # (right, left)
        self._wq = np.array([m.jnt_qposadr[j] for j in jid])
        self._wv = np.array([m.jnt_dofadr[j] for j in jid])
        self._wgeom = [int(np.flatnonzero(m.geom_bodyid == m.jnt_bodyid[j])[0]) for j in jid]
        self._mu0 = m.geom_friction[self._wgeom, 0].copy()
        self._damp0 = m.dof_damping[self._wv].copy()
        self._fric0 = m.dof_frictionloss[self._wv].copy()
        # the chassis' joints: a free joint, or planar slides x, y (z) and a yaw hinge
        root = m.body_jntadr[bid]
        self._free = m.jnt_type[root] == mj.mjtJoint.mjJNT_FREE
        self._rq = m.jnt_qposadr[root]
        self._rv = m.jnt_dofadr[root]
        names = [mj.mj_id2name(m, mj.mjtObj.mjOBJ_JOINT, root + i) for i in range(
            m.body_jntnum[bid])]
        if not self._free:
            try:
                self._px, self._py, self._pyaw = (m.jnt_qposadr[root + names.index(s)]
                                                  for s in ("x", "y", "yaw"))
            except ValueError as exc:
                raise ValueError("robot.mujoco: a planar chassis needs joints named x, y and "
                                 "yaw") from exc
        self.nstate = mj.mj_stateSize(m, mj.mjtState.mjSTATE_FULLPHYSICS.value)
        self._qpos0 = 1 + 0  # qpos starts after the time in the full-physics state
        self._qvel0 = 1 + m.nq
        self.threads = int(threads if threads is not None else (os.cpu_count() or 1))
        self._datas = [mj.MjData(m) for _ in range(max(1, self.threads))]
        self._pool = mj.rollout.Rollout(nthread=self.threads if self.threads > 1 else 0)
        self._ray_data = mj.MjData(m)
        mj.mj_kinematics(m, self._ray_data)  # the walls are static: place them once
        self.sink, self.caster_load = self._settle()
        if self.sink > 1e-3 * robot.r:
            warnings.warn(f"robot.mujoco.solref = {opts.solref_used()}: the wheels sink "
                          f"{self.sink * 1e3:.3g} mm under the robot's weight, so they roll on "
                          f"a radius {self.sink / robot.r:.2%} short of r; expected a time "
                          f"constant near 2 × timestep", MujocoTrapWarning, stacklevel=2)
        if self.caster_load > 0.1:
            warnings.warn(f"robot.mujoco: the casters carry {self.caster_load:.0%} of the "
                          f"weight at rest, so the wheels' traction is that much less; expected "
                          f"a stiffer solref or com_offset toward the axle",
                          MujocoTrapWarning, stacklevel=2)
        # the rollout's arrays, allocated once: it then runs without its Python-side checks
        self._warm = np.zeros((self.n, m.nv))
        self._ctrl = np.zeros((self.n, self.nsub, m.nu))
        self._out = np.zeros((self.n, self.nsub, self.nstate))
        self._sens = np.zeros((self.n, self.nsub, m.nsensordata))
        self._models = [m] * self.n
        self.state = np.zeros((self.n, self.nstate))
        self.saturated = np.zeros(self.n, dtype=np.int64)  # steps at the motor's envelope
        self.max_slip = np.zeros(self.n)
        self._k = 0

    def _settle(self, seconds: float = 0.5) -> tuple[float, float]:
        """Rest one robot on the ground; return how deep its wheels sink [m] and the casters'
        share of the normal load, both read from MuJoCo's contacts."""
        mj, m = self._mj, self.model
        d = mj.MjData(m)
        for _ in range(int(round(seconds / self.opts.timestep))):
            mj.mj_step(m, d)
        wheel_bodies = {int(m.geom_bodyid[g]) for g in self._wgeom}
        sink, wheel_f, other_f = 0.0, 0.0, 0.0
        f6 = np.zeros(6)
        for c in range(d.ncon):
            con = d.contact[c]
            mj.mj_contactForce(m, d, c, f6)
            bodies = {int(m.geom_bodyid[con.geom1]), int(m.geom_bodyid[con.geom2])}
            if bodies & wheel_bodies:
                sink = max(sink, -float(con.dist))
                wheel_f += f6[0]
            else:
                other_f += f6[0]
        total = wheel_f + other_f
        return sink, (other_f / total if total > 0.0 else 0.0)

    def close(self) -> None:
        """Stop the rollout threads."""
        self._pool.close()

    # ------------------------------------------------------------------ state
    def reset(self, pose: Array, V: Array) -> None:
        """Place the N robots at pose (N, 3), at rest on the ground with body velocity V (N, 2)
        and rolling wheels."""
        mj, m = self._mj, self.model
        d = self._datas[0]
        pose = np.asarray(pose, dtype=np.float64).reshape(self.n, 3)
        V = np.asarray(V, dtype=np.float64).reshape(self.n, 2)
        r, l = self.robot.r, self.robot.l
        for i in range(self.n):
            mj.mj_resetData(m, d)
            x, y, th = pose[i]
            v, w = V[i]
            if self._free:
                a = self._rq
                d.qpos[a:a + 3] = (x, y, r)
                d.qpos[a + 3:a + 7] = (math.cos(th / 2), 0.0, 0.0, math.sin(th / 2))
                b = self._rv
                d.qvel[b:b + 3] = (v * math.cos(th), v * math.sin(th), 0.0)
                d.qvel[b + 5] = w
            else:
                d.qpos[self._px], d.qpos[self._py], d.qpos[self._pyaw] = x, y, th
                dv = {int(m.jnt_qposadr[j]): int(m.jnt_dofadr[j]) for j in range(m.njnt)}
                d.qvel[dv[self._px]] = v * math.cos(th)
                d.qvel[dv[self._py]] = v * math.sin(th)
                d.qvel[dv[self._pyaw]] = w
            d.qvel[self._wv[0]] = (v + l * w) / r
            d.qvel[self._wv[1]] = (v - l * w) / r
            mj.mj_getState(m, d, self.state[i], mj.mjtState.mjSTATE_FULLPHYSICS.value)
        self.saturated[:] = 0
        self.max_slip[:] = 0.0
        self._k = 0

    def _read(self) -> tuple[Array, Array, Array]:
        """pose (N, 3), V (N, 2) from the wheels, Vg (N, 2) from the body."""
        q = self.state[:, self._qpos0:self._qpos0 + self.model.nq]
        qd = self.state[:, self._qvel0:self._qvel0 + self.model.nv]
        if self._free:
            a, b = self._rq, self._rv
            x, y, th = q[:, a], q[:, a + 1], _yaw(q[:, a + 3:a + 7])
            quat = q[:, a + 3:a + 7]
            # the free joint's angular velocity is in the body frame: the world yaw rate is the
            # z row of the rotation times it
            w0, x0, y0, z0 = quat.T
            rz = np.stack([2 * (x0 * z0 - w0 * y0), 2 * (y0 * z0 + w0 * x0),
                           1 - 2 * (x0 * x0 + y0 * y0)], axis=1)
            wg = np.einsum("ij,ij->i", rz, qd[:, b + 3:b + 6])
            vg = qd[:, b] * np.cos(th) + qd[:, b + 1] * np.sin(th)
        else:
            m = self.model
            dof = {int(m.jnt_qposadr[j]): int(m.jnt_dofadr[j]) for j in range(m.njnt)}
            x, y, th = q[:, self._px], q[:, self._py], q[:, self._pyaw]
            th = np.arctan2(np.sin(th), np.cos(th))
            vg = qd[:, dof[self._px]] * np.cos(th) + qd[:, dof[self._py]] * np.sin(th)
            wg = qd[:, dof[self._pyaw]]
        r, l = self.robot.r, self.robot.l
        phr, phl = qd[:, self._wv[0]], qd[:, self._wv[1]]
        V = np.stack([0.5 * r * (phr + phl), 0.5 * r * (phr - phl) / l], axis=1)
        return np.stack([x, y, th], axis=1), V, np.stack([vg, wg], axis=1)

    # ------------------------------------------------------------------ one control step
    def _faults(self, faults: Array) -> None:
        m = self.model
        for w, (stuck, slip) in enumerate(((faults[1], faults[3]), (faults[0], faults[2]))):
            m.dof_damping[self._wv[w]] = _LOCK if stuck else self._damp0[w]
            m.dof_frictionloss[self._wv[w]] = _LOCK if stuck else self._fric0[w]
            f = slip if slip > 0.0 else 1.0
            m.geom_friction[self._wgeom[w], 0] = self._mu0[w] * f

    def step(self, k: int, cmd: Array, faults: Array, eps: Array) -> PlantStep:
        """One control step for the N members.

        Args:
            k: the step index.
            cmd: (N, 4) = (v_r, ω_r, τ_R, τ_L).
            faults: (4,) = (left stuck, right stuck, left slip factor, right slip factor).
            eps: (N, ≥ 6) the step's standard normals (τ_d in 0, 1; motor noise in 4, 5; the
                slip columns 2, 3 are unused: the slip is the friction's).
        Returns:
            the state at the end of the step; u = (u_L, u_R) the commanded wheel rates after
            the limit (kinematic mode, else zeros).
        """
        r, l = self.robot.r, self.robot.l
        u = np.zeros((self.n, 2))
        qd = self.state[:, self._qvel0:self._qvel0 + self.model.nv]
        phr, phl = qd[:, self._wv[0]], qd[:, self._wv[1]]
        if self.kinematic:
            lim = self.robot.wheel_rate_max
            uL = np.clip((cmd[:, 0] - l * cmd[:, 1]) / r, -lim, lim)
            uR = np.clip((cmd[:, 0] + l * cmd[:, 1]) / r, -lim, lim)
            u = np.stack([uL, uR], axis=1)
            self._ctrl[:, 0, 0] = uR + self.motor_std * eps[:, 5]
            self._ctrl[:, 0, 1] = uL + self.motor_std * eps[:, 4]
        else:
            tau = cmd[:, 2:4] + self.torque_std * eps[:, 0:2]
            if self.opts.motor == "dc":
                ts, w0 = self.opts.stall_torque, self.opts.no_load_speed
                # the voltage fraction that gives the commanded torque at the current rate
                volt = np.stack([(tau[:, 0] + ts * phr / w0) / ts,
                                 (tau[:, 1] + ts * phl / w0) / ts], axis=1)
                self.saturated += np.any(np.abs(volt) > 1.0, axis=1)
                self._ctrl[:, 0, :] = np.clip(volt, -1.0, 1.0)
            else:
                tm = self.robot.tau_max
                self.saturated += np.any(np.abs(tau) > tm, axis=1)
                self._ctrl[:, 0, :] = np.clip(tau, -tm, tm)
        self._faults(np.asarray(faults, dtype=np.float64))
        self._ctrl[:, 1:, :] = self._ctrl[:, :1, :]  # the command held over the substeps
        with HOOKS.held(self._mj) as messages:
            self._pool.rollout(self._models, self._datas, self.state, self._ctrl,
                               control_spec=mujoco_ctrl(self._mj), skip_checks=True,
                               nstep=self.nsub, initial_warmstart=self._warm, state=self._out,
                               sensordata=self._sens)
        if messages:
            warnings.warn(f"MuJoCo at step {k}: {messages[0]} ({len(messages)} warning(s); the "
                          f"member keeps its state and the loop stops it as diverged)",
                          RuntimeWarning, stacklevel=2)
        self.state = np.ascontiguousarray(self._out[:, -1, :])
        self._k = k + 1
        pose, V, Vg = self._read()
        np.maximum(self.max_slip, np.abs(V[:, 0] - Vg[:, 0]), out=self.max_slip)
        return PlantStep(pose, V, Vg, u)

    def kidnap(self, dx: float, dy: float, dth: float, which: NDArray[np.bool_]) -> None:
        """The kidnapped robot (``robot.faults.kidnap``): the chassis of the members ``which``
        (N,) moved by (dx, dy) and turned by dth about its origin, in the physics state between
        two control steps (qpos; the world-frame linear velocity turned with it, the free
        joint's angular velocity being in the body frame)."""
        rows = np.flatnonzero(which)
        q = self.state[rows, self._qpos0:self._qpos0 + self.model.nq]
        qd = self.state[rows, self._qvel0:self._qvel0 + self.model.nv]
        c, s = math.cos(dth), math.sin(dth)
        if self._free:
            a, b = self._rq, self._rv
            q[:, a] += dx
            q[:, a + 1] += dy
            w, x, y, z = (q[:, a + 3 + j].copy() for j in range(4))
            ch, sh = math.cos(0.5 * dth), math.sin(0.5 * dth)  # (ch, 0, 0, sh) ⊗ q
            q[:, a + 3], q[:, a + 4] = ch * w - sh * z, ch * x - sh * y
            q[:, a + 5], q[:, a + 6] = ch * y + sh * x, ch * z + sh * w
            vx, vy = qd[:, b].copy(), qd[:, b + 1].copy()
            qd[:, b], qd[:, b + 1] = c * vx - s * vy, s * vx + c * vy
        else:
            m = self.model
            dof = {int(m.jnt_qposadr[j]): int(m.jnt_dofadr[j]) for j in range(m.njnt)}
            q[:, self._px] += dx
            q[:, self._py] += dy
            q[:, self._pyaw] += dth
            ix, iy = dof[self._px], dof[self._py]
            vx, vy = qd[:, ix].copy(), qd[:, iy].copy()
            qd[:, ix], qd[:, iy] = c * vx - s * vy, s * vx + c * vy
        self.state[rows, self._qpos0:self._qpos0 + self.model.nq] = q
        self.state[rows, self._qvel0:self._qvel0 + self.model.nv] = qd

    # ------------------------------------------------------------------ sensors
    def ranges(self, beams: Array, max_range: float) -> Array:
        """True distances (N, B) along the beams (B,) (mount angles from the heading) from the
        axle centres to the walls, clipped to max_range (no wall: max_range)."""
        mj, m, d = self._mj, self.model, self._ray_data
        beams = np.asarray(beams, dtype=np.float64)
        B = len(beams)
        pose, _, _ = self._read()
        group = np.zeros(6, dtype=np.uint8)
        group[WALL_GROUP] = 1
        out = np.empty((self.n, B))
        vec = np.zeros((B, 3))
        gid = np.zeros(B, dtype=np.int32)
        dist = np.zeros(B)
        z = self.robot.r
        cutoff = max_range if math.isfinite(max_range) else mj.mjMAXVAL
        for i in range(self.n):
            a = pose[i, 2] + beams
            vec[:, 0], vec[:, 1] = np.cos(a), np.sin(a)
            pnt = np.array([pose[i, 0], pose[i, 1], z])
            mj.mj_multiRay(m, d, pnt, vec.reshape(-1), group, True, -1, gid, dist, None, B,
                           cutoff)
            out[i] = np.where(dist < 0.0, max_range, np.minimum(dist, max_range))
        return out

    def metrics(self) -> dict[str, Array]:
        """Per-member (N,) metrics the run reports: the fraction of steps whose torque the
        motor could not give (its envelope or tau_max), and the run's slip as the largest
        |v_wheels − v_ground| seen."""
        steps = max(self._k, 1)
        return {"motor_saturated_fraction": self.saturated / steps,
                "max_slip_speed": self.max_slip.copy()}

    @property
    def qpos(self) -> Array:
        """(N, nq) the members' joint positions (a view of the state)."""
        return self.state[:, self._qpos0:self._qpos0 + self.model.nq]

    @property
    def wheel_qpos(self) -> NDArray[np.int64]:
        """(2,) the (right, left) wheel joints' places in qpos."""
        return np.asarray(self._wq, dtype=np.int64)

    @property
    def pose(self) -> Array:
        """(N, 3) the current true poses."""
        return self._read()[0]


def from_context(ctx: Any) -> MujocoPlant:
    """The plant of ``robot.plant = "mujoco"``, built from the scenario (a components.Context)
    by :func:`from_scenario`."""
    return from_scenario(ctx.scenario, ctx.dt, ctx.n)


def from_scenario(s: Any, dt: float, n: int, threads: int | None = None) -> MujocoPlant:
    """The plant of scenario ``s``: the robot preset with its overrides, the preset's MuJoCo
    form with ``[robot.mujoco]``, the arena's walls and the model plant's τ_d and motor-noise
    σ; threads: None takes ``robot.mujoco.threads``."""
    # at call time: sim is above plants (docs/architecture.md, "Imports inside functions")
    from diffdrive.sim.build import build_arena, robot_params

    opts = options_from(s.robot.preset, s.robot.mujoco)
    return MujocoPlant(robot_params(s), opts, dt, n,
                       kinematic=s.robot.mode == "kinematic", walls=build_arena(s),
                       torque_std=s.robot.torque_noise_std,
                       motor_std=s.robot.wheel_rate_noise_std,
                       threads=s.robot.mujoco.threads if threads is None else threads)
