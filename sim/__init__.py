"""Floor 4: the simulated world (crowd, mocap feed, MAVLink vehicle, scenarios, sweep)."""
