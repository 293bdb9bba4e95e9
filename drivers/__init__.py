"""Floor 2: adapters to the outside world (MAVLink, mocap bridges). Never imports the daemon."""
