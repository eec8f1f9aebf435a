"""flightctl as a service: live commands over MQTT (docs/mqtt.md).

``commands.py`` is the pure checker every command payload goes through before it can reach the
controller (no sockets, no clocks: the caller passes the time in), built from ``strict_json``,
``auth``, ``schema`` and ``policy``; ``mqtt.py`` the broker side; ``live.py`` the glue to the
flight through its :class:`~flightctl.runtime.port.FlightPort`.
"""
