"""MAVLink vehicle link: the only code that knows NED.

- ``frames``: the ENU <-> NED conversions (vectors, headings, quaternions, Euler angles).
- ``dialect``: what differs between PX4 and ArduCopter (modes, guided mode, take-off altitude).
- ``link``: the pymavlink connection in its own threads (GCS heartbeat, vehicle watchdog).
- ``vehicle``: the async-first driver, ``Vehicle``, one part per concern (as MAVSDK has one plugin
  each): ``telemetry`` (the typed state, the vehicle's pose, typed events), ``action`` (arm,
  take-off, land, modes), ``offboard`` (setpoints and the guided mode with PX4's stream rule),
  ``mocap`` (vision poses, EKF origin); under them ``command`` (COMMAND_LONG + ACK) and ``core``.
- ``events``: ``VehicleEvent`` with its ``EventKind``, and ``CommandError``.
- ``local_frame``: ``LocalFrame`` (the vehicle's local frame in the site's ENU), ``VehiclePose``.

Submodules are imported explicitly (``from asfm.drivers.mavlink.vehicle import Vehicle``, which
re-exports the names above) so that ``frames`` and ``local_frame`` stay importable without loading
pymavlink.
"""
