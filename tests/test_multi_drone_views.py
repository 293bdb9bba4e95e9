"""The viewers and recorders with every drone of a site: Foxglove, ``asfm record``, the daemons'
own ``[record]`` and ``asfm export``.

Two drones, ``drone1`` and ``drone2``: the scene has both drones' entities, the Foxglove server
advertises both drones' plot channels before any telemetry (a client connecting then can
subscribe to them at once), ``asfm record`` on a real Zenoh site (a listening peer as the hub,
two fake daemons as its clients, as on a several-drone site) writes both drones' channels, and
the export of that file has both drones' rows. Deadlines only, never timing.
"""

from __future__ import annotations

import asyncio
import csv
import json
import math
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from asfm.cli.main import main as asfm_main
from asfm.daemon.config import load_config
from asfm.drivers import viz_style as vs
from asfm.drivers.foxglove_view import PLOT_SCHEMAS, SCENE_TOPIC, FoxgloveView, SceneBuilder, layout_json
from asfm.drivers.mcap_io import ReadResult, read_messages
from asfm.drivers.zenoh_io import make_config
from asfm.schemas import Body, Forces, MocapFrame, Prediction, Setpoint, Telemetry, encode

DRONES = ("drone1", "drone2")
LEAVES = tuple(PLOT_SCHEMAS)
FORCES = Forces(goal=(1.0, 0.5, 0.0), goal_pred=(0.8, 0.9, 0.0), people=(-0.6, 0.2, 0.0),
                obstacles=(0.0, -0.3, 0.0), height=(0.0, 0.0, 0.4), total=(0.9, 0.8, 0.4),
                filtered=(0.7, 0.7, 0.3))
FRAME = MocapFrame(seq=1, source="test", bodies=[
    Body(name="human1", kind="human", position=(1.0, 2.0, 1.0)),
    Body(name="human2", kind="human", position=(-2.0, -1.0, 1.0)),
    Body(name="ped1", kind="pedestrian", position=(4.0, -1.0, 1.0)),
    Body(name="drone1", kind="drone", position=(1.5, 3.1, 1.8)),
    Body(name="drone2", kind="drone", position=(-1.5, -0.1, 1.6)),
])
BASE = {"drone1": ((1.5, 3.1, 1.8), (1.0, 2.0, 1.0)), "drone2": ((-1.5, -0.1, 1.6), (-2.0, -1.0, 1.0))}


def telemetry(drone: str, seq: int) -> Telemetry:
    (x, y, z), (hx, hy, hz) = BASE[drone]
    return Telemetry(
        seq=seq, stamp_s=time.monotonic(), state="FOLLOW", forces=FORCES, source=drone,
        prediction=Prediction(dt_s=0.4, points=[(hx + 0.2, hy + 0.3), (hx + 0.4, hy + 0.6)]),
        setpoint_raw=(1.9, 1.0, 0.1), setpoint=Setpoint(velocity=(1.2, 0.8, 0.1), yaw_rad=0.3),
        drone_position=(x, y, z + 1e-3 * seq), human_position=(hx, hy, hz),
        companion_point=(x - 0.5, y, z), companion_point_pred=(x - 0.3, y + 0.4, z),
        distance_companion_m=0.5 + 0.01 * DRONES.index(drone), nearest_person_m=1.1,
        nearest_drone_m=3.2, tick_rate_hz=50.0, setpoint_rate_hz=49.0, latency_ms=1.3, mocap_age_ms=4.0,
    )


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _scene_class():
    descriptor_pb2 = pytest.importorskip("google.protobuf.descriptor_pb2")
    from foxglove.messages import SceneUpdate
    from google.protobuf import descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(SceneUpdate.get_schema().data)
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("foxglove.SceneUpdate"))


def _drone_ids(drone: str) -> set[str]:
    return ({f"{drone}/{x}" for x in ("drone", "companion", "companion_pred", "companion_zone", "prediction")}
            | {f"{drone}/force/{c}" for c in vs.FORCE_COMPONENTS})


def _check_both_drones(scene, tels: dict[str, Telemetry]) -> None:
    ents = {e.id: e for e in scene.entities}
    for d, tel in tels.items():
        assert _drone_ids(d) <= set(ents), sorted(_drone_ids(d) - set(ents))
        p = ents[f"{d}/drone"].cubes[0].pose.position
        assert (p.x, p.y, p.z) == pytest.approx(tel.drone_position)
        assert ents[f"{d}/drone"].texts[0].text == f"{d} FOLLOW"
        c = ents[f"{d}/companion"].spheres[0].pose.position
        assert (c.x, c.y, c.z) == pytest.approx(tel.companion_point)
        a = ents[f"{d}/force/people"].arrows[0].pose.position
        assert (a.x, a.y, a.z) == pytest.approx(tel.drone_position)  # each drone's arrows start at it
    assert {"person/human1", "person/human2", "person/ped1"} <= set(ents)


def test_scene_has_every_drone_its_companion_and_forces():
    tels = {d: telemetry(d, 3) for d in DRONES}
    su = SceneBuilder().update(FRAME, tels)
    _check_both_drones(_scene_class().FromString(su.encode()), tels)


async def _watch(url: str, feed: threading.Event, progress: dict):
    """A Foxglove client: both drones' channels advertised before any telemetry, then a scene with
    both drones and both drones' plots (subscribed at once, on the first advertisement)."""
    import websockets

    scene_cls = _scene_class()
    want = {f"/asfm/{d}/{leaf}" for d in DRONES for leaf in LEAVES} | {SCENE_TOPIC}
    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
        channels: dict[int, dict] = {}
        while not want <= {c["topic"] for c in channels.values()}:
            m = json.loads(await ws.recv())
            if m["op"] == "advertise":
                channels.update({c["id"]: c for c in m["channels"]})
        progress["advertised"] = sorted(c["topic"] for c in channels.values())
        subs = {k + 1: cid for k, cid in enumerate(channels)}
        await ws.send(json.dumps({"op": "subscribe",
                                  "subscriptions": [{"id": s, "channelId": c} for s, c in subs.items()]}))
        feed.set()  # only now does telemetry come: nothing was created late
        plots: dict[str, dict] = {}
        scene = None
        while scene is None or len(plots) < len(want) - 1:
            msg = await ws.recv()
            if isinstance(msg, str):
                continue
            sid, _ = struct.unpack_from("<IQ", msg, 1)
            topic = channels[subs[sid]]["topic"]
            if topic == SCENE_TOPIC:
                su = scene_cls.FromString(msg[13:])
                if all(f"{d}/drone" in {e.id for e in su.entities} for d in DRONES):
                    scene = su
            else:
                plots[topic] = json.loads(msg[13:])
            progress["plots"] = sorted(plots)
        return scene, plots


@pytest.mark.slow
def test_foxglove_view_advertises_every_drone_before_telemetry_and_streams_both():
    pytest.importorskip("websockets")
    view = FoxgloveView(scene_rate_hz=0, drones=DRONES)
    view.serve("127.0.0.1", 0)
    feed, stop, sent = threading.Event(), threading.Event(), {}

    def feeder():
        feed.wait()
        seq = 0
        while not stop.is_set():
            view.on_frame(FRAME)
            for d in DRONES:
                sent[d] = telemetry(d, seq)
                view.on_telemetry(d, sent[d])
            seq += 1
            time.sleep(0.02)

    t = threading.Thread(target=feeder, daemon=True)
    t.start()
    progress: dict = {}
    try:
        url = f"ws://127.0.0.1:{view.port}"
        scene, plots = asyncio.run(asyncio.wait_for(_watch(url, feed, progress), 30))
    except TimeoutError:
        pytest.fail(f"no scene and plots of both drones within 30 s: {progress}")
    finally:
        stop.set()
        feed.set()
        t.join(5)
        view.close()
    ents = {e.id for e in scene.entities}
    for d in DRONES:
        assert _drone_ids(d) <= ents
        assert plots[f"/asfm/{d}/distances"]["companion_m"] == pytest.approx(0.5 + 0.01 * DRONES.index(d))
        assert plots[f"/asfm/{d}/distances"]["nearest_drone_m"] == 3.2
        assert plots[f"/asfm/{d}/forces"]["people"]["norm"] == pytest.approx(math.hypot(0.6, 0.2))
        assert plots[f"/asfm/{d}/state"]["state"] == "FOLLOW"


# ------------------------------------------------------------------ asfm foxglove: naming the drones


def _layout_paths(text: str) -> tuple[list[str], list[str]]:
    """(tab titles, every plotted path) of a layout; each path names a field the channels send."""
    tabs, paths = [], []

    def walk(node):
        if node.get("type") == "panel" and node["panelType"] != "ThreeDee":
            paths.extend(s["value"] for s in node["config"]["paths"])
        for item in node.get("items", []):
            walk(item["content"])
        for tab in node.get("tabs", []):
            tabs.append(tab["title"])
            walk(tab["content"])

    walk(json.loads(text)["content"])
    for path in paths:
        topic, _, field = path.partition(".")
        node = PLOT_SCHEMAS[topic.split("/")[-1]]
        for part in field.split("."):
            node = node["properties"][part]  # KeyError: a field nobody sends
    return tabs, paths


def test_write_layout_has_a_tab_per_drone(tmp_path, capsys):
    out = tmp_path / "site.json"
    assert asfm_main(["foxglove", "--drones", "drone1,drone2,drone3", "--write-layout", str(out)]) == 0
    tabs, paths = _layout_paths(out.read_text())
    assert tabs == ["drone1", "drone2", "drone3"]
    for d in tabs:
        mine = [p for p in paths if p.startswith(f"/asfm/{d}/")]
        assert len(mine) >= 16 and f"/asfm/{d}/distances.nearest_drone_m" in mine
    assert len(paths) == sum(len([p for p in paths if p.startswith(f"/asfm/{d}/")]) for d in tabs)
    # one drone: the shipped layout, no tabs
    assert _layout_paths(layout_json("drone1"))[0] == []
    shipped = Path(__file__).resolve().parents[1] / "deploy" / "foxglove-layout.json"
    assert shipped.read_text() == layout_json("drone1")


def test_drones_from_a_daemon_config(tmp_path, capsys):
    cfg = tmp_path / "drone2.toml"
    cfg.write_text('site = "hall"\ndrone = "drone2"\n[bodies]\ndrone = "drone2"\n'
                   '[drones]\nnames = ["drone2", "drone1"]\n[model.guards]\nseparation_floor_m = 0.7\n')
    from asfm.cli.foxglove_cmd import site_drones
    from asfm.cli.main import build_parser

    args = build_parser().parse_args(["foxglove", "--config", str(cfg)])
    site, drones, params = site_drones(args)
    assert (site, drones, params.guards.separation_floor_m) == ("hall", ["drone2", "drone1"], 0.7)
    out = tmp_path / "l.json"
    assert asfm_main(["foxglove", "--config", str(cfg), "--write-layout", str(out)]) == 0
    assert _layout_paths(out.read_text())[0] == ["drone2", "drone1"]
    alone = tmp_path / "alone.toml"
    alone.write_text('drone = "drone7"\n')
    assert site_drones(build_parser().parse_args(["foxglove", "--config", str(alone)]))[1] == ["drone7"]


@pytest.mark.parametrize(("argv", "said"), [
    (["--drones", "drone1,,drone2"], "--drones: drone '' must be one key chunk"),
    (["--drones", "drone1,drone1"], "drone 'drone1' is named twice"),
    (["--drones", "drone1,drone2", "--drone", "drone3"], "--drone drone3 is not one of the site's drones"),
    (["--config", "/nonexistent/asfm.toml"], "config: "),
    (["--config", "CFG", "--drones", "a,b"], "--drones or --config, not both"),
    (["--config", "CFG", "--site", "other"], "--site other but"),
])
def test_bad_drone_naming_is_one_line(tmp_path, capsys, argv, said):
    cfg = tmp_path / "c.toml"
    cfg.write_text('site = "hall"\n')
    argv = [str(cfg) if a == "CFG" else a for a in argv]
    assert asfm_main(["foxglove", *argv, "--write-layout", str(tmp_path / "x.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("asfm: error: ") and said in err[0], err
    assert not (tmp_path / "x.json").exists()


# ------------------------------------------------------------------ the daemons' own [record]


def test_daemons_recording_into_one_folder_keep_their_drones_apart(tmp_path):
    from asfm.daemon.sinks import TelemetrySinks

    rec = tmp_path / "rec"
    record = {"dir": str(rec), "flush_s": 0.1}
    sinks = {d: TelemetrySinks(load_config(overrides={"drone": d, "record": record})) for d in DRONES}
    for s in sinks.values():
        s.start()
    sent = {d: [telemetry(d, i) for i in range(30)] for d in DRONES}
    try:
        for i in range(30):
            for d in DRONES:
                sinks[d].telemetry(sent[d][i])
    finally:
        for s in sinks.values():
            s.close()
    for d, s in sinks.items():
        (path,) = s.files
        assert path.parent == rec and f"-{d}-" in path.name
        res = ReadResult()
        assert [r.typed() for r in read_messages(path, result=res)] == sent[d]
        assert res.channels == {f"asfm/lab/{d}/telemetry": "asfm.Telemetry"}


# ------------------------------------------------------------------ asfm record and export, real Zenoh


class FakeDaemons:
    """Two sessions, clients of the site's hub (as the daemons of a several-drone site are), each
    publishing its drone's telemetry until stopped."""

    def __init__(self, endpoint: str) -> None:
        self.sessions = [zenoh.open(make_config("client", endpoint=endpoint)) for _ in DRONES]
        self.pubs = {d: s.declare_publisher(f"asfm/lab/{d}/telemetry") for d, s in zip(DRONES, self.sessions,
                                                                                          strict=True)}
        self.sent: dict[str, list[Telemetry]] = {d: [] for d in DRONES}
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)

    def run(self) -> None:
        seq = 0
        while not self.stop.is_set():
            for d, pub in self.pubs.items():
                t = telemetry(d, seq)
                pub.put(encode(t))
                self.sent[d].append(t)
            seq += 1
            time.sleep(0.02)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        for p in self.pubs.values():
            p.undeclare()
        for s in self.sessions:
            s.close()


def _counts(path: Path) -> dict[str, int]:
    out: dict[str, int] = {}
    if not path.exists() or path.stat().st_size == 0:
        return out
    try:
        for r in read_messages(path):
            out[r.topic] = out.get(r.topic, 0) + 1
    except ValueError:  # not a whole MCAP header yet
        pass
    return out


@pytest.mark.integration
def test_record_and_export_every_drone_of_a_site(tmp_path):
    from asfm.cli.export_cmd import export_csv, export_ros2

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    path = tmp_path / "site.mcap"
    keys = [f"asfm/lab/{d}/telemetry" for d in DRONES]
    with zenoh.open(make_config("listen", endpoint=endpoint)):
        daemons = FakeDaemons(endpoint)
        rec = subprocess.Popen([sys.executable, "-m", "asfm.cli", "record", str(path), "--flush-s", "0.2",
                                "--zenoh-endpoint", endpoint], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)
        try:
            daemons.thread.start()
            deadline = time.monotonic() + 40
            while not all(_counts(path).get(k, 0) >= 20 for k in keys):
                assert rec.poll() is None, rec.communicate()[1]
                assert time.monotonic() < deadline, f"not both drones within 40 s: {_counts(path)}"
                time.sleep(0.2)
            rec.send_signal(signal.SIGINT)
            _, err = rec.communicate(timeout=20)
        finally:
            if rec.poll() is None:
                rec.kill()
                rec.communicate()
            daemons.close()
    assert rec.returncode == 0, err
    res = ReadResult()
    got: dict[str, list[Telemetry]] = {}
    for r in read_messages(path, result=res):
        got.setdefault(r.topic, []).append(r.typed())
    assert not res.truncated and res.channels == {k: "asfm.Telemetry" for k in keys}
    for d, k in zip(DRONES, keys, strict=True):
        msgs = got[k]
        assert all(t.source == d for t in msgs)
        first = next(i for i, t in enumerate(daemons.sent[d]) if t.seq == msgs[0].seq)
        assert msgs == daemons.sent[d][first:first + len(msgs)]  # in order, none lost, none foreign

    files = export_csv(path, tmp_path / "csv")
    assert set(files) == set(keys)
    for d, k in zip(DRONES, keys, strict=True):
        csv_path, rows = files[k]
        assert csv_path.name == f"asfm__lab__{d}__telemetry.csv" and rows == len(got[k])
        with open(csv_path, newline="") as fh:
            table = list(csv.DictReader(fh))
        assert len(table) == rows and {r["source"] for r in table} == {d}
        assert [float(r["drone_position_x"]) for r in table] == [t.drone_position[0] for t in got[k]]

    counts, skipped = export_ros2(path, tmp_path / "ros2.mcap")
    assert skipped == 0
    per_drone = {d: {t.removeprefix(f"/asfm/{d}/") for t in counts if t.startswith(f"/asfm/{d}/")}
                 for d in DRONES}
    assert per_drone["drone1"] == per_drone["drone2"] and {"pose", "odom", "forces"} <= per_drone["drone1"]
    for d in DRONES:
        assert counts[f"/asfm/{d}/pose"] == len(got[f"asfm/lab/{d}/telemetry"]), counts
