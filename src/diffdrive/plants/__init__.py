"""Plants other than the model's own (docs/model.md): the MuJoCo physics plant.

``diffdrive.plants.mjcf`` needs only numpy; ``diffdrive.plants.mujoco`` needs the mujoco
package (``pip install 'diffdrive[mujoco]'``).
"""
