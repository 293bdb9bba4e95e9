"""MAVLink vehicle link: the only code that knows NED.

- ``frames``: the ENU <-> NED conversions (vectors, headings, quaternions, Euler angles).
- ``dialect``: what differs between PX4 and ArduCopter (modes, guided mode, take-off altitude).
- ``link``: the pymavlink connection in its own threads (GCS heartbeat, vehicle watchdog).
- ``vehicle``: the async-first driver, ``Vehicle``, with ``CommandError`` and ``VehicleEvent``.

Submodules are imported explicitly (``from asfm.drivers.mavlink.vehicle import Vehicle``) so that
``frames`` stays importable without loading pymavlink.
"""
