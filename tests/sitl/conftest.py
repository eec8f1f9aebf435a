"""Fixtures for the SITL tests.

* ``sitl_factory(**kw)``: start SITLs (subprocesses on free ports; see sitl.runner.SitlProcess),
  all stopped at the end of the test. ``kw``: speed ("max" or a float), lockstep, gcs,
  extra_args (CLI flags), instance, seed.
* ``lockstep_sitl``: one SITL at --speed max --lockstep plus a connected
  :class:`sitl.client.LockstepClient` (yields ``(sitl, client)``).
"""

from __future__ import annotations

import contextlib

import pytest

from sitl.client import LockstepClient
from sitl.runner import SitlProcess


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
