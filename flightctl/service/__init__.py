"""flightctl as a service: live commands over MQTT (docs/mqtt.md).

``commands.py`` is the pure checker every command payload goes through before it can reach the
controller (no sockets, no clocks: the caller passes the time in).
"""
