"""An independent oracle of the closed loop, written from docs/step.md alone.

It shares no code and no constants with ``diffdrive`` (it only reads a validated ``Scenario``).
"""
