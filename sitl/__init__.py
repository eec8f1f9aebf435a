"""sitl: a physical hexacopter (the RM-ISMC paper's 960 mm six-rotor) behind PX4-style MAVLink.

In-process: :class:`sitl.autopilot.vehicle.Vehicle` (physics + onboard control) and
:class:`sitl.autopilot.commander.Autopilot` (+ PX4 modes and failsafes). Over UDP: the ``sitl`` console
script / :class:`sitl.server.SitlServer`; for tests :mod:`sitl.runner` and
:mod:`sitl.pytest_plugin`. See sitl/README.md.
"""

__version__ = "0.1.0"
