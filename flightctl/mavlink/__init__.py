"""MAVLink for the companion computer: a pure codec and the links that own the sockets."""
