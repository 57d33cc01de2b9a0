"""The MAVLink bridge: a robot's commands to an ArduPilot Rover or PX4 autopilot, its
measured pose back, and the safety a real vehicle needs (``docs/bridge.md``).

Modules: :mod:`nhfleet.bridge.frames` (pure math: body velocity of the plant (2), scaling,
clamps, ENU/NED), :mod:`nhfleet.bridge.profiles` (ardupilot-rover, px4),
:mod:`nhfleet.bridge.safety` (watchdog,
emergency-stop latch, geofence), :mod:`nhfleet.bridge.mav` (the pymavlink link, signing, .tlog),
:mod:`nhfleet.bridge.process` (the process: ``nhfleet bridge``).
"""

__all__: list[str] = []
