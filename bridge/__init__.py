"""The MAVLink bridge, installed as ``nhfleet.bridge``: a robot's commands to an ArduPilot
Rover or PX4 autopilot, its measured pose back, and the safety a real vehicle needs
(``docs/bridge.md``).

Layers (``tests/test_layers.py``): the whole folder is layer 3, processes; it imports the
math (``nhfleet.agents``), the configuration (``nhfleet.net.config``) and the wire contract
(``nhfleet.net.wire``, ``session``, ``estop``), never the tools (``nhfleet`` outside
``agents``/``net``/``bridge``). Within it, by job:

* :mod:`~nhfleet.bridge.frames`: pure math (body velocity of the plant (2), scaling, clamps,
  ENU/NED), no I/O;
* :mod:`~nhfleet.bridge.profiles` (ardupilot-rover, px4), :mod:`~nhfleet.bridge.safety`
  (watchdog, emergency-stop latch, geofence), :mod:`~nhfleet.bridge.stopping` (a stop as
  data: zeros until standing, then HOLD);
* :mod:`~nhfleet.bridge.track` (``--command track``: pure pursuit of the robot's path),
  :mod:`~nhfleet.bridge.record` (what the recorder keeps of the bridges);
* :mod:`~nhfleet.bridge.mav` (the pymavlink link, signing, .tlog),
  :mod:`~nhfleet.bridge.vehicle` (the vehicle side's phases),
  :mod:`~nhfleet.bridge.fleet` (the fleet side: states, clock, estop, status out);
* :mod:`~nhfleet.bridge.options` (the command line), :mod:`~nhfleet.bridge.process` (the
  process: ``nhfleet bridge``), :mod:`~nhfleet.bridge.estop` (the operator's estop tool).
"""

__all__: list[str] = []
