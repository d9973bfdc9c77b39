"""A fake SITL: a team of kinematic multirotors that speak real MAVLink over UDP (PX4 port layout)."""
