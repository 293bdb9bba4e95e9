"""What the driver reports: typed vehicle events and command errors.

Each :class:`VehicleEvent` has one :class:`EventKind`; the kinds are a closed set, so a reader
matches on them (``match ev.kind: case EventKind.LINK_LOST: …``). ``EventKind`` is a ``StrEnum``:
a kind also compares equal to its string value (``ev.kind == "link_lost"``).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from .link import mavutil


class EventKind(StrEnum):
    """What happened; the :class:`VehicleEvent` fields each kind fills are named per member."""

    CONNECTED = "connected"  # the first HEARTBEAT: autopilot, mode
    LINK_LOST = "link_lost"  # heartbeats stopped or the transport closed: autopilot, mode (the last)
    LINK_RESTORED = "link_restored"  # heartbeats again after a loss: autopilot, mode
    REBOOTED = "rebooted"  # time_boot_ms went back: mode, armed, previous_boot_ms, boot_ms
    MODE_CHANGED = "mode_changed"  # mode, previous_mode, pilot_takeover
    ARMED_CHANGED = "armed_changed"  # armed, mode
    STATUSTEXT = "statustext"  # text, severity


@dataclass(frozen=True, slots=True)
class VehicleEvent:
    """Something the runtime may want to react to, delivered on the asyncio loop."""

    kind: EventKind
    stamp_s: float  # time.monotonic() when the driver saw it
    autopilot: str = ""
    mode: str = ""
    previous_mode: str = ""
    # The vehicle left OFFBOARD/GUIDED not at our request (pilot switch or autopilot failsafe).
    pilot_takeover: bool = False
    armed: bool | None = None
    text: str = ""
    severity: int | None = None  # MAV_SEVERITY: 0 emergency … 7 debug
    # "rebooted": the boot time before and after (ms on the autopilot's clock).
    previous_boot_ms: int | None = None
    boot_ms: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", EventKind(self.kind))  # ValueError names an unknown kind


class CommandError(Exception):
    """A command the autopilot refused, or never acknowledged, or the driver would not send.

    ``result`` is the MAV_RESULT name (``"MAV_RESULT_DENIED"`` …) with ``code`` its number, or
    ``"timeout"`` / ``"not_connected"`` / ``"no_setpoint_stream"`` with ``code`` None.
    """

    def __init__(self, command: str, result: str, code: int | None = None, detail: str = "") -> None:
        self.command = command
        self.result = result
        self.code = code
        self.detail = detail
        msg = f"{command} failed: {result}" + (f" ({code})" if code is not None else "")
        super().__init__(msg + (f": {detail}" if detail else ""))


def command_name(command: int) -> str:
    """``MAV_CMD_NAV_TAKEOFF`` → ``"NAV_TAKEOFF"``; ``COMMAND_<n>`` for a number pymavlink lacks."""
    entry = mavutil.mavlink.enums["MAV_CMD"].get(command)
    return entry.name.removeprefix("MAV_CMD_") if entry is not None else f"COMMAND_{command}"


def result_name(result: int) -> str:
    entry = mavutil.mavlink.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"MAV_RESULT_{result}"


__all__ = ["CommandError", "EventKind", "VehicleEvent", "command_name", "result_name"]
