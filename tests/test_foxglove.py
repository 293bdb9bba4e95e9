"""The Foxglove live view: a real WebSocket client (``websockets``) against ``asfm foxglove``.

The test is the listening Zenoh peer publishing mocap and telemetry; ``asfm foxglove`` is a
client of it serving the Foxglove WebSocket protocol. The client here decodes the protobuf
``foxglove.SceneUpdate`` with the descriptor set the server advertises.
"""

from __future__ import annotations

import asyncio
import base64
import json
import math
import re
import socket
import struct
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from asfm.daemon.config import load_config
from asfm.drivers import viz_style as vs
from asfm.drivers.foxglove_view import SceneBuilder, arrow_orientation
from asfm.drivers.mcap_io import ReadResult, read_messages
from asfm.drivers.zenoh_io import make_config
from asfm.schemas import Body, Box, Cylinder, Forces, MocapFrame, Prediction, Setpoint, Telemetry, encode

websockets = pytest.importorskip("websockets")
descriptor_pb2 = pytest.importorskip("google.protobuf.descriptor_pb2")
from google.protobuf import descriptor_pool, message_factory  # noqa: E402

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


def free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


FORCES = Forces(goal=(1.0, 0.5, 0.0), goal_pred=(0.8, 0.9, 0.0), people=(-0.6, 0.2, 0.0),
                obstacles=(0.0, -0.3, 0.0),
                height=(0.0, 0.0, 0.4), total=(0.9, 0.8, 0.4), filtered=(0.7, 0.7, 0.3))
FRAME = MocapFrame(seq=1, source="test", bodies=[
    Body(name="human", kind="human", position=(1.0, 2.0, 1.0)),
    Body(name="ped1", kind="pedestrian", position=(4.0, -1.0, 1.0)),
    Body(name="ped2", kind="pedestrian", position=(-3.0, 0.5, 1.0)),
    Body(name="pillar", kind="obstacle", position=(0.0, 0.0, 0.0),
         shape=Cylinder(radius_m=0.4, height_m=2.5)),
    Body(name="crate", kind="obstacle", position=(5.0, 5.0, 0.0), shape=Box(size_m=(1.0, 2.0, 0.8))),
    Body(name="drone1", kind="drone", position=(1.5, 3.1, 1.8)),
])


def telemetry(seq: int) -> Telemetry:
    return Telemetry(
        seq=seq, stamp_s=time.monotonic(), state="FOLLOW", reason="take-off complete", forces=FORCES,
        prediction=Prediction(dt_s=0.4, points=[(1.2, 2.3), (1.4, 2.6), (1.6, 2.9)]),
        setpoint_raw=(1.9, 1.0, 0.1), setpoint=Setpoint(velocity=(1.2, 0.8, 0.1), yaw_rad=0.3),
        drone_position=(1.5, 3.1, 1.8 + 0.001 * seq), drone_velocity=(1.0, 0.5, 0.0),
        human_position=(1.0, 2.0, 1.0),
        companion_point=(1.0, 3.2, 1.8), companion_point_pred=(1.3, 3.6, 1.8), distance_human_m=1.2,
        distance_companion_m=0.52, nearest_person_m=1.15, tick_rate_hz=50.0, setpoint_rate_hz=49.0,
        latency_ms=1.3, mocap_age_ms=4.0, guards=["approach"], counters={"overruns": 0},
    )


def _rotate(q, v):
    x, y, z, w = q
    # v' = q v q*, expanded
    tx, ty, tz = 2 * (y * v[2] - z * v[1]), 2 * (z * v[0] - x * v[2]), 2 * (x * v[1] - y * v[0])
    return (v[0] + w * tx + (y * tz - z * ty), v[1] + w * ty + (z * tx - x * tz),
            v[2] + w * tz + (x * ty - y * tx))


@pytest.mark.parametrize("d", [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, 0, -2), (0.3, -0.4, 1.2), (-1, 1e-9, 0)])
def test_arrow_orientation_points_x_along_the_force(d):
    q = arrow_orientation(d)
    assert math.isclose(sum(c * c for c in q), 1.0, rel_tol=1e-9)
    n = math.sqrt(sum(c * c for c in d))
    got = _rotate(q, (1.0, 0.0, 0.0))
    for a, b in zip(got, d, strict=True):
        assert a == pytest.approx(b / n, abs=1e-6)


def _decoder(schema_b64: str, name: str):
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(schema_b64))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def _check_scene(scene, tel: Telemetry) -> None:
    ents = {e.id: e for e in scene.entities}
    want = {"person/human", "person/ped1", "person/ped2", "personal_space/human", "personal_space/ped1",
            "obstacle/pillar", "obstacle/crate", "drone1/drone", "drone1/companion", "drone1/companion_pred",
            "drone1/companion_zone", "drone1/prediction"} | {f"drone1/force/{c}" for c in vs.FORCE_COMPONENTS}
    assert want <= set(ents), sorted(want - set(ents))
    assert all(e.frame_id == "world" and e.lifetime.ToNanoseconds() == 1_000_000_000 for e in ents.values())
    cube = ents["drone1/drone"].cubes[0]
    p = cube.pose.position
    assert (p.x, p.y, p.z) == pytest.approx(tel.drone_position)
    assert "FOLLOW" in ents["drone1/drone"].texts[0].text
    hum = ents["person/human"]
    assert (hum.cylinders[0].pose.position.x, hum.cylinders[0].pose.position.y) == (1.0, 2.0)
    assert "accompanied" in hum.texts[0].text and not ents["person/ped1"].texts
    disc = ents["personal_space/ped1"].cylinders[0]
    assert disc.size.x == pytest.approx(2 * 0.5) and disc.pose.position.x == 4.0
    c = ents["drone1/companion"].spheres[0].pose.position
    assert (c.x, c.y, c.z) == tel.companion_point
    line = ents["drone1/prediction"].lines[0]
    assert [(p.x, p.y) for p in line.points] == [tel.human_position[:2], *tel.prediction.points]
    assert (ents["obstacle/crate"].cubes[0].size.x, ents["obstacle/crate"].cubes[0].size.y) == (1.0, 2.0)
    for comp, (_, rgba) in vs.FORCE_STYLE.items():
        a = ents[f"drone1/force/{comp}"].arrows[0]
        f = getattr(tel.forces, comp)
        n = math.sqrt(sum(x * x for x in f))
        length = min(vs.FORCE_SCALE_M_PER_MPS2 * n, vs.FORCE_ARROW_MAX_M)
        assert a.shaft_length + a.head_length == pytest.approx(length)
        q = (a.pose.orientation.x, a.pose.orientation.y, a.pose.orientation.z, a.pose.orientation.w)
        assert _rotate(q, (1, 0, 0)) == pytest.approx(tuple(x / n for x in f), abs=1e-6)
        assert (a.pose.position.x, a.pose.position.y, a.pose.position.z) == pytest.approx(tel.drone_position)
        assert (a.color.r, a.color.g, a.color.b) == pytest.approx(rgba[:3])


class Publisher:
    """The listening peer: publishes the frame and telemetry at 20 Hz until stopped."""

    def __init__(self, endpoint: str) -> None:
        self.endpoint = endpoint
        self.stop = threading.Event()
        self.sent: list[Telemetry] = []
        self.thread = threading.Thread(target=self.run, daemon=True)

    def run(self) -> None:
        with zenoh.open(make_config("listen", endpoint=self.endpoint)) as s:
            pm = s.declare_publisher("asfm/lab/mocap/test/frame")
            pt = s.declare_publisher("asfm/lab/drone1/telemetry")
            seq = 0
            while not self.stop.is_set():
                pm.put(encode(FRAME))
                t = telemetry(seq)
                pt.put(encode(t))
                self.sent.append(t)
                seq += 1
                time.sleep(0.05)


@pytest.mark.integration
def test_foxglove_server_advertises_and_streams_the_scene():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    pub = Publisher(endpoint)
    pub.thread.start()
    proc = subprocess.Popen([sys.executable, "-m", "asfm.cli", "foxglove", "--port", "0",
                             "--zenoh-endpoint", endpoint,
                             "--scene-rate-hz", "10", "--duration", "60"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stderr.readline()
        m = re.search(r"ws://127\.0\.0\.1:(\d+)", line)
        assert m, f"no server line: {line!r} {proc.stderr.read() if proc.poll() is not None else ''}"
        url = f"ws://127.0.0.1:{m.group(1)}"
        progress: dict = {"received": []}
        try:
            result = asyncio.run(asyncio.wait_for(_client(url, progress), 40))
        except TimeoutError:
            pytest.fail(f"no complete scene within 40 s; got {progress}")
    finally:
        pub.stop.set()
        proc.terminate()
        try:
            _, err = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate()
        pub.thread.join(5)
    info, channels, scene, plots = result
    assert info["op"] == "serverInfo"
    topics = {c["topic"]: c for c in channels.values()}
    sc = topics["/asfm/scene"]
    assert (sc["schemaName"], sc["encoding"]) == ("foxglove.SceneUpdate", "protobuf")
    for leaf in ("distances", "forces", "setpoint", "rates", "latency", "state"):
        c = topics[f"/asfm/drone1/{leaf}"]
        assert c["encoding"] == "json" and c["schemaEncoding"] == "jsonschema"
        assert json.loads(c["schema"])["type"] == "object"  # map-style: Foxglove rejects array schemas
    tel = next(t for t in pub.sent if abs(t.drone_position[2] - scene[1]) < 1e-12)
    _check_scene(scene[0], tel)
    d = plots["/asfm/drone1/distances"]
    assert d["companion_m"] == 0.52 and d["nearest_person_m"] == 1.15 and d["floor_m"] == 0.5
    f = plots["/asfm/drone1/forces"]
    assert f["people"]["x"] == -0.6 and f["goal"]["norm"] == pytest.approx(math.hypot(1.0, 0.5))
    s = plots["/asfm/drone1/setpoint"]
    assert s["raw"]["x"] == 1.9 and s["shaped"]["x"] == 1.2 and s["max_speed_h_mps"] == 2.5
    assert plots["/asfm/drone1/state"]["state"] == "FOLLOW"


async def _client(url: str, progress: dict, subprotocols=tuple(SUBPROTOCOLS)):
    async with websockets.connect(url, subprotocols=list(subprotocols), max_size=None) as ws:
        assert ws.subprotocol == subprotocols[0]  # the SDK's own name when offered, else the legacy one
        info = json.loads(await ws.recv())
        channels: dict[int, dict] = {}
        subs: dict[int, int] = {}
        scene_cls = None
        scene = None
        plots: dict[str, dict] = {}
        want_plots = {f"/asfm/drone1/{leaf}" for leaf in ("distances", "forces", "setpoint", "state")}
        while scene is None or not want_plots <= set(plots):
            msg = await ws.recv()
            if isinstance(msg, str):
                m = json.loads(msg)
                if m["op"] != "advertise":
                    progress.setdefault("other", []).append(m)
                if m["op"] == "advertise":
                    new = []
                    for c in m["channels"]:
                        channels[c["id"]] = c
                        if c["topic"] == "/asfm/scene" or c["topic"] in want_plots:
                            sid = len(subs) + 1
                            subs[sid] = c["id"]
                            new.append({"id": sid, "channelId": c["id"]})
                            if c["topic"] == "/asfm/scene":
                                scene_cls = _decoder(c["schema"], "foxglove.SceneUpdate")
                    if new:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                continue
            assert msg[0] == 0x01  # message data
            sid, _log_ns = struct.unpack_from("<IQ", msg, 1)
            payload = msg[13:]
            topic = channels[subs[sid]]["topic"]
            progress["received"] = progress["received"][-20:] + [topic]
            if topic == "/asfm/scene":
                su = scene_cls.FromString(payload)
                drone = [e for e in su.entities if e.id == "drone1/drone"]
                progress["last_scene"] = sorted(e.id for e in su.entities)
                if drone and any(e.id.startswith("person/") for e in su.entities):
                    scene = (su, drone[0].cubes[0].pose.position.z)
            else:
                plots[topic] = json.loads(payload)
        return info, channels, scene, plots


def test_scene_builder_without_a_server():
    tel = telemetry(3)
    su = SceneBuilder(personal_space_m=0.5).update(FRAME, {"drone1": tel})
    # the same protobuf the server sends, decoded with the SDK's own descriptor set
    from foxglove.messages import SceneUpdate

    schema = SceneUpdate.get_schema()
    cls = _decoder(base64.b64encode(schema.data).decode(), "foxglove.SceneUpdate")
    _check_scene(cls.FromString(su.encode()), tel)
    # no telemetry of a drone yet: only the bodies, nothing invented for the drone
    ids = {e.id for e in cls.FromString(SceneBuilder().update(FRAME, {}).encode()).entities}
    assert ids and not any(i.startswith("drone1/") for i in ids)


def _scene_times(view, times) -> list[float]:
    """Feed telemetry at the given (fake) monotonic times; the times that published a scene."""
    out = []
    for k, t in enumerate(times):
        before = view.scene_updates
        view.on_telemetry("drone1", telemetry(k), now_s=t)
        if view.scene_updates > before:
            out.append(t)
    return out


def test_scene_updates_hold_the_configured_rate_on_fixed_deadlines():
    """Telemetry handled every 20.4 ms (the daemon sink's 20 ms poll): a 20 Hz scene gets one
    update per 50 ms deadline, not one per third message (16.3 Hz, the period restarted at
    each update's arrival)."""
    from asfm.daemon.sinks import POLL_S
    from asfm.drivers.foxglove_view import FoxgloveView

    view = FoxgloveView(scene_rate_hz=20.0, drones=("drone1",))
    # 20.406 ms: never on a 50 ms grid point in 5000 steps (no float ties at the boundaries)
    t0, step, n = 1000.0, POLL_S * 1.0203, 5000
    times = [t0 + k * step for k in range(n)]
    got = _scene_times(view, times)
    # exactly one update in every 50 ms slot of the grid from the first message that saw one
    slots = [math.floor((t - t0) / 0.05) for t in got]
    assert slots == sorted(set(math.floor((t - t0) / 0.05) for t in times))
    assert len(got) == math.floor((times[-1] - t0) / 0.05) + 1  # 20 Hz over the span, none lost
    assert min(b - a for a, b in zip(got, got[1:], strict=False)) >= step - 1e-9


def test_late_scene_deadlines_are_skipped_not_burst():
    from asfm.drivers.foxglove_view import FoxgloveView

    view = FoxgloveView(scene_rate_hz=8.0, drones=("drone1",))  # 0.125 s: exact in binary
    # on time, a 1.125 s stall (no telemetry: 9 deadlines missed), then messages ~1 ms apart
    times = [0.0, 0.0625, 0.125, 0.1875, 1.3125, 1.3125 + 2**-10, 1.3125 + 2**-9, 1.34375, 1.374, 1.375,
             1.4375, 1.5]
    got = _scene_times(view, times)
    # one update after the stall (not 9), and the grid did not slide to the late one's 1.3125:
    # the next is at 1.375 = t0 + 11 periods, not at 1.4375
    assert got == [0.0, 0.125, 1.3125, 1.375, 1.5]


def test_scene_deadlines_hold_under_jittered_arrivals():
    import random

    from asfm.drivers.foxglove_view import FoxgloveView

    rng = random.Random(7)
    view = FoxgloveView(scene_rate_hz=20.0, drones=("drone1",))
    t, times = 50.0, []
    for _ in range(3000):
        times.append(t)
        t += rng.choice((0.0, 0.001, 0.019, 0.02, 0.021, 0.045, 0.3))
    got = _scene_times(view, times)
    slot = [math.floor((x - times[0]) / 0.05 + 1e-9) for x in got]
    assert slot == sorted(set(slot)), "two updates in one 50 ms slot: a burst"
    assert set(slot) == {math.floor((x - times[0]) / 0.05 + 1e-9) for x in times}, \
        "a slot with telemetry got none"


def test_scene_rate_zero_publishes_every_message():
    from asfm.drivers.foxglove_view import FoxgloveView

    view = FoxgloveView(scene_rate_hz=0.0, drones=("drone1",))
    assert _scene_times(view, [1.0, 1.0, 1.0001]) == [1.0, 1.0, 1.0001]


def test_daemon_sinks_record_rotate_and_serve(tmp_path):
    from asfm.daemon.sinks import TelemetrySinks

    cfg = load_config(overrides={"foxglove": {"enabled": True, "port": 0},
                                 "record": {"dir": str(tmp_path / "rec"), "rotate_s": 0.6, "flush_s": 0.1}})
    assert TelemetrySinks.from_config(load_config()) is None  # off by default
    sinks = TelemetrySinks(cfg)
    sinks.start()
    try:
        assert sinks.view is not None and sinks.view.port > 0
        sent = []
        for i in range(80):
            t = telemetry(i)
            sinks.frame(FRAME)
            sinks.telemetry(t)
            sent.append(t)
            time.sleep(0.02)
    finally:
        sinks.close()
    assert len(sinks.files) >= 2, sinks.files
    got = []
    for f in sinks.files:
        res = ReadResult()
        msgs = list(read_messages(f, result=res))
        assert not res.truncated and res.channels == {"asfm/lab/drone1/telemetry": "asfm.Telemetry"}
        got += [r.typed() for r in msgs]
    assert got == sent and sinks.dropped == 0 and sinks.errors == 0
    assert sinks.view is None  # server stopped
    assert cfg.record.keep_files == 0


def test_shipped_layout_is_the_generated_one_and_names_real_fields(tmp_path):
    from pathlib import Path

    from asfm.drivers.foxglove_view import PLOT_SCHEMAS, SCENE_TOPIC, layout_json

    shipped = Path(__file__).resolve().parents[1] / "deploy" / "foxglove-layout.json"
    assert shipped.read_text() == layout_json("drone1"), "regenerate: asfm foxglove --write-layout"
    layout = json.loads(shipped.read_text())
    panels = []

    def walk(node):
        if node.get("type") == "panel":
            panels.append(node)
        for item in node.get("items", []):
            walk(item["content"])

    walk(layout["content"])
    assert panels[0]["panelType"] == "ThreeDee" and SCENE_TOPIC in panels[0]["config"]["topics"]
    paths = [s["value"] for p in panels[1:] for s in p["config"]["paths"]]
    assert {p["panelType"] for p in panels[1:]} == {"Plot", "StateTransitions"} and len(paths) >= 15
    for path in paths:
        topic, _, field = path.partition(".")
        leaf = topic.split("/")[-1]
        assert topic == f"/asfm/drone1/{leaf}" and leaf in PLOT_SCHEMAS, path
        node = PLOT_SCHEMAS[leaf]
        for part in field.split("."):
            node = node["properties"][part]  # KeyError: the layout names a field nobody sends
    out = tmp_path / "d2.json"
    subprocess.run([sys.executable, "-m", "asfm.cli", "foxglove", "--write-layout", str(out),
                    "--drone", "d2"],
                   check=True, capture_output=True, timeout=60)
    assert "/asfm/d2/distances.companion_m" in out.read_text() and "/asfm/drone1/" not in out.read_text()


@pytest.mark.integration
@pytest.mark.slow
def test_daemon_serves_foxglove_and_records_itself(tmp_path):
    """``asfm run`` with ``[foxglove]`` and ``[record]``: its own server streams the scene of the
    simulated world's mocap (to a client offering only ``foxglove.websocket.v1``), and its
    recording holds its telemetry once it stops."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    ws_port = free_port()
    cfg = tmp_path / "asfm.toml"
    cfg.write_text(f'site = "lab"\n[foxglove]\nenabled = true\nport = {ws_port}\n\n[record]\n'
                   f'dir = "{tmp_path / "rec"}"\nflush_s = 0.2\n'
                   "[model.guards]\nfence_min = [-50.0, -50.0, 0.3]\nfence_max = [50.0, 50.0, 4.0]\n")
    logs = tmp_path / "daemon.log"
    mav = free_port(socket.SOCK_DGRAM)

    def spawn(argv, log):
        with open(log, "w") as out:
            return subprocess.Popen([sys.executable, "-m", "asfm.cli", *argv], stdout=out,
                                    stderr=subprocess.STDOUT)

    daemon = spawn(["run", "--config", str(cfg), "--zenoh-endpoint", endpoint,
                    "--mavlink-url", f"udpin:127.0.0.1:{mav}"], logs)
    world = None
    try:
        deadline = time.monotonic() + 30
        while "foxglove: serving" not in logs.read_text() and time.monotonic() < deadline:
            assert daemon.poll() is None, logs.read_text()
            time.sleep(0.1)
        world = spawn(["sim", "world", "--zenoh-endpoint", endpoint,
                       "--mavlink-url", f"udpout:127.0.0.1:{mav}",
                       "--duration", "60"], tmp_path / "world.log")
        progress: dict = {"received": []}
        try:
            # as Lichtblick connects: only the legacy subprotocol name
            _, channels, scene, plots = asyncio.run(asyncio.wait_for(_client(
                f"ws://127.0.0.1:{ws_port}", progress, subprotocols=("foxglove.websocket.v1",)), 40))
        except TimeoutError:
            pytest.fail(f"no scene from the daemon within 40 s; got {progress}\n{logs.read_text()[-3000:]}")
        ids = {e.id for e in scene[0].entities}
        assert {"person/human", "personal_space/human", "drone1/drone"} <= ids
        assert any(i.startswith("obstacle/") for i in ids) and any(i.startswith("person/ped") for i in ids)
        assert plots["/asfm/drone1/state"]["state"] == "IDLE"  # nobody asked for a take-off
        time.sleep(1.0)
    finally:
        for p in (world, daemon):
            if p is not None and p.poll() is None:
                p.terminate()
                try:
                    p.wait(15)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
    assert daemon.returncode == 0, logs.read_text()[-3000:]
    files = list((tmp_path / "rec").glob("asfm-lab-drone1-*.mcap"))
    assert len(files) == 1
    res = ReadResult()
    tel = [r.typed() for r in read_messages(files[0], result=res) if r.topic == "asfm/lab/drone1/telemetry"]
    assert not res.truncated, "the daemon closes its recording when it stops"
    assert len(tel) > 50 and [t.seq for t in tel] == list(range(tel[0].seq, tel[0].seq + len(tel)))
    assert "asfm/lab/drone1/vehicle" in res.channels
