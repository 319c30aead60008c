"""Plants other than the model's own (docs/model.md): the MuJoCo physics plant.

``diffdrive.plants.mjcf`` needs only numpy; ``diffdrive.plants.mujoco`` needs the mujoco
package (``pip install 'diffdrive[mujoco]'``).
"""

from __future__ import annotations

MISSING = "robot.plant = \"mujoco\" needs the mujoco package: pip install 'diffdrive[mujoco]'"


def mujoco_missing() -> str | None:
    """None when mujoco imports, else the one line that says how to get it."""
    try:
        import mujoco  # noqa: F401
    except ImportError:
        return MISSING
    return None
