"""The viewer tests fly the SITL once per module where they can (tests/viewer/test_foxglove_sitl.py)."""
