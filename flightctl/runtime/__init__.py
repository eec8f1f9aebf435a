"""The 50 Hz offboard runtime: flight control, telemetry, supervisor, flight record."""
