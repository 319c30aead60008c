"""Readers of published robot datasets into plain numpy arrays, and trajectory writers.

``mrclam``: the UTIAS MRCLAM dataset (Leung, Halpern, Barfoot and Liu, IJRR 30(8):969–974,
2011). ``tum``: TUM-format trajectory files, as evo and other SLAM tools read them.
"""

from diffdrive.datasets.mrclam import MrclamError, MrclamRobotLog, read_mrclam

__all__ = ["MrclamError", "MrclamRobotLog", "read_mrclam"]
