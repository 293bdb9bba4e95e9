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

from .model.params import PRESETS, ControllerParams, SocialParams


class ConfigError(ValueError):
    """A bad configuration value; the message starts with the dotted key."""


@dataclass(frozen=True)
class ZenohSection:
    endpoint: str = ""  # "" = ASFM_ZENOH_ENDPOINT or the built-in loopback default
    config_file: str = ""  # a full Zenoh JSON5 config replaces the embedded default


@dataclass(frozen=True)
class MavlinkSection:
    url: str = "udpin:127.0.0.1:14540"
    heartbeat_timeout_s: float = 3.0
    command_timeout_s: float = 1.0
    command_retries: int = 3
    vision_rate_hz: float = 50.0  # drone mocap pose → autopilot estimator; 0 disables


@dataclass(frozen=True)
class BodiesSection:
    human: str = "human"
    drone: str = "drone1"


@dataclass(frozen=True)
class ControlSection:
    rate_hz: float = 50.0
    # Wait this long past a tick deadline for a fresh frame; one mocap period (≥ 8.3 ms at
    # 120 Hz) makes every tick use a frame that arrived after its deadline.
    frame_grace_s: float = 0.010
    takeoff_height_m: float = 1.8
    takeoff_timeout_s: float = 20.0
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
    velocity_tau_s: float = 0.08  # low-pass time constant of the finite-difference velocity
    max_speed_mps: float = 15.0  # jumps faster than this are mocap glitches: dropped


@dataclass(frozen=True)
class PredictorSection:
    path: str = ""  # "" = the shipped default weights


@dataclass(frozen=True)
class DaemonConfig:
    site: str = "lab"
    drone: str = "drone1"
    zenoh: ZenohSection = field(default_factory=ZenohSection)
    mavlink: MavlinkSection = field(default_factory=MavlinkSection)
    bodies: BodiesSection = field(default_factory=BodiesSection)
    control: ControlSection = field(default_factory=ControlSection)
    supervisor: SupervisorSection = field(default_factory=SupervisorSection)
    tracker: TrackerSection = field(default_factory=TrackerSection)
    predictor: PredictorSection = field(default_factory=PredictorSection)
    model: ControllerParams = field(default_factory=ControllerParams)


def _convert(tp: Any, value: Any, key: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if tp is SocialParams and isinstance(value, str):
            if value not in PRESETS:
                raise ConfigError(f"{key}: unknown preset {value!r} (one of {', '.join(sorted(PRESETS))})")
            return PRESETS[value]
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a table, got {type(value).__name__}")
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
    obj = cls(**kwargs)
    _check_ranges(obj, prefix)
    return obj


_POSITIVE = {"rate_hz", "dt_s", "heartbeat_timeout_s", "command_timeout_s", "takeoff_height_m",
             "velocity_tau_s", "max_speed_mps", "human_timeout_s", "drone_timeout_s"}


_NONNEG_SUFFIXES = ("_s", "_m", "_hz", "_pct", "_mps", "_mps2", "_mps3", "_radps", "_gain")
_NONNEG = {"alpha", "beta", "gamma", "delta", "k", "A", "B", "lam", "k_h", "c_h"}


def _check_ranges(obj: Any, prefix: str) -> None:
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        key = f"{prefix}.{f.name}" if prefix else f.name
        if isinstance(v, float) and not isinstance(v, bool):
            if (f.name in _POSITIVE or f.name.endswith(("_timeout_s",))) and not v > 0:
                raise ConfigError(f"{key}: must be > 0, got {v}")
            if f.name.startswith("max_") and not v > 0:
                raise ConfigError(f"{key}: must be > 0 (inf disables the limit), got {v}")
            # Speeds, rates, gains and the force weights are magnitudes: a negative one turns
            # a repulsion into an attraction or the floor's escape towards the person.
            if (f.name.endswith(_NONNEG_SUFFIXES) or f.name in _NONNEG) and v < 0:
                raise ConfigError(f"{key}: must be ≥ 0, got {v}")
    if isinstance(obj, ControlSection) and obj.cpu_latency_us < -1:
        v = obj.cpu_latency_us
        raise ConfigError(f"{prefix}.cpu_latency_us: must be ≥ 0, or -1 for no request, got {v}")
    if isinstance(obj, DaemonConfig):
        from asfm.schemas.keys import Keys

        try:
            Keys(obj.site, obj.drone)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        if obj.supervisor.human_land_timeout_s < obj.supervisor.human_timeout_s:
            raise ConfigError("supervisor.human_land_timeout_s: must be ≥ supervisor.human_timeout_s")


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> DaemonConfig:
    """Read a TOML config (None: all defaults). ``overrides`` is merged on top (CLI flags)."""
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise ConfigError(f"config file {p} does not exist") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    if overrides:
        data = _merge(data, overrides)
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
