"""flightctl on a real PX4 autopilot: the comparison against PX4's own velocity controller."""
