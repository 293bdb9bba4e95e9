"""Wire schemas (schemas/): msgpack round trip, strict decoding, JSON Schema export, keys."""

from __future__ import annotations

import json
import math
import os

import jsonschema
import msgspec
import pytest

from asfm.cli.main import main
from asfm.schemas import (
    MESSAGES,
    SCHEMA_VERSION,
    Body,
    Box,
    ControlReply,
    ControlRequest,
    Cylinder,
    DaemonStatus,
    Forces,
    Keys,
    MocapFrame,
    Prediction,
    SchemaError,
    Setpoint,
    Telemetry,
    Transition,
    VehicleState,
    decode,
    encode,
)

FORCES = Forces(
    goal=(1.0, 0.5, 0.0), goal_pred=(1.2, 0.4, 0.0), people=(-0.3, 0.1, 0.05),
    obstacles=(0.0, -0.2, 0.0), height=(0.0, 0.0, 0.4), total=(0.9, 0.6, 0.45), filtered=(0.8, 0.5, 0.4),
)
PREDICTION = Prediction(seq=3, stamp_s=12.5, dt_s=0.4, points=[(1.0, 2.0), (1.4, 2.1)], model="dr5")
SETPOINT = Setpoint(velocity=(0.5, -0.25, 0.1), yaw_rad=1.2)

# One filled-in example of every wire message (optional fields set, nested types used).
SAMPLES = {
    MocapFrame: MocapFrame(
        seq=41, stamp_s=1234.5, source="natnet",
        bodies=[
            Body(name="alice", kind="human", position=(1.0, 2.0, 1.7), orientation=(0.0, 0.0, 0.38, 0.92)),
            Body(name="bob", kind="pedestrian", position=(3.0, -1.0, 1.75), valid=False),
            Body(name="cf1", kind="drone", position=(1.5, 3.2, 1.8)),
            Body(name="pillar", kind="obstacle", position=(5.0, 5.0, 0.0), shape=Cylinder(radius_m=0.3)),
            Body(name="crate", kind="obstacle", position=(6.0, 0.0, 0.0), shape=Box(size_m=(1.0, 0.5, 0.8))),
        ],
    ),
    Setpoint: Setpoint(velocity=(0.0, 0.0, -0.3), yaw_rate_radps=0.2),
    Forces: FORCES,
    Prediction: PREDICTION,
    Transition: Transition(
        seq=2, stamp_s=3.0, from_state="FOLLOW", to_state="HOLD", reason="mocap stale 0.6 s"
    ),
    Telemetry: Telemetry(
        seq=1000, stamp_s=99.0, state="FOLLOW", frame_seq=998, forces=FORCES, prediction=PREDICTION,
        setpoint_raw=(0.6, -0.3, 0.1), setpoint=SETPOINT, drone_position=(1.0, 3.2, 1.8),
        drone_velocity=(0.5, -0.2, 0.0), human_position=(1.0, 2.0, 1.7), companion_point=(1.0, 3.2, 1.8),
        companion_point_pred=(2.2, 3.3, 1.8), distance_human_m=1.2, distance_companion_m=0.05,
        nearest_person_m=1.1, tick_rate_hz=50.0, setpoint_rate_hz=50.0, latency_ms=3.5, mocap_age_ms=8.0,
        guards=["geofence"], counters={"frames_dropped": 2},
    ),
    VehicleState: VehicleState(
        seq=7, stamp_s=5.0, connected=True, autopilot="px4", mode="OFFBOARD", armed=True,
        landed_state="in_air", guided=True, position=(0.0, 1.0, 1.5), velocity=(0.1, 0.0, 0.0),
        attitude_rpy=(0.01, -0.02, 1.5), battery_v=11.7, battery_pct=0.8, heartbeat_age_s=0.4,
        statustext=["EKF2 ok"],
    ),
    DaemonStatus: DaemonStatus(
        site="lab", drone="drone1", state="HOLD", reason="operator", state_since_s=10.0, uptime_s=60.0,
        vehicle_connected=True, human_seen=True, drone_seen=False, counters={"ticks": 3000},
    ),
    ControlRequest: ControlRequest(seq=1, command="land", operator="ana"),
    ControlReply: ControlReply(seq=1, ok=True, state="LANDING", message="landing"),
}


def test_every_message_has_a_sample():
    assert set(SAMPLES) == set(MESSAGES)


@pytest.mark.parametrize("cls", MESSAGES, ids=lambda c: c.__name__)
def test_round_trip(cls):
    msg = SAMPLES[cls]
    data = encode(msg)
    assert isinstance(data, bytes)
    back = decode(cls, data)
    assert back == msg
    assert type(back) is cls


def _bad(cls, payload) -> str:
    with pytest.raises(SchemaError) as info:
        decode(cls, msgspec.msgpack.encode(payload))
    return str(info.value)


def test_bad_kind_names_the_field():
    msg = _bad(MocapFrame, {"bodies": [{"name": "x", "kind": "human"}, {"name": "r", "kind": "robot",
                                                                          "position": [0, 0, 0]}]})
    assert "MocapFrame" in msg
    assert "$.bodies[0]" in msg  # the first body lacks its position
    msg = _bad(MocapFrame, {"bodies": [{"name": "r", "kind": "robot", "position": [0, 0, 0]}]})
    assert "$.bodies[0].kind" in msg and "robot" in msg


def test_wrong_type_names_the_field():
    assert "$.velocity" in _bad(Setpoint, {"velocity": "fast"})
    assert "$.velocity" in _bad(Setpoint, {"velocity": [1.0, 2.0]})  # not three components
    assert "$.seq" in _bad(Telemetry, {"state": "FOLLOW", "seq": -1})  # constraint
    assert "$.state" in _bad(Telemetry, {"state": "DANCING"})
    assert "$.dt_s" in _bad(Prediction, {"dt_s": 0.0, "points": []})
    assert "radius_m" in _bad(
        MocapFrame,
        {"bodies": [{"name": "p", "kind": "obstacle", "position": [0, 0, 0],
                     "shape": {"type": "cylinder", "radius_m": -1.0}}]},
    )


def test_unknown_field_is_rejected():
    assert "rogue" in _bad(ControlRequest, {"command": "land", "rogue": 1})


def test_decoding_as_the_wrong_message_fails():
    with pytest.raises(SchemaError, match="ControlReply"):
        decode(ControlReply, encode(SAMPLES[ControlRequest]))


def test_unknown_schema_version_is_rejected():
    future = msgspec.structs.replace(SAMPLES[Telemetry], schema=SCHEMA_VERSION + 1)
    with pytest.raises(SchemaError, match=r"schema"):
        decode(Telemetry, encode(future))
    assert "$.schema" in _bad(ControlRequest, {"command": "land", "schema": 0})


def test_garbage_is_one_clear_error():
    with pytest.raises(SchemaError, match="MocapFrame"):
        decode(MocapFrame, b"\xc1 not msgpack")
    with pytest.raises(SchemaError):
        decode(MocapFrame, b"")


# --------------------------------------------------------------------------- JSON Schema export


def test_schemas_export_writes_one_valid_schema_per_message(tmp_path, capsys):
    out = tmp_path / "schemas"
    assert main(["schemas", "export", str(out)]) == 0
    files = sorted(p.name for p in out.iterdir())
    assert files == sorted(f"{c.__name__}.schema.json" for c in MESSAGES)
    printed = capsys.readouterr().out.split()
    assert len(printed) == len(MESSAGES)
    for cls in MESSAGES:
        schema = json.loads((out / f"{cls.__name__}.schema.json").read_text())
        jsonschema.Draft202012Validator.check_schema(schema)
        validator = jsonschema.Draft202012Validator(schema)
        # the JSON form of a real message is valid; the same message broken is not
        sample = json.loads(msgspec.json.encode(SAMPLES[cls]))
        validator.validate(sample)
        broken = dict(sample, not_a_field=1)
        assert not validator.is_valid(broken), cls.__name__


def test_exported_schema_rejects_a_bad_kind(tmp_path):
    main(["schemas", "export", str(tmp_path)])
    schema = json.loads((tmp_path / "MocapFrame.schema.json").read_text())
    frame = json.loads(msgspec.json.encode(SAMPLES[MocapFrame]))
    frame["bodies"][0]["kind"] = "robot"
    assert not jsonschema.Draft202012Validator(schema).is_valid(frame)


# --------------------------------------------------------------------------- keys


def test_keys():
    k = Keys(site="lab-2", drone="cf_1")
    assert k.mocap == "asfm/lab-2/mocap/*/frame"
    assert k.mocap_for("optitrack") == "asfm/lab-2/mocap/optitrack/frame"
    assert k.source_of(k.mocap_for("optitrack")) == "optitrack"
    for not_one in ("asfm/lab-2/mocap/frame", "asfm/lab-1/mocap/a/frame", "asfm/lab-2/mocap/*/frame",
                    "asfm/lab-2/mocap/a/b/frame", "asfm/lab-2/mocap/a/framex"):
        assert k.source_of(not_one) is None, not_one
    with pytest.raises(ValueError, match="source"):
        k.mocap_for("a/b")
    assert k.telemetry == "asfm/lab-2/cf_1/telemetry"
    assert k.vehicle == "asfm/lab-2/cf_1/vehicle"
    assert k.events == "asfm/lab-2/cf_1/events"
    assert k.status == "asfm/lab-2/cf_1/status"
    assert k.control == "asfm/lab-2/cf_1/control"
    assert k.sim_truth == "asfm/lab-2/sim/truth"
    assert k.all_drones_telemetry == "asfm/lab-2/*/telemetry"
    assert k.streams() == [k.telemetry, k.vehicle, k.events]
    leaves = ("telemetry", "vehicle", "events")
    assert k.streams(every_drone=True) == [f"asfm/lab-2/*/{leaf}" for leaf in leaves]


def test_one_default_site_and_drone_everywhere():
    """The key chunks a bare ``asfm`` command, the daemon config and the simulator assume agree:
    each reads ``asfm.schemas.defaults``."""
    from asfm.cli.main import build_parser
    from asfm.daemon.config import DaemonConfig
    from asfm.drivers.zenoh_io import default_endpoint
    from asfm.schemas import defaults

    assert (Keys().site, Keys().drone) == (defaults.SITE, defaults.DRONE)
    cfg = DaemonConfig()
    assert (cfg.site, cfg.drone, cfg.bodies.drone) == (defaults.SITE, defaults.DRONE, defaults.DRONE)
    assert cfg.mavlink.url.endswith(f":{defaults.MAVLINK_PORT}")
    parser = build_parser()
    for argv in (["ctl", "status"], ["watch"], ["sim", "world"], ["demo"]):
        args = parser.parse_args(argv)
        assert (args.site, args.drone) == (defaults.SITE, defaults.DRONE), argv
    from asfm.cli.sim_cmd import mavlink_urls

    # --mavlink-url is repeatable (one per drone): unset, the one vehicle is on the default port
    url = mavlink_urls(parser.parse_args(["sim", "world"]).mavlink_url, 1)[0]
    assert url.endswith(f":{defaults.MAVLINK_PORT}")
    if "ASFM_ZENOH_ENDPOINT" not in os.environ:
        assert default_endpoint() == defaults.ZENOH_ENDPOINT


@pytest.mark.parametrize("bad", ["", "a/b", "*", "**", "lab 1", "lab$", "läb", "a?b", "/lab", "lab\n"])
def test_keys_reject_bad_site_and_drone_names(bad):
    with pytest.raises(ValueError, match="site"):
        Keys(site=bad)
    with pytest.raises(ValueError, match="drone"):
        Keys(drone=bad)


@pytest.mark.parametrize("shape", [
    {"type": "box", "size_m": [1.0, 1.0, 1.0], "bottom_m": math.inf},
    {"type": "box", "size_m": [1.0, 1.0, 1e308], "bottom_m": 1e308},
    {"type": "box", "size_m": [math.inf, 1.0, 1.0]},
    {"type": "cylinder", "radius_m": math.inf},
    {"type": "cylinder", "radius_m": 0.3, "height_m": math.nan},
])
def test_an_obstacle_shape_beyond_any_site_is_one_schema_error(shape):
    """A box raised to inf once reached the controller and made its command NaN."""
    import msgspec

    raw = msgspec.msgpack.encode({"seq": 1, "stamp_s": 1.0, "source": "x", "bodies": [
        {"name": "o", "kind": "obstacle", "position": [0.0, 0.0, 0.0], "shape": shape}]})
    with pytest.raises(SchemaError, match=r"shape\.(bottom_m|size_m\[\d\]|radius_m|height_m)"):
        decode(MocapFrame, raw)


def test_the_largest_obstacle_shape_keeps_the_command_finite():
    import numpy as np

    from asfm.daemon.controller import ControllerState, step
    from asfm.daemon.model.params import ControllerParams
    from asfm.daemon.tracker import Tracker
    from asfm.schemas.messages import SHAPE_MAX_M
    from asfm.sim.world import default_predictor

    pred = default_predictor()
    big = SHAPE_MAX_M
    for shape in (Box(size_m=(1.0, 1.0, big), bottom_m=big), Box(size_m=(big, big, big)),
                  Cylinder(radius_m=big, height_m=big)):
        tr = Tracker(history_dt_s=pred.dt_s, history_len=pred.n_history)
        for i in range(500):
            t = i / 100
            tr.ingest(MocapFrame(seq=i + 1, stamp_s=t, bodies=[
                Body(name="human", kind="human", position=(0.2 * t, 0.0, 1.7)),
                Body(name="drone1", kind="drone", position=(0.0, 1.2, 1.8)),
                Body(name="o", kind="obstacle", position=(1.0, 1.0, 0.0), shape=shape)]), t)
        sc = tr.scene(5.0)
        p = ControllerParams()
        out, _ = step(sc, ControllerState.initial(sc, p), p, pred)
        assert np.isfinite(out.velocity).all(), (shape, out.velocity)
