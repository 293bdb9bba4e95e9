"""What differs between PX4 and ArduCopter, as data: mode numbers, the guided mode, take-off altitude.

Every number comes from pymavlink (``mavutil.PX4_CUSTOM_*``, the ardupilotmega dialect's
``COPTER_MODE`` enum), except PX4's PRECLAND sub mode, which pymavlink lacks.

Sources:
- PX4 custom modes: ``px4_custom_mode.h`` — the 32-bit custom_mode holds
  ``main_mode << 16 | sub_mode << 24``; OFFBOARD and the AUTO sub modes TAKEOFF, LOITER,
  MISSION, RTL, LAND. PX4 user guide, "Offboard mode": OFFBOARD is accepted only after a setpoint
  stream (the "proof of life") has run at > 2 Hz for > 1 s (:attr:`Dialect.guided_stream_s`,
  :attr:`Dialect.guided_stream_min_rate_hz`); NAV_TAKEOFF param 7 is an AMSL altitude (NaN: default).
- ArduCopter flight modes (``mode.h``, the COPTER_MODE enum): GUIDED, LOITER, LAND …; NAV_TAKEOFF
  param 7 in GUIDED is metres above home; velocity commands stop after GUID_TIMEOUT (3 s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from .link import mavutil

MAV_AUTOPILOT_ARDUPILOTMEGA = mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA  # 3
MAV_AUTOPILOT_PX4 = mavutil.mavlink.MAV_AUTOPILOT_PX4  # 12
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED  # 1
MAV_MODE_FLAG_SAFETY_ARMED = mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED  # 128
PX4_MAIN_MODE_AUTO = mavutil.PX4_CUSTOM_MAIN_MODE_AUTO

def _named(prefix: str, values: dict[str, int]) -> dict[int, str]:
    """number -> name for the constants ``prefix + NAME`` (the name without the prefix)."""
    return {v: k.removeprefix(prefix) for k, v in values.items() if k.startswith(prefix)}


_MAVUTIL_CONSTANTS = {k: v for k, v in vars(mavutil).items() if isinstance(v, int)}
# PX4 main modes and AUTO sub modes, from pymavlink's copies of px4_custom_mode.h.
PX4_MAIN_MODES: dict[int, str] = _named("PX4_CUSTOM_MAIN_MODE_", _MAVUTIL_CONSTANTS)
PX4_AUTO_SUB_MODES: dict[int, str] = _named("PX4_CUSTOM_SUB_MODE_AUTO_", _MAVUTIL_CONSTANTS)
# PX4's AUTO_PRECLAND sub mode (px4_custom_mode.h), which pymavlink does not define.
PX4_AUTO_SUB_MODES.setdefault(9, "PRECLAND")

# ArduCopter flight modes: the ardupilotmega dialect's COPTER_MODE enum.
ARDUCOPTER_MODES: dict[int, str] = {
    number: entry.name.removeprefix("COPTER_MODE_")
    for number, entry in mavutil.mavlink.enums["COPTER_MODE"].items()
    if not entry.name.endswith("_ENUM_END")
}


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """PX4 custom_mode word: main mode in bits 16–23, sub mode in bits 24–31."""
    return (main_mode & 0xFF) << 16 | (sub_mode & 0xFF) << 24


def px4_split(custom_mode: int) -> tuple[int, int]:
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


@dataclass(frozen=True)
class Dialect:
    """One autopilot family: its name, modes and conventions."""

    name: str  # "px4" | "ardupilot"
    autopilot_id: int
    guided_mode: str  # the mode in which the autopilot follows our setpoints
    land_mode: str
    hold_mode: str
    takeoff_mode: str  # the mode NAV_TAKEOFF switches to ("" if it does not switch)
    takeoff_altitude_amsl: bool  # NAV_TAKEOFF param 7 is AMSL (PX4) or relative to home (ArduCopter)
    # The guided mode is accepted only after setpoints have streamed this long [s] (0: no such
    # rule), with no gap longer than 1 / guided_stream_min_rate_hz [Hz] (PX4: > 1 s at > 2 Hz).
    guided_stream_s: float
    guided_stream_min_rate_hz: float
    guided_timeout_s: float | None  # the autopilot stops a velocity command this long after it (ArduCopter)
    modes: dict[str, int] = field(default_factory=dict)  # name -> custom_mode

    def mode_name(self, custom_mode: int) -> str:
        """Name of a HEARTBEAT custom_mode, or ``MODE_<n>`` if unknown."""
        for name, value in self.modes.items():
            if value == custom_mode:
                return name
        if self.name == "px4":
            main, sub = px4_split(custom_mode)
            m = PX4_MAIN_MODES.get(main, f"MAIN{main}")
            return f"{m}.{PX4_AUTO_SUB_MODES.get(sub, f'SUB{sub}')}" if main == PX4_MAIN_MODE_AUTO else m
        return f"MODE_{custom_mode}"

    def custom_mode(self, name: str) -> int:
        """custom_mode for a mode name; raises ValueError naming the known modes."""
        try:
            return self.modes[name.upper()]
        except KeyError:
            raise ValueError(
                f"unknown {self.name} mode {name!r}; known: {', '.join(sorted(self.modes))}"
            ) from None

    def set_mode_params(self, name: str) -> tuple[float, float, float]:
        """MAV_CMD_DO_SET_MODE params 1–3 (base mode flag, custom main mode, custom sub mode)."""
        cm = self.custom_mode(name)
        if self.name == "px4":
            main, sub = px4_split(cm)
            return float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub)
        return float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(cm), 0.0

    @property
    def needs_stream_before_guided(self) -> bool:
        return self.guided_stream_s > 0

    def is_guided(self, mode: str) -> bool:
        return mode == self.guided_mode

    def takeoff_param7(self, height_m: float, home_amsl_m: float | None) -> float:
        """NAV_TAKEOFF param 7 for a height above the take-off point.

        ArduCopter: the height itself (metres above home). PX4: home AMSL + height; NaN
        (PX4's MIS_TAKEOFF_ALT default) when the home altitude is unknown.
        """
        if not self.takeoff_altitude_amsl:
            return float(height_m)
        if home_amsl_m is None or not math.isfinite(home_amsl_m):
            return math.nan
        return float(home_amsl_m + height_m)


def _px4_modes() -> dict[str, int]:
    auto = PX4_MAIN_MODE_AUTO
    modes = {name: px4_custom_mode(main) for main, name in PX4_MAIN_MODES.items() if main != auto}
    modes.update({f"AUTO.{name}": px4_custom_mode(auto, sub) for sub, name in PX4_AUTO_SUB_MODES.items()})
    return modes


PX4 = Dialect(
    name="px4",
    autopilot_id=MAV_AUTOPILOT_PX4,
    guided_mode="OFFBOARD",
    land_mode="AUTO.LAND",
    hold_mode="AUTO.LOITER",
    takeoff_mode="AUTO.TAKEOFF",
    takeoff_altitude_amsl=True,
    guided_stream_s=1.0,
    guided_stream_min_rate_hz=2.0,
    guided_timeout_s=None,
    modes=_px4_modes(),
)

ARDUCOPTER = Dialect(
    name="ardupilot",
    autopilot_id=MAV_AUTOPILOT_ARDUPILOTMEGA,
    guided_mode="GUIDED",
    land_mode="LAND",
    hold_mode="LOITER",
    takeoff_mode="",
    takeoff_altitude_amsl=False,
    guided_stream_s=0.0,
    guided_stream_min_rate_hz=0.0,
    guided_timeout_s=3.0,
    modes={name: number for number, name in ARDUCOPTER_MODES.items()},
)

DIALECTS: dict[str, Dialect] = {"px4": PX4, "ardupilot": ARDUCOPTER}


def detect(autopilot_id: int) -> Dialect | None:
    """The dialect of a HEARTBEAT ``autopilot`` field, or None for anything else."""
    if autopilot_id == MAV_AUTOPILOT_PX4:
        return PX4
    if autopilot_id == MAV_AUTOPILOT_ARDUPILOTMEGA:
        return ARDUCOPTER
    return None


__all__ = [
    "ARDUCOPTER",
    "ARDUCOPTER_MODES",
    "DIALECTS",
    "Dialect",
    "PX4",
    "PX4_AUTO_SUB_MODES",
    "PX4_MAIN_MODES",
    "detect",
    "px4_custom_mode",
    "px4_split",
]
