"""Fault injection: scenario files, link faults on datagrams and the injector that applies a scenario
to a running SITL. Imports the layers below (physics, autopilot, MAVLink), never the server."""
