"""Wire messages: every message that crosses Zenoh, as frozen msgspec Structs.

The schema is the code. Conventions every field follows:

- World frame ENU (x east, y north, z up), metres, seconds, radians.
- Quaternions are (x, y, z, w), the order NatNet and ROS use.
- ``stamp_s`` is the *source's* ``time.monotonic()`` (CLOCK_MONOTONIC, shared by every
  process on one host, so a receiver on the same machine can compute the age of a message).
- ``seq`` counts up by one per message from one source; receivers drop repeats and
  reorderings.
- ``schema`` is the wire-format version; a receiver rejects versions it does not know.

Messages are encoded as msgpack maps (field names on the wire) so that they stay
readable from any language and viewable as JSON; ``asfm schemas export DIR`` writes the
JSON Schema of each.
"""

from __future__ import annotations

from typing import Annotated, Literal

from msgspec import Meta, Struct

SCHEMA_VERSION = 1

Vec3 = tuple[float, float, float]
Vec2 = tuple[float, float]
Quat = tuple[float, float, float, float]
NonNeg = Annotated[float, Meta(ge=0)]
Seq = Annotated[int, Meta(ge=0)]

BodyKind = Literal["human", "pedestrian", "drone", "obstacle"]

SupervisorState = Literal["IDLE", "TAKEOFF", "FOLLOW", "HOLD", "LANDING", "LANDED", "FAILSAFE"]


class _Msg(Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Common header: schema version, source timestamp, sequence number."""

    schema: Annotated[int, Meta(ge=1)] = SCHEMA_VERSION
    seq: Seq = 0
    stamp_s: float = 0.0


# --------------------------------------------------------------------------- mocap


# Any obstacle dimension [m] is at most this: bounds out inf (and sums that overflow), which the
# controller's geometry would turn into a NaN command.
SHAPE_MAX_M = 1e4
_Length = Annotated[float, Meta(gt=0, le=SHAPE_MAX_M)]


class Cylinder(Struct, frozen=True, forbid_unknown_fields=True, tag="cylinder"):
    """Vertical cylinder standing on the floor (z = 0) with its axis through the body's x, y."""

    radius_m: _Length
    height_m: _Length = 3.0


class Box(Struct, frozen=True, forbid_unknown_fields=True, tag="box", omit_defaults=True):
    """Axis-aligned box centred on the body's x, y, from z = ``bottom_m`` to ``bottom_m`` + size z
    (0: standing on the floor; > 0: overhead, e.g. a shelf or a beam people walk under).
    :mod:`asfm.schemas.shapes` converts it to and from the model's [min xyz, max xyz] row."""

    size_m: tuple[_Length, _Length, _Length]
    bottom_m: Annotated[float, Meta(ge=0, le=SHAPE_MAX_M)] = 0.0


class Body(Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """One tracked rigid body in one capture frame."""

    name: Annotated[str, Meta(min_length=1, max_length=64)]
    kind: BodyKind
    position: Vec3
    orientation: Quat = (0.0, 0.0, 0.0, 1.0)
    valid: bool = True
    # Geometry of an obstacle; people are vertical segments whose height the daemon config holds.
    shape: Cylinder | Box | None = None


class MocapFrame(_Msg, frozen=True, kw_only=True):
    """All bodies seen in one motion-capture frame (positions already in ENU)."""

    source: str = "unknown"
    bodies: list[Body] = []


# --------------------------------------------------------------------------- control


class Setpoint(Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """The command sent to the vehicle: ENU velocity [m/s], one yaw channel (angle or rate) and
    the acceleration feed-forward sent with it [m/s²] (None: none)."""

    velocity: Vec3
    yaw_rad: float | None = None
    yaw_rate_radps: float | None = None
    acceleration: Vec3 | None = None


class Forces(Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """ASFM force components, accelerations in m/s² (unit mass), ENU.

    ``total`` is the weighted sum α·goal_pred + β·goal + γ·people + δ·obstacles + height
    (the components are reported unweighted); ``filtered`` is the total after the low-pass.
    """

    goal: Vec3
    goal_pred: Vec3
    people: Vec3
    obstacles: Vec3
    height: Vec3
    total: Vec3
    filtered: Vec3


class Prediction(_Msg, frozen=True, kw_only=True):
    """Forecast of the accompanied human's horizontal path, one point per ``dt_s``."""

    dt_s: Annotated[float, Meta(gt=0)]
    points: list[Vec2]
    model: str = ""


class Transition(_Msg, frozen=True, kw_only=True):
    """One supervisor state change, with the reason it happened."""

    from_state: SupervisorState
    to_state: SupervisorState
    reason: str


class Neighbour(Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Another drone of the site as this daemon flies with it (``asfm.daemon.tracker``, "Other
    drones"): in ``Telemetry.drones`` and ``DaemonStatus.drones``, one per drone, sorted by name."""

    name: str  # its drone name (its mocap body's name if it is not in drones.names)
    rank: int = -1  # index in the site's sorted drone names (-1: not listed)
    present: bool = False  # in this tick's scene: seen by the mocap, or held where it was last seen
    distance_m: float | None = None  # centre distance from this drone [m] (None: not present)
    sharing: bool = False  # its setpoint is fresh: it takes half of every pair correction
    telemetry_age_s: float | None = None  # since its last telemetry with a setpoint [s] (None: never)
    margin_m: float = 0.0  # added to the pair's separation (it does not share, in the air) [m]
    vanished: bool = False  # gone from the mocap while flying: avoided at its last pose
    state: SupervisorState | None = None  # its daemon's state, from its last telemetry


class Telemetry(_Msg, frozen=True, kw_only=True):
    """Published once per control tick."""

    state: SupervisorState
    reason: str = ""
    frame_seq: int = -1
    forces: Forces | None = None
    prediction: Prediction | None = None
    setpoint_raw: Vec3 | None = None  # model velocity before shaping
    setpoint: Setpoint | None = None  # what was sent (None when nothing was sent)
    drone_position: Vec3 | None = None
    drone_velocity: Vec3 | None = None
    human_position: Vec3 | None = None
    companion_point: Vec3 | None = None
    companion_point_pred: Vec3 | None = None
    distance_human_m: float | None = None
    distance_companion_m: float | None = None
    nearest_person_m: float | None = None
    tick_rate_hz: float = 0.0
    setpoint_rate_hz: float = 0.0
    latency_ms: float | None = None  # mocap frame stamp to setpoint hand-off
    mocap_age_ms: float | None = None
    # shaping/safety overrides active this tick: approach, separation_floor, geofence, drone_limit
    # (a pair envelope or hard limit cut the command), drone_escape (inside a separation or a wash)
    guards: list[str] = []
    counters: dict[str, int] = {}
    nearest_drone_m: float | None = None  # centre distance to the nearest present other drone [m]
    drones: list[Neighbour] = []  # the other drones of the site (none: alone)
    # the drone whose daemon sent this, with other drones on the site ("" alone): a daemon uses a
    # neighbour's telemetry only when this names the drone of the key it came on (daemon/tracker.py)
    source: Annotated[str, Meta(max_length=64)] = ""


class VehicleState(_Msg, frozen=True, kw_only=True):
    """What the MAVLink driver knows of the vehicle, converted to ENU."""

    connected: bool = False
    autopilot: Literal["px4", "ardupilot", "unknown"] = "unknown"
    mode: str = ""
    armed: bool = False
    landed_state: Literal["unknown", "on_ground", "in_air", "takeoff", "landing"] = "unknown"
    guided: bool = False  # in OFFBOARD (PX4) / GUIDED (ArduCopter)
    position: Vec3 | None = None
    velocity: Vec3 | None = None
    attitude_rpy: Vec3 | None = None
    battery_v: float | None = None
    battery_pct: float | None = None
    heartbeat_age_s: float | None = None
    statustext: list[str] = []


class FailsafeParam(Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """One autopilot parameter that decides the vehicle's own link-loss failsafe, as the driver read it
    (``asfm.drivers.mavlink.params``: names, values and meanings from the autopilots' parameter docs)."""

    value: int | float | None = None  # as the autopilot holds it; None: not read (absent, or no answer)
    meaning: str = ""  # what that value does
    wanted: int | float | None = None  # what vehicle.enforce_failsafe sets; None: only reported
    error: str = ""  # why it could not be read or set ("" = fine)


class VehicleFailsafe(Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """What the vehicle does on its own when our link goes silent: the parameters that decide it
    (ArduCopter GUID_TIMEOUT, FS_GCS_ENABLE, FS_GCS_TIMEOUT, FS_OPTIONS; PX4 COM_OF_LOSS_T,
    COM_OBL_RC_ACT, COM_OBL_ACT), read at every (re)connection and reboot."""

    autopilot: str = "unknown"
    enforce: bool = False  # vehicle.enforce_failsafe: the driver sets them and checks them back
    checked: bool = False  # read since the last (re)connection
    holds: bool = False  # enforce: every wanted value is set and checked back
    problem: str = ""  # what does not hold, naming the parameter (take-off is refused meanwhile)
    summary: str = ""  # one line: what the vehicle does when our link goes silent
    params: dict[str, FailsafeParam] = {}


class DaemonStatus(_Msg, frozen=True, kw_only=True):
    """Answer to a status query; also what ``asfm ctl status`` prints."""

    site: str
    drone: str
    state: SupervisorState
    reason: str = ""
    state_since_s: float = 0.0
    uptime_s: NonNeg = 0.0
    vehicle_connected: bool = False
    human_seen: bool = False
    drone_seen: bool = False
    cpu_latency: str = ""  # the PM QoS request: "off", "held: ≤ N µs" or "not held: <why>"
    counters: dict[str, int] = {}
    instance: str = ""  # the daemon's ASFM_INSTANCE (the demo's nonce: it talks only to its own daemon)
    vehicle_failsafe: VehicleFailsafe | None = None  # the vehicle's own link-loss failsafe (None: no driver)
    nearest_drone_m: float | None = None  # centre distance to the nearest present other drone [m]
    drone_guards: list[str] = []  # the drone guards active on the last tick (drone_limit, drone_escape)
    drones: list[Neighbour] = []  # the other drones of the site (none: alone)


ControlCommand = Literal["takeoff", "follow", "hold", "land", "resume", "status"]


class ControlRequest(_Msg, frozen=True, kw_only=True):
    """Operator command, sent as the payload of a query on ``control/<operator>``.

    ``operator`` is what the sender says of itself: informational only. The daemon records
    the operator named by the key, which a hardened site's access control binds to the
    session's certificate (``schemas/keys.py``, ``deploy/zenoh/README.md``).

    Unlike the other messages, ``stamp_s`` is the sender's wall clock (``time.time()``, UNIX
    seconds): an operator's request crosses hosts, and the wall clock (NTP) is the one they
    share. ``seq`` increases with every request of one operator, across processes (``asfm ctl``
    sends ``time.time_ns()``). The daemon refuses a request stamped outside
    ``supervisor.request_window_s`` or whose ``seq`` is not after that operator's last: a
    captured request cannot be replayed."""

    command: ControlCommand
    operator: str = ""


class ControlReply(_Msg, frozen=True, kw_only=True):
    ok: bool
    state: SupervisorState
    message: str = ""
    operator: str = ""  # the operator the daemon recorded the command under ("" = none named)


# Fields a message gained after its first release, by message: left off the wire while they hold
# their defaults (asfm.schemas.codec.encode), so that a receiver of the earlier release, which
# forbids unknown fields, still decodes every message that does not use them (a daemon without
# other drones sends what it sent before they came).
ADDED_FIELDS: dict[str, tuple[str, ...]] = {
    "Telemetry": ("nearest_drone_m", "drones", "source"),
    "DaemonStatus": ("nearest_drone_m", "drone_guards", "drones"),
}

MESSAGES: tuple[type[Struct], ...] = (
    MocapFrame,
    Setpoint,
    Forces,
    Prediction,
    Transition,
    Telemetry,
    VehicleState,
    DaemonStatus,
    ControlRequest,
    ControlReply,
)

__all__ = [
    "ADDED_FIELDS",
    "SCHEMA_VERSION",
    "MESSAGES",
    "Body",
    "Box",
    "BodyKind",
    "ControlCommand",
    "ControlReply",
    "ControlRequest",
    "Cylinder",
    "DaemonStatus",
    "FailsafeParam",
    "Forces",
    "MocapFrame",
    "Neighbour",
    "Prediction",
    "Setpoint",
    "SupervisorState",
    "Telemetry",
    "Transition",
    "VehicleFailsafe",
    "VehicleState",
]
