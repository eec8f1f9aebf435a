"""The runtime tests share the flight fixtures of tests/conftest.py (sitl_factory, fly) and its helpers."""

from ..conftest import REPO, SITL_GAINS, Flight, gcs_for, read_record  # noqa: F401 (re-exported for .conftest imports)
