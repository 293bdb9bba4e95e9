"""Zenoh key expressions: built here and nowhere else.

Scheme (``<site>`` is the capture space, ``<drone>`` the vehicle's name; both are single
key chunks of ``[A-Za-z0-9_-]``):

==========================================  =============  ==================================
key                                         kind           payload
==========================================  =============  ==================================
``asfm/<site>/mocap/frame``                 pub/sub        :class:`MocapFrame`
``asfm/<site>/<drone>/telemetry``           pub/sub        :class:`Telemetry` (every tick)
``asfm/<site>/<drone>/vehicle``             pub/sub        :class:`VehicleState`
``asfm/<site>/<drone>/events``              pub/sub        :class:`Transition`
``asfm/<site>/<drone>/status``              queryable      :class:`DaemonStatus`
``asfm/<site>/<drone>/control``             queryable      :class:`ControlRequest` → ``ControlReply``
``asfm/<site>/sim/truth``                   pub/sub        :class:`MocapFrame` (the simulator's
                                                           noiseless world, incl. the vehicle)
==========================================  =============  ==================================
"""

from __future__ import annotations

import re
from dataclasses import dataclass

_CHUNK = re.compile(r"^[A-Za-z0-9_-]+\Z")  # \Z: "$" would let a trailing newline through

ROOT = "asfm"


def _check(name: str, value: str) -> str:
    if not _CHUNK.match(value):
        raise ValueError(f"{name} {value!r} must be one key chunk of letters, digits, '_' or '-'")
    return value


@dataclass(frozen=True)
class Keys:
    """Every key of one site and one drone."""

    site: str = "lab"
    drone: str = "drone1"

    def __post_init__(self) -> None:
        _check("site", self.site)
        _check("drone", self.drone)

    @property
    def mocap(self) -> str:
        return f"{ROOT}/{self.site}/mocap/frame"

    @property
    def sim_truth(self) -> str:
        return f"{ROOT}/{self.site}/sim/truth"

    def _drone(self, leaf: str) -> str:
        return f"{ROOT}/{self.site}/{self.drone}/{leaf}"

    @property
    def telemetry(self) -> str:
        return self._drone("telemetry")

    @property
    def vehicle(self) -> str:
        return self._drone("vehicle")

    @property
    def events(self) -> str:
        return self._drone("events")

    @property
    def status(self) -> str:
        return self._drone("status")

    @property
    def control(self) -> str:
        return self._drone("control")

    @property
    def all_drones_telemetry(self) -> str:
        return f"{ROOT}/{self.site}/*/telemetry"
