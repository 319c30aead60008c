"""diffdrive: differential-drive robot simulation, estimation and control."""
__version__ = "0.1.0"
