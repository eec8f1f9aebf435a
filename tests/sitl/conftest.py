"""Fixtures for the SITL tests: see sitl/pytest_plugin.py (``sitl_factory``, ``lockstep_sitl``)."""

from sitl.pytest_plugin import lockstep_sitl, sitl_factory  # noqa: F401
