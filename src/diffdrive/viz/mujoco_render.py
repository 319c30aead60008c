"""``--animate`` on a MuJoCo run: the run's true trajectory replayed into the plant's own MuJoCo
model and rendered with MuJoCo's offscreen renderer (docs/model.md, "Rendering").

Why a subprocess: MuJoCo picks its OpenGL backend from ``MUJOCO_GL`` once, when ``mujoco`` is
first imported, and by the time a run is animated the plant has imported it. So the frames are
rendered by ``python -m diffdrive.viz.mujoco_render JOB OUT`` in a child process with
``MUJOCO_GL`` set: the user's value if there is one, else ``egl``, then ``osmesa``. A child that
cannot make a GL context exits with :data:`NO_CONTEXT` and one line saying why; when no backend
works :class:`RenderUnavailable` carries the reasons and :func:`animate_mujoco` falls back to
the 2-D animation. Any other failure of the child is an error, not a fallback.

What is drawn: the plant's compiled model (saved to an MJB file, so a user's own MJCF renders
as it is) with each frame's qpos from :meth:`MujocoPlant.reset` at the recorded pose, the
wheels' angles integrated from (v, ω); the arena's walls (the model's geoms, made opaque); and,
as scene decorations, a chassis box (the generated model's chassis has no geom: its mass is an
``<inertial>``), the reference path, the robot's trail, the current reference point and the
clock. The camera is fixed, looking down at 60° on the box that holds the robot's path, the
reference and the walls.
"""

from __future__ import annotations

import contextlib
import math
import os
import subprocess
import sys
import tempfile
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageDraw

from diffdrive.plants.mjcf import WALL_GROUP
from diffdrive.viz.animation import frame_indices

__all__ = ["BACKENDS", "RenderUnavailable", "animate_mujoco", "backends", "render_gif",
           "replay"]

Array = NDArray[np.float64]

BACKENDS = ("egl", "osmesa")  # tried in this order when MUJOCO_GL is not set
NO_CONTEXT = 3  # the child's exit code when it cannot make a GL context
WIDTH, HEIGHT = 480, 360  # like the 2-D animation's 6 in at 80 dpi
ELEVATION = -60.0  # the camera's elevation [deg]
ROBOT_RGBA = (0.12, 0.47, 0.71, 1.0)  # matplotlib's C0, as in the 2-D animation
TRAIL_RGBA = (0.95, 0.55, 0.1, 1.0)
REF_RGBA = (0.1, 0.1, 0.1, 1.0)
REF_MARK_RGBA = (0.17, 0.63, 0.17, 1.0)
WALL_RGBA = (0.45, 0.4, 0.35, 1.0)
GRID_RGBA = (0.7, 0.7, 0.7, 1.0)
MAX_PATH_SEGMENTS = 300  # the reference path's segments drawn
REPLAYED = ("t", "x", "y", "theta", "v", "omega", "x_ref", "y_ref")  # the channels it reads


class RenderUnavailable(RuntimeError):
    """No OpenGL backend of MuJoCo's works here; the message says why, one clause each."""


def backends(env: Mapping[str, str] | None = None) -> list[str]:
    """The backends to try: the user's ``MUJOCO_GL`` alone, else :data:`BACKENDS`."""
    user = (os.environ if env is None else env).get("MUJOCO_GL", "").strip()
    return [user] if user else list(BACKENDS)


def replay(plant: Any, traj: Mapping[str, Any], fps: int, max_frames: int
           ) -> tuple[NDArray[np.int64], Array]:
    """The frames' row indices (F,) and qpos (F, nq) of a recorded run on ``plant`` (a
    :class:`~diffdrive.plants.mujoco.MujocoPlant`).

    Rows are decimated to ``fps`` over the run's duration, at most ``max_frames`` of them. The
    chassis' joints come from the plant's own ``reset`` at each frame's (x, y, θ); the wheels'
    angles are the trapezoid integrals of (v ± l ω) / r over every row.
    """
    t = np.asarray(traj["t"], dtype=np.float64)
    n = t.size
    duration = float(t[-1] - t[0]) if n else 0.0
    idx = frame_indices(n, min(max_frames, int(math.floor(duration * fps + 1e-9)) + 1))
    pose = np.column_stack([np.asarray(traj[k], dtype=np.float64)[idx]
                            for k in ("x", "y", "theta")])
    # a diverged run's rows are not finite: the robot stays where it was last seen (at the
    # origin before any finite row)
    ok = np.all(np.isfinite(pose), axis=1)
    pose = np.nan_to_num(pose[np.maximum.accumulate(np.where(ok, np.arange(idx.size), 0))])
    r, l = plant.robot.r, plant.robot.l
    v, w = (np.nan_to_num(np.asarray(traj[k], dtype=np.float64)) for k in ("v", "omega"))
    phi = np.zeros((n, 2))
    for c, rate in enumerate(((v + l * w) / r, (v - l * w) / r)):  # (right, left)
        phi[1:, c] = np.cumsum(0.5 * (rate[1:] + rate[:-1]) * np.diff(t))
    members = plant.n
    qpos = np.empty((idx.size, plant.model.nq))
    for a in range(0, idx.size, members):  # the plant holds `members` robots at a time
        chunk = pose[a:a + members]
        k = chunk.shape[0]
        padded = np.vstack([chunk, np.repeat(chunk[-1:], members - k, axis=0)])
        plant.reset(padded, np.zeros((members, 2)))
        qpos[a:a + k] = plant.qpos[:k]
    qpos[:, plant.wheel_qpos] = phi[idx]
    return idx, qpos


def _rotation(q: Array) -> Array:
    """The rotation matrix (3, 3) of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _camera(xy: Array, reach: float) -> tuple[Array, float, float, Array]:
    """lookat (3,), distance and azimuth of a camera at :data:`ELEVATION` that holds the points
    (P, 2), each grown by ``reach``, with MuJoCo's default 45° field of view; and the ground
    grid (x0, x1, y0, y1, step), 1, 2 or 5 × 10^k apart, about ten lines across."""
    xy = xy[np.all(np.isfinite(xy), axis=1)]
    lo, hi = xy.min(axis=0) - reach, xy.max(axis=0) + reach
    half = 0.5 * (hi - lo)
    tan = math.tan(math.radians(45.0) / 2)
    el = math.radians(-ELEVATION)
    # the x extent across the image, the y extent foreshortened by sin(elevation) up it
    d = 1.15 * max(half[0] / (tan * WIDTH / HEIGHT), half[1] * math.sin(el) / tan
                   + half[1] * math.cos(el))
    span = float(np.max(hi - lo))
    e = 10.0 ** math.floor(math.log10(span / 10.0))
    step = next(k * e for k in (1.0, 2.0, 5.0, 10.0) if span / (k * e) <= 12.0)
    g0, g1 = np.floor((lo - span) / step) * step, np.ceil((hi + span) / step) * step
    grid = np.array([g0[0], g1[0], g0[1], g1[1], step])
    return np.array([*(0.5 * (lo + hi)), 0.0]), max(d, 1e-3), 90.0, grid


def render_gif(model: Any, qpos: Array, path: Path | str, *, t: Array, ref_path: Array,
               trail: Array, ref_now: Array, chassis_body: str, chassis_size: Sequence[float],
               wheel_r: float, fps: int = 20, env: Mapping[str, str] | None = None) -> Path:
    """Render qpos (F, nq) of ``model`` (an MjModel) to an animated GIF in a child process
    (module docstring) and return its path.

    t (F,): each frame's time; ref_path (R, 2): the reference path; trail, ref_now (F, 2): the
    robot's position and the reference point at each frame; chassis_size: the decoration box's
    half sizes (empty: none, the model draws its own chassis).
    Raises RenderUnavailable when no backend makes a GL context.
    """
    import mujoco

    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    reasons = []
    with tempfile.TemporaryDirectory(prefix="diffdrive-render-") as tmp:
        mjb = Path(tmp) / "model.mjb"
        mujoco.mj_saveModel(model, str(mjb), None)
        job = Path(tmp) / "job.npz"
        xy = np.vstack([trail, ref_path, ref_now])
        for g in np.flatnonzero(model.geom_group == WALL_GROUP):  # both ends of each wall
            axis = model.geom_size[g, 0] * _rotation(model.geom_quat[g])[:2, 0]
            xy = np.vstack([xy, model.geom_pos[g, :2] + axis, model.geom_pos[g, :2] - axis])
        # the robot's reach from its centre: the wheels stand 2 r high, nearer the camera
        reach = 1.3 * max(float(np.max(np.abs(chassis_size))) if len(chassis_size) else 0.0,
                          2.0 * wheel_r)
        lookat, dist, azim, grid = _camera(xy, reach)
        np.savez(job, qpos=qpos, t=t, ref_path=ref_path, trail=trail, ref_now=ref_now, grid=grid,
                 chassis_size=np.asarray(chassis_size, dtype=np.float64),
                 chassis_body=np.array(chassis_body), camera=np.array([*lookat, dist, azim]),
                 wheel_r=np.array(wheel_r), fps=np.array(fps))
        fd, tmp_name = tempfile.mkstemp(prefix=f".{out.name}.tmp-", suffix=".gif",
                                        dir=out.parent)
        os.close(fd)
        try:
            for backend in backends(env):
                child_env = {**(os.environ if env is None else env), "MUJOCO_GL": backend}
                # the child imports this diffdrive, installed or not
                child_env["PYTHONPATH"] = os.pathsep.join(
                    p for p in (str(Path(__file__).resolve().parents[2]),
                                child_env.get("PYTHONPATH", "")) if p)
                proc = subprocess.run(
                    [sys.executable, "-m", "diffdrive.viz.mujoco_render", str(mjb), str(job),
                     tmp_name], env=child_env, capture_output=True, text=True, check=False)
                if proc.returncode == 0:
                    os.replace(tmp_name, out)
                    return out
                last = (proc.stderr.strip().splitlines() or ["(no message)"])[-1]
                if proc.returncode != NO_CONTEXT:
                    raise RuntimeError(f"the MuJoCo renderer failed: {last}")
                reasons.append(last)
        finally:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp_name)
    raise RenderUnavailable("; ".join(reasons))


def animate_mujoco(scn: Any, traj: Mapping[str, Any], path: Path | str, *, fps: int = 20,
                   max_frames: int = 150, title: str = "") -> str | None:
    """Write ``path`` (animation.gif) for a run of scenario ``scn`` on ``robot.plant =
    "mujoco"``: MuJoCo's rendering of the plant's model, or the 2-D animation where MuJoCo's
    offscreen renderer is not available. Returns None, or the note that says it fell back."""
    from diffdrive.plants.mujoco import from_scenario
    from diffdrive.sim.build import build_arena, robot_params
    from diffdrive.viz.animation import animate

    if fps <= 0 or max_frames < 1:
        raise ValueError(f"fps must be > 0 and max_frames ≥ 1, got {fps} and {max_frames}")
    missing = [k for k in REPLAYED if k not in traj]
    if missing:
        raise ValueError(f"the MuJoCo animation needs trajectory channels {', '.join(missing)}")
    walls = build_arena(scn)
    with warnings.catch_warnings():  # the run has already said what the plant warns about
        warnings.simplefilter("ignore")
        plant = from_scenario(scn, scn.dt, min(max_frames, 64), threads=1)
    try:
        idx, qpos = replay(plant, traj, fps, max_frames)
        p = plant.robot
        ref = np.column_stack([np.asarray(traj["x_ref"], float), np.asarray(traj["y_ref"], float)])
        ref_path = ref[frame_indices(len(ref), MAX_PATH_SEGMENTS + 1)]
        trail = np.column_stack([np.asarray(traj["x"], float)[idx],
                                 np.asarray(traj["y"], float)[idx]])
        # the generated chassis has no geom: a box inside the wheels, r/2 high, stands for it
        size = () if plant.opts.mjcf is not None else (0.8 * p.l, 0.7 * p.l, 0.25 * p.r)
        render_gif(plant.model, qpos, path, t=np.asarray(traj["t"], float)[idx],
                   ref_path=ref_path, trail=trail, ref_now=ref[idx],
                   chassis_body=plant.opts.chassis_body, chassis_size=size, wheel_r=p.r, fps=fps)
        return None
    except RenderUnavailable as exc:
        p = robot_params(scn)
        animate(traj, path, half_track=p.l, wheel_radius=p.r,
                walls=None if walls is None else walls.vertices, fps=fps,
                max_frames=max_frames, title=title)
        return (f"MuJoCo's offscreen renderer is not available here ({exc}): the animation is "
                f"the 2-D one")
    finally:
        plant.close()


# ---------------------------------------------------------------------- the child process
def _segment(mj: Any, scene: Any, a: Array, b: Array, width: float,
             rgba: Sequence[float]) -> None:
    """Append a line from a to b (3,), ``width`` pixels wide, to the scene if it has room (a
    GL line: a capsule is ~30× slower to draw on a software GL)."""
    if scene.ngeom >= scene.maxgeom:
        return
    g = scene.geoms[scene.ngeom]
    mj.mjv_initGeom(g, mj.mjtGeom.mjGEOM_LINE, np.zeros(3), np.zeros(3), np.zeros(9),
                    np.asarray(rgba, dtype=np.float32))
    mj.mjv_connector(g, mj.mjtGeom.mjGEOM_LINE, width, a, b)
    scene.ngeom += 1


def _geom(mj: Any, scene: Any, kind: Any, size: Sequence[float], pos: Array, mat: Array,
          rgba: Sequence[float]) -> None:
    if scene.ngeom >= scene.maxgeom:
        return
    mj.mjv_initGeom(scene.geoms[scene.ngeom], kind, np.asarray(size, dtype=np.float64),
                    pos, mat.reshape(-1), np.asarray(rgba, dtype=np.float32))
    scene.ngeom += 1


def _line(mj: Any, scene: Any, pts: Array, z: float, width: float, rgba: Sequence[float],
          spacing: float) -> None:
    """The polyline pts (P, 2) at height z, through points at least ``spacing`` apart (GL drops
    much of a line made of sub-pixel segments, which then looks dashed)."""
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) < 2:
        return
    keep = [pts[0]]
    for p in pts[1:-1]:
        if np.hypot(*(p - keep[-1])) >= spacing:
            keep.append(p)
    keep.append(pts[-1])
    for a, b in zip(keep[:-1], keep[1:], strict=True):
        if np.any(a != b):
            _segment(mj, scene, np.array([*a, z]), np.array([*b, z]), width, rgba)


def _child(mjb: str, job_path: str, out: str) -> int:
    backend = os.environ.get("MUJOCO_GL", "")
    try:
        import mujoco as mj

        model = mj.MjModel.from_binary_path(mjb)
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, WIDTH)
        model.vis.global_.offheight = max(model.vis.global_.offheight, HEIGHT)
        renderer = mj.Renderer(model, HEIGHT, WIDTH)
    except Exception as exc:  # noqa: BLE001 - any failure to make a context means "not here"
        msg = " ".join(str(exc).split()).split(". ")[0]  # its first sentence, on one line
        print(f"{backend}: {type(exc).__name__}: {msg[:200]}", file=sys.stderr)
        return NO_CONTEXT
    job = np.load(job_path)
    qpos, t, fps = job["qpos"], job["t"], int(job["fps"])
    ref_path, trail, ref_now = job["ref_path"], job["trail"], job["ref_now"]
    lookat, dist, azim = job["camera"][:3], float(job["camera"][3]), float(job["camera"][4])
    size, wheel_r = job["chassis_size"], float(job["wheel_r"])
    body = mj.mj_name2id(model, mj.mjtObj.mjOBJ_BODY, str(job["chassis_body"]))
    walls = model.geom_group == WALL_GROUP
    model.geom_rgba[walls] = WALL_RGBA  # the rays' walls are faint in the model
    if size.size:  # the generated model has no colours: a light floor, dark wheels
        robot = model.geom_bodyid > 0
        model.geom_rgba[robot & ~walls] = (0.2, 0.2, 0.2, 1.0)
        model.geom_rgba[model.geom_type == mj.mjtGeom.mjGEOM_PLANE] = (0.93, 0.93, 0.9, 1.0)
    # the model has no lights: a brighter headlight, so that the floor reads as light
    model.vis.headlight.ambient[:] = 0.45
    model.vis.headlight.diffuse[:] = 0.55
    # lines float a little above the floor: on it they flicker in and out of its depth
    z = 4e-3 * dist
    x0, x1, y0, y1, step = job["grid"]
    grid = [(np.array([x, y0, z]), np.array([x, y1, z]))
            for x in np.arange(x0, x1 + 0.5 * step, step)]
    grid += [(np.array([x0, y, z]), np.array([x1, y, z]))
             for y in np.arange(y0, y1 + 0.5 * step, step)]
    option = mj.MjvOption()
    option.geomgroup[WALL_GROUP] = 1  # the walls' group, hidden by default
    cam = mj.MjvCamera()
    cam.type = mj.mjtCamera.mjCAMERA_FREE
    cam.lookat[:], cam.distance, cam.azimuth, cam.elevation = lookat, dist, azim, ELEVATION
    data = mj.MjData(model)
    frames: list[Image.Image] = []
    for j in range(qpos.shape[0]):
        data.qpos[:] = qpos[j]
        mj.mj_kinematics(model, data)
        renderer.update_scene(data, cam, option)
        scene = renderer.scene
        # shadows and the floor's reflection are extra passes, slow on a software GL
        scene.flags[mj.mjtRndFlag.mjRND_SHADOW] = 0
        scene.flags[mj.mjtRndFlag.mjRND_REFLECTION] = 0
        for a, b in grid:
            _segment(mj, scene, a, b, 1.0, GRID_RGBA)
        _line(mj, scene, ref_path, 2 * z, 2.0, REF_RGBA, 2 * z)
        _line(mj, scene, trail[: j + 1], 3 * z, 3.0, TRAIL_RGBA, 2 * z)
        _geom(mj, scene, mj.mjtGeom.mjGEOM_SPHERE, [0.012 * dist, 0, 0],
              np.array([*ref_now[j], 0.0]), np.eye(3), REF_MARK_RGBA)
        if size.size and body >= 0:
            _geom(mj, scene, mj.mjtGeom.mjGEOM_BOX, size, data.xpos[body].copy(),
                  data.xmat[body].copy(), ROBOT_RGBA)
            # the heading: a bar from the centre forward, over the box
            fwd = data.xmat[body].reshape(3, 3)[:, 0]
            top = data.xpos[body] + np.array([0.0, 0.0, size[2] + 0.02 * wheel_r])
            _segment(mj, scene, top, top + 1.4 * size[0] * fwd, 4.0, (1, 1, 1, 1))
        img = Image.fromarray(renderer.render())
        draw = ImageDraw.Draw(img)
        draw.rectangle((4, 4, 92, 20), fill=(255, 255, 255))
        draw.text((8, 6), f"t = {t[j]:.2f} s", fill=(0, 0, 0))
        frames.append(img)
    renderer.close()
    # one palette from the first, middle and last frames (as the 2-D animation does)
    picks = sorted({0, len(frames) // 2, len(frames) - 1})
    strip = Image.new("RGB", (WIDTH, HEIGHT * len(picks)))
    for i, k in enumerate(picks):
        strip.paste(frames[k], (0, i * HEIGHT))
    palette = strip.quantize(colors=255, method=Image.Quantize.MEDIANCUT)
    gif = [f.quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
    gif[0].save(out, format="GIF", save_all=True, append_images=gif[1:],
                duration=round(1000 / fps), loop=0)
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 4:
        print("usage: python -m diffdrive.viz.mujoco_render MODEL.mjb JOB.npz OUT.gif",
              file=sys.stderr)
        sys.exit(2)
    sys.exit(_child(*sys.argv[1:]))
