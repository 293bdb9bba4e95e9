"""Daemon configuration: a TOML file → frozen dataclasses, every error naming its key.

``asfm run --config FILE``; ``deploy/asfm.toml`` is the documented example. Every key is
optional; the defaults are the embedded demo setup (Zenoh peer on loopback, simulated
vehicle on UDP loopback). Unknown keys are errors (a typo must not silently keep a default).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from asfm.schemas import defaults

from .model.params import PRESETS, WEIGHT_SETS, AnticipationParams, ControllerParams, SocialParams
from .model.response import RESPONSES, VehicleResponse


class ConfigError(ValueError):
    """A bad configuration value; the message starts with the dotted key.

    It is always one line: a control character a value carries into the message (a path
    with a newline in it) is shown escaped, as ``repr`` would show it.
    """

    def __init__(self, message: str) -> None:
        super().__init__("".join(c if c.isprintable() else repr(c)[1:-1] for c in str(message)))


@dataclass(frozen=True)
class ZenohSection:
    endpoint: str = ""  # "" = ASFM_ZENOH_ENDPOINT or the built-in loopback default
    config_file: str = ""  # a full Zenoh JSON5 config replaces the embedded default


@dataclass(frozen=True)
class MavlinkSection:
    url: str = defaults.MAVLINK_URL
    heartbeat_timeout_s: float = 3.0
    command_timeout_s: float = 1.0
    command_retries: int = 3
    vision_rate_hz: float = 50.0  # drone mocap pose → autopilot estimator; 0 disables
    # Where the drone's pose comes from: "mocap" (the body bodies.drone) or "vehicle" (its own
    # LOCAL_POSITION_NED: GPS, its own VIO, SITL), placed in the site's ENU by the local frame:
    # p_site = local_origin_enu + Rz(local_yaw_rad)·p_local (deploy/AUTOPILOT.md).
    drone_pose: str = "mocap"
    local_origin_enu: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m
    local_yaw_rad: float = 0.0  # site east → the vehicle's local east, counter-clockwise, −π…π
    pose_rate_hz: float = 50.0  # LOCAL_POSITION_NED + ATTITUDE asked for with drone_pose = "vehicle"
    # SET_GPS_GLOBAL_ORIGIN (latitude °, longitude °, altitude m AMSL) on every connection, so an
    # EKF fed only vision poses has an origin (ArduPilot needs one); off by default.
    set_ekf_origin: bool = False
    ekf_origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # SYS_STATUS, ATTITUDE, LOCAL_POSITION_NED, … asked of the autopilot at this rate on every
    # (re)connection [Hz], 0.5–500 (ArduPilot sends them only when asked).
    stream_rate_hz: float = 20.0
    # PX4 takes OFFBOARD after > 1 s of setpoints at > 2 Hz (the driver's rule); the driver streams
    # this much longer before asking [s], 0–5: what the link may delay its first setpoint by.
    offboard_stream_margin_s: float = 0.3


@dataclass(frozen=True)
class BodiesSection:
    human: str = "human"
    drone: str = defaults.DRONE


@dataclass(frozen=True)
class ControlSection:
    rate_hz: float = 50.0
    # Wait this long past a tick deadline for a fresh frame; one mocap period (≥ 8.3 ms at
    # 120 Hz) makes every tick use a frame that arrived after its deadline.
    frame_grace_s: float = 0.010
    takeoff_height_m: float = 1.8
    takeoff_timeout_s: float = 20.0
    # Take-off is done once the drone is this fraction of takeoff_height_m up, within (0, 1].
    takeoff_reached_fraction: float = 0.9
    # Landed state unknown (no EXTENDED_SYS_STATE): an armed drone higher than this is in the air
    # [m], > 0 and below takeoff_height_m.
    in_air_height_m: float = 0.3
    land_timeout_s: float = 30.0
    telemetry: bool = True
    # ≥ 0: hold a PM QoS request for at most this CPU wake-up latency [µs] while running
    # (asfm.daemon.cpu_latency; the deployed config asks for 0); -1: leave the CPUs alone.
    cpu_latency_us: int = -1


@dataclass(frozen=True)
class SupervisorSection:
    human_timeout_s: float = 0.5  # human unseen this long → HOLD
    human_land_timeout_s: float = 5.0  # … this long → LANDING
    drone_timeout_s: float = 0.3
    drone_land_timeout_s: float = 2.0
    battery_land_pct: float = 20.0
    auto_takeoff: bool = False  # take off as soon as human, drone and vehicle are seen


@dataclass(frozen=True)
class TrackerSection:
    """Mocap input: velocity filter and the per-source trust rules (asfm.daemon.tracker)."""

    velocity_tau_s: float = 0.08  # low-pass time constant of the finite-difference velocity
    max_speed_mps: float = 15.0  # jumps faster than this are mocap glitches: dropped
    # "shared": stamps are this host's time.monotonic() (sources on this machine, the wire
    # convention); "per_source": a source on another host, its clock offset learned.
    clock: str = "shared"
    max_stamp_offset_s: float = 0.5  # |receive − stamp| (minus the learned offset) beyond: dropped
    max_seq_jump: int = 10_000  # a sequence this far ahead of its source's is suspect (1–10⁹)
    resync_frames: int = 3  # consistent suspect frames in a row that re-lock a source (1–100)
    max_position_m: float = 1000.0  # a coordinate beyond this is implausible: body left out
    # A drone in the air whose mocap pose stays bit-identical this long is a frozen feed:
    # its pose counts as stale from then on (real mocap always has noise). 0 disables.
    frozen_after_s: float = 0.5


@dataclass(frozen=True)
class PredictorSection:
    path: str = ""  # "" = the shipped default weights


@dataclass(frozen=True)
class FoxgloveSection:
    """The daemon serving its own Foxglove live view (asfm.drivers.foxglove_view, daemon/sinks.py)."""

    enabled: bool = False
    host: str = "127.0.0.1"  # loopback: open it up (e.g. "0.0.0.0") only on a trusted network
    port: int = 8765  # 0–65535; 0 = any free port (logged)
    scene_rate_hz: float = 20.0  # 3D scene updates per second, 1–100 (plot channels get every tick)

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ConfigError(f"foxglove.port: must be within 0–65535, got {self.port}")
        if not 1.0 <= self.scene_rate_hz <= 100.0:
            raise ConfigError(f"foxglove.scene_rate_hz: must be within 1–100 Hz, got {self.scene_rate_hz:g}")


@dataclass(frozen=True)
class RecordSection:
    """The daemon recording its telemetry, events and vehicle state into rotated MCAP files."""

    dir: str = ""  # "" = off; files <dir>/asfm-<site>-<drone>-<UTC time>.mcap
    rotate_s: float = 600.0  # a new file after this long [s], > 0
    keep_files: int = 0  # keep at most this many files, the oldest removed first (0 = keep all)
    flush_s: float = 1.0  # chunks reach the disk at least this often [s], > 0 (what a crash loses)

    def __post_init__(self) -> None:
        for name in ("rotate_s", "flush_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"record.{name}: must be > 0, got {getattr(self, name)}")
        if self.keep_files < 0:
            raise ConfigError(f"record.keep_files: must be ≥ 0, got {self.keep_files}")


@dataclass(frozen=True)
class DaemonConfig:
    site: str = defaults.SITE
    drone: str = defaults.DRONE
    zenoh: ZenohSection = field(default_factory=ZenohSection)
    mavlink: MavlinkSection = field(default_factory=MavlinkSection)
    bodies: BodiesSection = field(default_factory=BodiesSection)
    control: ControlSection = field(default_factory=ControlSection)
    supervisor: SupervisorSection = field(default_factory=SupervisorSection)
    tracker: TrackerSection = field(default_factory=TrackerSection)
    predictor: PredictorSection = field(default_factory=PredictorSection)
    model: ControllerParams = field(default_factory=ControllerParams)
    foxglove: FoxgloveSection = field(default_factory=FoxgloveSection)
    record: RecordSection = field(default_factory=RecordSection)
    # A parameter file (what `asfm fit` writes): its [model] tables join this file's [model]; a
    # key set in both with different values is an error. Relative paths: from this file's folder.
    model_file: str = ""


def _convert(tp: Any, value: Any, key: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if tp is SocialParams and isinstance(value, str):
            if value not in PRESETS:
                raise ConfigError(f"{key}: unknown preset {value!r} (one of {', '.join(sorted(PRESETS))})")
            return PRESETS[value]
        if tp is VehicleResponse and isinstance(value, str):
            if value not in RESPONSES:
                raise ConfigError(f"{key}: unknown preset {value!r} (one of {', '.join(sorted(RESPONSES))})")
            return RESPONSES[value]
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a table, got {type(value).__name__}")
        if tp is ControllerParams and "weights" in value:
            value = _expand_weights(value, key)
        return build(tp, value, key)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        if math.isnan(value):
            raise ConfigError(f"{key}: NaN is not a value")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        if abs(value) > 2**53:
            raise ConfigError(f"{key}: {value} is out of range")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list) or len(value) != len(args):
            raise ConfigError(f"{key}: expected a list of {len(args)} numbers, got {value!r}")
        return tuple(_convert(a, v, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if origin in (types.UnionType, typing.Union):
        raise ConfigError(f"{key}: unsupported config type {tp}")  # none today; fail loudly
    raise ConfigError(f"{key}: unsupported config type {tp}")


def _expand_weights(table: dict[str, Any], key: str) -> dict[str, Any]:
    """A [model] table's ``weights = "NAME"`` (a set of WEIGHT_SETS) as the six keys it names;
    a weight also set on its own in the table wins (as a key after a preset)."""
    table = dict(table)
    name = table.pop("weights")
    if not isinstance(name, str) or name not in WEIGHT_SETS:
        raise ConfigError(f"{key}.weights: unknown weight set {name!r} (one of {', '.join(WEIGHT_SETS)})")
    w = WEIGHT_SETS[name]
    for k in ("alpha", "beta", "gamma", "delta"):
        table.setdefault(k, getattr(w, k))
    height = table.get("height", {})
    if isinstance(height, dict):  # anything else is the builder's error to name
        table["height"] = {"k_h": w.k_h, "c_h": w.c_h, **height}
    return table


def build(cls: type, data: dict[str, Any], prefix: str = "") -> Any:
    """Instantiate dataclass ``cls`` from a dict, recursively; errors name the dotted key."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    kwargs = {}
    for k, v in data.items():
        key = f"{prefix}.{k}" if prefix else k
        if k not in names:
            raise ConfigError(f"{key}: unknown key (expected one of: {', '.join(sorted(names))})")
        kwargs[k] = _convert(hints[k], v, key)
    required = [f.name for f in dataclasses.fields(cls)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    missing = [n for n in required if n not in kwargs]
    if missing:
        where = prefix or "config"
        raise ConfigError(f"{where}: missing {', '.join(missing)} (a table here needs all of: "
                          f"{', '.join(required)})")
    try:
        obj = cls(**kwargs)
    except ConfigError:
        raise
    except ValueError as exc:  # a model dataclass's own check (e.g. VehicleResponse)
        raise ConfigError(f"{prefix or 'config'}: {exc}") from None
    _check_ranges(obj, prefix)
    return obj


_POSITIVE = {"rate_hz", "dt_s", "heartbeat_timeout_s", "command_timeout_s", "takeoff_height_m",
             "velocity_tau_s", "max_speed_mps", "human_timeout_s", "drone_timeout_s"}


_NONNEG_SUFFIXES = ("_s", "_m", "_hz", "_pct", "_mps", "_mps2", "_mps3", "_radps", "_gain")
_NONNEG = {"alpha", "beta", "gamma", "delta", "k", "A", "B", "lam", "k_h", "c_h"}


# Keys where inf is a value: it disables a limit.
_INF_OK_PREFIXES = ("max_",)
_INF_OK = {"heading_rate_max_radps"}
# Bounded rates [Hz]: the control tick and the streams it drives must stay schedulable.
_RATE_MAX_HZ = {"rate_hz": 500.0, "vision_rate_hz": 500.0, "pose_rate_hz": 500.0}
DRONE_POSES = ("mocap", "vehicle")
_INT_RANGES = {"command_retries": (0, 100), "max_seq_jump": (1, 10**9), "resync_frames": (1, 100),
               "prediction_steps": (1, 1000)}
_MAVLINK_SCHEMES = ("udpin:", "udpout:", "udp:", "udpbcast:", "tcp:", "tcpin:")


def _check_ranges(obj: Any, prefix: str) -> None:
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        key = f"{prefix}.{f.name}" if prefix else f.name
        if isinstance(v, float) and not isinstance(v, bool):
            if math.isinf(v) and not (f.name.startswith(_INF_OK_PREFIXES) or f.name in _INF_OK):
                raise ConfigError(f"{key}: must be finite, got {v}")
            if (f.name in _POSITIVE or f.name.endswith(("_timeout_s",))) and not v > 0:
                raise ConfigError(f"{key}: must be > 0, got {v}")
            if f.name.startswith("max_") and not v > 0:
                raise ConfigError(f"{key}: must be > 0 (inf disables the limit), got {v}")
            # Speeds, rates, gains and the force weights are magnitudes: a negative one turns
            # a repulsion into an attraction or the floor's escape towards the person.
            if (f.name.endswith(_NONNEG_SUFFIXES) or f.name in _NONNEG) and v < 0:
                raise ConfigError(f"{key}: must be ≥ 0, got {v}")
            if f.name in _RATE_MAX_HZ and v > _RATE_MAX_HZ[f.name]:
                raise ConfigError(f"{key}: must be ≤ {_RATE_MAX_HZ[f.name]:g} Hz, got {v:g}")
            if f.name.endswith("_pct") and not 0 <= v <= 100:
                raise ConfigError(f"{key}: a percentage must be within 0–100, got {v:g}")
        elif isinstance(v, int) and not isinstance(v, bool) and f.name in _INT_RANGES:
            lo, hi = _INT_RANGES[f.name]
            if not lo <= v <= hi:
                raise ConfigError(f"{key}: must be within {lo}–{hi}, got {v}")
        elif isinstance(v, tuple):
            for i, x in enumerate(v):
                if isinstance(x, float) and not math.isfinite(x):
                    raise ConfigError(f"{key}[{i}]: must be finite, got {x}")
    if isinstance(obj, ControlSection):
        if obj.cpu_latency_us < -1:
            v = obj.cpu_latency_us
            raise ConfigError(f"{prefix}.cpu_latency_us: must be ≥ 0, or -1 for no request, got {v}")
        if not 0.0 < obj.takeoff_reached_fraction <= 1.0:
            raise ConfigError(f"{prefix}.takeoff_reached_fraction: must be within (0, 1], "
                              f"got {obj.takeoff_reached_fraction:g}")
        if not 0.0 < obj.in_air_height_m < obj.takeoff_height_m:
            raise ConfigError(f"{prefix}.in_air_height_m: must be > 0 and below takeoff_height_m "
                              f"({obj.takeoff_height_m:g} m), got {obj.in_air_height_m:g}")
        if not obj.frame_grace_s < 1.0 / obj.rate_hz:
            raise ConfigError(f"{prefix}.frame_grace_s: must be below one control period "
                              f"(1/rate_hz = {1000.0 / obj.rate_hz:.1f} ms), got {obj.frame_grace_s:g} s")
    if isinstance(obj, TrackerSection):
        from .tracker import CLOCKS

        if obj.clock not in CLOCKS:
            raise ConfigError(f"{prefix}.clock: must be one of {', '.join(CLOCKS)}, got {obj.clock!r}")
    if isinstance(obj, MavlinkSection):
        err = mavlink_url_error(obj.url)
        if err:
            raise ConfigError(f"{prefix}.url: {err}")
        if obj.drone_pose not in DRONE_POSES:
            raise ConfigError(f"{prefix}.drone_pose: must be one of {', '.join(DRONE_POSES)}, "
                              f"got {obj.drone_pose!r}")
        if not 0.5 <= obj.stream_rate_hz <= 500.0:
            raise ConfigError(f"{prefix}.stream_rate_hz: must be within 0.5–500 Hz, "
                              f"got {obj.stream_rate_hz:g}")
        if not obj.offboard_stream_margin_s <= 5.0:
            raise ConfigError(f"{prefix}.offboard_stream_margin_s: must be within 0–5 s, "
                              f"got {obj.offboard_stream_margin_s:g}")
        if not -math.pi <= obj.local_yaw_rad <= math.pi:
            raise ConfigError(f"{prefix}.local_yaw_rad: must be within −π…π, got {obj.local_yaw_rad:g}")
        lat, lon, _ = obj.ekf_origin
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            raise ConfigError(f"{prefix}.ekf_origin: latitude within ±90°, longitude within ±180°, "
                              f"got {lat:g}, {lon:g}")
    if isinstance(obj, AnticipationParams) and not 0.0 <= obj.lead_gain <= 1.0:
        raise ConfigError(f"{prefix}.lead_gain: must be within 0…1, got {obj.lead_gain:g}")
    if isinstance(obj, DaemonConfig):
        from asfm.schemas.keys import Keys

        for name in ("site", "drone"):
            try:
                Keys(**{name: getattr(obj, name)})
            except ValueError as exc:
                raise ConfigError(f"{name}: {exc}") from None
        if obj.supervisor.human_land_timeout_s < obj.supervisor.human_timeout_s:
            raise ConfigError("supervisor.human_land_timeout_s: must be ≥ supervisor.human_timeout_s")
        if obj.supervisor.drone_land_timeout_s < obj.supervisor.drone_timeout_s:
            raise ConfigError("supervisor.drone_land_timeout_s: must be ≥ supervisor.drone_timeout_s")
        if not obj.bodies.human or not obj.bodies.drone:
            raise ConfigError("bodies: the human and the drone both need a rigid-body name")
        if obj.bodies.human == obj.bodies.drone:
            raise ConfigError(f"bodies.drone: must differ from bodies.human (both {obj.bodies.human!r})")
        _check_fence(obj)


def _check_fence(cfg: DaemonConfig) -> None:
    """The geofence must be a box the companion geometry and the take-off fit inside."""
    g, m = cfg.model.guards, cfg.model
    lo, hi, margin = g.fence_min, g.fence_max, g.fence_margin_m
    for axis, name in enumerate("xyz"):
        if not lo[axis] < hi[axis]:
            raise ConfigError(f"model.guards.fence_min[{axis}]: must be below fence_max[{axis}] "
                              f"({name}: {lo[axis]:g} ≥ {hi[axis]:g})")
    need = 2.0 * (m.companion.distance_m + margin)
    for axis, name in enumerate("xy"):
        if hi[axis] - lo[axis] < need:
            raise ConfigError(f"model.guards.fence_max[{axis}]: the fence is {hi[axis] - lo[axis]:g} m wide "
                              f"in {name}; the companion point needs ≥ {need:g} m "
                              f"(2 × (companion.distance_m + fence_margin_m))")
    z_lo, z_hi = lo[2] + margin, hi[2] - margin
    h = cfg.control.takeoff_height_m
    if not z_lo <= h <= z_hi:
        raise ConfigError(f"control.takeoff_height_m: {h:g} m is outside the fence's usable heights "
                          f"{z_lo:g}–{z_hi:g} m (fence_min/max z with fence_margin_m)")
    hc = m.companion.height_m
    if not z_lo <= hc <= z_hi:
        raise ConfigError(f"model.companion.height_m: {hc:g} m is outside the fence's usable heights "
                          f"{z_lo:g}–{z_hi:g} m")


def mavlink_url_error(url: str) -> str:
    """'' for a MAVLink connection string pymavlink can open, else what is wrong with it.

    Forms: udpin:HOST:PORT, udpout:HOST:PORT, udp:…, udpbcast:…, tcp:HOST:PORT, tcpin:HOST:PORT,
    or a serial device with an optional baud rate (/dev/ttyUSB0,921600; COM3,57600).
    """
    if not url:
        return "empty"
    if url.startswith(_MAVLINK_SCHEMES):
        rest = url.split(":", 1)[1]
        host, sep, port = rest.rpartition(":")
        if not sep or not host or host.startswith("/"):
            return f"{url!r}: expected {url.split(':', 1)[0]}:HOST:PORT"
        if not port.isdigit() or not 1 <= int(port) <= 65535:
            return f"{url!r}: port {port!r} must be a number within 1–65535"
        return ""
    dev, _, baud = url.partition(",")
    if dev.startswith("/") or dev.upper().startswith("COM"):
        if baud and (not baud.isdigit() or int(baud) <= 0):
            return f"{url!r}: baud rate {baud!r} must be a positive whole number"
        return ""
    return (f"{url!r} is not a MAVLink connection string (udpin:HOST:PORT, udpout:HOST:PORT, "
            f"tcp:HOST:PORT, tcpin:HOST:PORT, or a serial device such as /dev/ttyUSB0,921600)")


def _read_toml(p: Path, label: str) -> dict[str, Any]:
    """The TOML table of file ``p``; any failure is one ConfigError, file errors led by ``label``
    (what the file is: "config file", "model_file:"), content errors by the file's path."""
    try:
        return tomllib.loads(p.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{label} {p} does not exist") from None
    except IsADirectoryError:
        raise ConfigError(f"{label} {p} is a directory") from None
    except PermissionError:
        raise ConfigError(f"{label} {p}: permission denied") from None
    except OSError as exc:  # a name too long, a device that fails to read, …
        raise ConfigError(f"{label} {p}: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not UTF-8 text (byte {exc.start}: {exc.reason})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    except ValueError as exc:  # a path with a NUL byte in it
        raise ConfigError(f"{label} {p}: {exc}") from None


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> DaemonConfig:
    """Read a TOML config (None: all defaults). ``overrides`` is merged on top (CLI flags)."""
    data: dict[str, Any] = {}
    if path is not None:
        data = _read_toml(Path(path), "config file")
    if overrides:
        data = _merge(data, overrides)
    data = _with_model_file(data, Path(path).parent if path is not None else Path.cwd())
    cfg = build(DaemonConfig, data)
    if abs(cfg.model.dt_s - 1.0 / cfg.control.rate_hz) > 1e-9:
        # One source of truth for the tick: the control rate sets the model's dt.
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, dt_s=1.0 / cfg.control.rate_hz))
    return cfg


def _merge(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


# -- parameter files (asfm fit) ----------------------------------------------------------------


def _as_table(obj: Any) -> Any:
    """A dataclass as the TOML table that builds it again (tuples as lists)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: _as_table(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [_as_table(v) for v in obj]
    return obj


def model_from_table(table: dict[str, Any], base: ControllerParams | None = None,
                     prefix: str = "model") -> ControllerParams:
    """ControllerParams from a ``[model]`` table applied on top of ``base`` (default: the
    defaults), through the config's own builder: a bad key or value is named."""
    if not isinstance(table, dict):
        raise ConfigError(f"{prefix}: expected a table, got {type(table).__name__}")
    if "weights" in table:
        table = _expand_weights(table, prefix)
    if base is None:
        return build(ControllerParams, table, prefix)
    return build(ControllerParams, _merge(_as_table(base), table), prefix)


def read_model_file(path: str | Path) -> dict[str, Any]:
    """The ``[model]`` table of a parameter file, checked by :func:`build` (errors name the file
    and the key). An ``[apf]`` table (the sweep's APF baseline) is allowed and not the daemon's
    business; any other top-level key is an error."""
    p = Path(path)
    data = _read_toml(p, "model_file:")
    extra = sorted(set(data) - {"model", "apf"})
    if extra:
        raise ConfigError(f"{p}: {extra[0]}: unknown key (a parameter file holds [model], and [apf] "
                          "for the sweep)")
    table = data.get("model", {})
    try:
        model_from_table(table)
    except ConfigError as exc:
        raise ConfigError(f"{p}: {exc}") from None
    return table


def _conflicts(a: dict[str, Any], b: dict[str, Any], prefix: str) -> list[tuple[str, Any, Any]]:
    out = []
    for k in a.keys() & b.keys():
        if isinstance(a[k], dict) and isinstance(b[k], dict):
            out += _conflicts(a[k], b[k], f"{prefix}.{k}")
        elif a[k] != b[k]:
            out.append((f"{prefix}.{k}", a[k], b[k]))
    return sorted(out)


def _with_model_file(data: dict[str, Any], base_dir: Path) -> dict[str, Any]:
    """``data`` with its ``model_file``'s [model] merged into its own [model] (see DaemonConfig)."""
    mf = data.get("model_file", "")
    if mf == "":
        return data
    if not isinstance(mf, str):
        raise ConfigError(f"model_file: expected a string (a path), got {mf!r}")
    try:
        p = Path(mf).expanduser()
    except RuntimeError as exc:  # ~user that does not exist
        raise ConfigError(f"model_file: {mf}: {exc}") from None
    p = p if p.is_absolute() else base_dir / p
    try:
        table = read_model_file(p)
    except ConfigError as exc:  # named by this file's key, like every other error here
        msg = str(exc)
        raise ConfigError(msg if msg.startswith("model_file") else f"model_file: {msg}") from None
    own = data.get("model", {})
    if not isinstance(own, dict):
        return data  # build() names the bad [model]
    clash = _conflicts(own, table, "model")
    if clash:
        key, here, there = clash[0]
        raise ConfigError(f"{key}: set to {here!r} here and to {there!r} in model_file {p}: keep one")
    return {**data, "model": _merge(table, own), "model_file": str(p)}
