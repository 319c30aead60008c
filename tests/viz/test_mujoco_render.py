"""--animate on a MuJoCo run: the replay rendered by MuJoCo's offscreen renderer, and the 2-D
fallback with its note where no backend works (docs/model.md, "Rendering")."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("mujoco")

from diffdrive.cli import main  # noqa: E402
from diffdrive.scenario.loader import load_scenario  # noqa: E402
from diffdrive.viz.mujoco_render import RenderUnavailable, animate_mujoco, backends  # noqa: E402

PSET = ["robot.plant=mujoco", "robot.slip_std=0"]  # the 0.5 × 0.75 m arena, a 85 mm robot


def _line(sign: float) -> dict[str, np.ndarray]:
    """3 s at 10 ms rows, the robot crossing the arena along ±x at 0.1 m/s."""
    t = np.arange(301) * 0.01
    x = sign * (-0.15 + 0.1 * t)
    return {"t": t, "x": x, "y": np.zeros_like(t), "theta": np.full_like(t, 0.0 if sign > 0
                                                                           else np.pi),
            "v": np.full_like(t, 0.1), "omega": np.zeros_like(t), "x_ref": x,
            "y_ref": np.full_like(t, 0.1)}


def _frames(path: Path) -> list[np.ndarray]:
    im = Image.open(path)
    out = []
    for k in range(im.n_frames):
        im.seek(k)
        out.append(np.asarray(im.convert("RGB"), dtype=np.float64))
    return out


def _robot_x(frame: np.ndarray) -> float:
    """The image column of the robot's blue chassis (matplotlib's C0, shaded)."""
    r, g, b = frame[..., 0], frame[..., 1], frame[..., 2]
    mask = (b > r + 60) & (b > g + 20)
    assert mask.sum() > 50, "the robot's colour is not in the frame"
    return float(np.nonzero(mask)[1].mean())


def _render(tmp_path: Path, sign: float) -> Path:
    scn = load_scenario("pset-trial-5", PSET)
    path = tmp_path / f"animation{sign:+.0f}.gif"
    try:
        note = animate_mujoco(scn, _line(sign), path, fps=10)
    except RenderUnavailable as exc:  # pragma: no cover - a machine without EGL or OSMesa
        pytest.skip(str(exc))
    if note is not None:
        pytest.skip(note)
    return path


@pytest.mark.slow
def test_the_replay_is_rendered_at_the_frame_rate_and_follows_the_trajectory(tmp_path):
    fwd = _frames(_render(tmp_path, +1.0))
    assert len(fwd) == 31  # 3 s at 10 frames a second, both ends
    assert fwd[0].shape == (360, 480, 3)
    assert min(f.std() for f in fwd) > 10.0  # not blank
    assert not np.array_equal(fwd[0], fwd[-1])
    # the robot moves right on screen along +x, left along −x: a replay that ignored the
    # trajectory would leave it in place
    moved = _robot_x(fwd[-1]) - _robot_x(fwd[0])
    assert moved > 60  # 0.3 m of a ~1.4 m wide view
    back = _frames(_render(tmp_path, -1.0))
    assert _robot_x(back[-1]) - _robot_x(back[0]) < -60


# A backend that no machine has: the child cannot import mujoco with it, whatever the machine
# (on this one, MUJOCO_GL=osmesa fails the same way, its library missing). This process's
# mujoco is imported already, so the variable reaches only the child.
NO_BACKEND = "no-such-gl"


def test_no_usable_backend_falls_back_to_the_2d_animation_with_a_note(tmp_path, monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", NO_BACKEND)
    assert backends() == [NO_BACKEND]  # the user's choice, alone
    scn = load_scenario("pset-trial-5", PSET)
    path = tmp_path / "animation.gif"
    note = animate_mujoco(scn, _line(1.0), path, fps=10)
    assert note is not None and "offscreen renderer is not available" in note
    assert NO_BACKEND in note and "2-D" in note
    assert Image.open(path).n_frames == 150  # the 2-D animation's frames, not 31 at 10 fps


def test_backends_respect_the_users_choice():
    assert backends({}) == ["egl", "osmesa"]
    assert backends({"MUJOCO_GL": "glfw"}) == ["glfw"]


def test_a_diverged_run_replays_its_last_finite_pose():
    from diffdrive.plants.mujoco import from_scenario
    from diffdrive.viz.mujoco_render import replay

    traj = _line(1.0)
    traj["x"][200:] = np.nan
    plant = from_scenario(load_scenario("pset-trial-5", PSET), 0.1, 8, threads=1)
    try:
        idx, qpos = replay(plant, traj, 10, 150)
    finally:
        plant.close()
    assert np.all(np.isfinite(qpos))
    x = qpos[:, plant._px]
    assert x[-1] == x[idx < 200][-1]


def test_a_trajectory_without_the_velocities_is_refused_in_one_line(tmp_path):
    traj = {k: v for k, v in _line(1.0).items() if k != "omega"}
    with pytest.raises(ValueError, match="needs trajectory channels omega"):
        animate_mujoco(load_scenario("pset-trial-5", PSET), traj, tmp_path / "a.gif")


def test_cli_animate_on_mujoco_prints_the_note_when_it_falls_back(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MUJOCO_GL", NO_BACKEND)
    out = tmp_path / "run"
    rc = main(["run", "pset-trial-5", *[a for k in PSET for a in ("--set", k)], "--set",
               "duration=1", "--animate", "--no-figures", "--quiet", "--out", str(out)])
    assert rc == 0
    notes = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("note:")]
    assert len(notes) == 1 and "the animation is the 2-D one" in notes[0]
    assert (out / "animation.gif").is_file()
