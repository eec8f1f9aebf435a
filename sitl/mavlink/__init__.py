"""The vehicle's MAVLink side: signing, the codec, UDP links, telemetry streams and the command and
parameter protocols. Imports :mod:`sitl.physics` and :mod:`sitl.autopilot`, never the server."""
