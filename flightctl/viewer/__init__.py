"""The operator's view of a flight: its topics (pure), the thread that publishes them to a Foxglove
WebSocket server and to ``flight.mcap``, and the reader that turns ``flight.mcap`` back into the
flight record's rows (``report`` and ``identify`` read either file)."""
