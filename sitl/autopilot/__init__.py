"""A PX4-like autopilot on the physics: attitude and position control, the :class:`Vehicle` (the
airframe with its onboard controllers), PX4's parameters and the commander (modes, arming, failsafes).
Pure; imports :mod:`sitl.physics` only."""
