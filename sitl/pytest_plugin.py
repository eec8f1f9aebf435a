"""Pytest fixtures for tests that fly the SITL (importable from any conftest).

Use in a conftest.py::

    from sitl.pytest_plugin import sitl_factory, lockstep_sitl  # noqa: F401

* ``sitl_factory(**kw) -> SitlProcess``: start SITL subprocesses on free ports; all are stopped
  (SIGTERM, then SIGKILL) at teardown. ``kw``: ``speed`` ("max" or a float), ``lockstep``,
  ``gcs``, ``extra_args`` (CLI flags, e.g. ``["--payload-at", "0"]``), ``instance``, ``seed``,
  ``lockstep_timeout_s``. The returned object has ``pymavlink_url``, ``mavsdk_url``,
  ``client_port`` (where the SITL sends; the client binds it), ``sitl_port``,
  ``gcs_client_port`` and ``system_id``.
* ``lockstep_sitl -> (SitlProcess, LockstepClient)``: one SITL at ``--speed max --lockstep``
  with a connected reference client.
"""

from __future__ import annotations

import contextlib

import pytest

from .client import LockstepClient
from .runner import SitlProcess


@pytest.fixture
def sitl_factory():
    with contextlib.ExitStack() as stack:
        def start(**kw) -> SitlProcess:
            return stack.enter_context(SitlProcess(**kw))
        yield start


@pytest.fixture
def lockstep_sitl(sitl_factory):
    sitl = sitl_factory(speed="max", lockstep=True, gcs=False)
    with LockstepClient(sitl.client_port, sitl.system_id) as client:
        client.wait_connected()
        yield sitl, client
