"""tiltlink: full-range tilt from an extra MEMS accelerometer, sent to the autopilot over MAVLink.

Łuczak's algorithm (Pomiary Automatyka Robotyka 7-8/2008), see docs/design.md and tiltlink.core.tilt.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
