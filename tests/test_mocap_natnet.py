"""The NatNet bridge against a NatNet server written here from the published packet format.

The encoder below is this test's own (NatNet SDK PacketClient.cpp / NatNetTypes.h layout:
``uint16 id, uint16 size`` header; frame = prefix, marker sets, legacy markers, rigid bodies,
skeletons, [4.1+ assets], labeled markers, force plates, devices, suffix; 4.1+ sections
carry their byte size; 4.2+ rigid body descriptions carry an orientation offset). It fills
every section (markers, skeletons, assets, force plates, devices) so the decoder must skip
them right. Recorded packets of a real Motive (2.1, NatNet 3.0) are decoded too.
"""

from __future__ import annotations

import logging
import random
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from asfm.drivers.mocap import natnet_protocol as nn
from asfm.drivers.mocap.bodymap import parse_body_map
from asfm.drivers.mocap.natnet import NatNetBridge, NatNetOptions

DATA = Path(__file__).parent / "data" / "natnet"
VERSIONS = [(3, 0), (3, 1), (4, 0), (4, 1), (4, 2)]
GROUP = "239.255.42.99"
CLOCK_HZ = 1_000_000
LATENCY_TICKS = 5_000  # 5 ms mid-exposure → transmit


def free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ----------------------------------------------------------------------------- test encoder
def i32(*v):
    return struct.pack(f"<{len(v)}i", *v)


def f32(*v):
    return struct.pack(f"<{len(v)}f", *v)


def cstr(s):
    return s.encode() + b"\0"


def packet(msg_id, payload):
    return struct.pack("<HH", msg_id, len(payload)) + payload


class Motive:
    """Encodes what Motive sends, for one bitstream version."""

    def __init__(self, version):
        self.v = version
        self.sized = version >= (4, 1)

    def section(self, count, data):
        return i32(count) + (i32(len(data)) if self.sized else b"") + data

    def server_info(self, data_port, multicast):
        body = b"Motive".ljust(256, b"\0") + bytes([3, 1, 0, 0]) + bytes([*self.v, 0, 0])
        body += struct.pack("<Q", CLOCK_HZ) + struct.pack("<H", data_port) + bytes([multicast])
        body += socket.inet_aton(GROUP)
        return packet(1, body)

    def rb_description(self, rb_id, name, n_markers=2):
        d = cstr(name) + i32(rb_id, -1) + f32(0.0, 0.0, 0.0)
        if self.v >= (4, 2):
            d += f32(0.0, 0.0, 0.0, 1.0)
        d += i32(n_markers) + b"".join(f32(0.01 * k, 0.02, 0.03) for k in range(n_markers))
        d += i32(*([0] * n_markers))
        if self.v >= (4, 0):
            d += b"".join(cstr(f"{name}_m{k}") for k in range(n_markers))
        return d

    def model_def(self, bodies):
        sets = [(0, cstr("all") + i32(2) + cstr("m1") + cstr("m2"))]
        sets += [(1, self.rb_description(i, n)) for i, n in bodies]
        sets.append((2, cstr("skel") + i32(50) + i32(1) + self.rb_description(51, "skel_bone", 1)))
        if self.v >= (4, 0):
            sets.append((5, cstr("cam1") + f32(1, 2, 3) + f32(0, 0, 0, 1)))  # camera
        else:  # force plate: id, serial, w, l, origin, 12x12 calibration, corners, types, channels
            fp = i32(7) + cstr("FP-1") + f32(0.6, 0.4) + f32(0, 0, 0) + f32(*[0.0] * 144) + f32(*[0.0] * 12)
            fp += i32(1, 0) + i32(2) + cstr("Fx") + cstr("Fy")
            sets.append((3, fp))
        out = i32(len(sets))
        for kind, d in sets:
            out += i32(kind) + (i32(len(d)) if self.sized else b"") + d
        return packet(5, out)

    def frame(self, number, bodies, mid_ticks, params=0, latency_ticks=LATENCY_TICKS):
        """bodies: (id, (x, y, z), (qx, qy, qz, qw), tracked); transmit = mid-exposure + latency."""
        rb = b"".join(i32(i) + f32(*p) + f32(*q) + f32(0.0003) + struct.pack("<h", 1 if ok else 0)
                      for i, p, q, ok in bodies)
        out = i32(number)
        out += self.section(1, cstr("all") + i32(2) + f32(1, 2, 3) + f32(4, 5, 6))  # marker sets
        out += self.section(1, f32(7, 8, 9))  # legacy other markers
        out += self.section(len(bodies), rb)
        bone = i32(51) + f32(9, 9, 9) + f32(0, 0, 0, 1) + f32(0.0) + struct.pack("<h", 1)
        out += self.section(1, i32(50, 1) + bone)  # one skeleton of one bone
        if self.sized:  # assets: id, 1 rigid body (38 bytes), 1 marker (26 bytes)
            marker = i32(61) + f32(1, 1, 1) + f32(0.01) + struct.pack("<h", 0) + f32(0)
            asset = i32(60, 1) + bone + i32(1) + marker
            out += self.section(1, asset)
        lm = b"".join(i32(k) + f32(1, 2, 3) + f32(0.014) + struct.pack("<h", 2) + f32(0.0001) for k in (1, 2))
        out += self.section(2, lm)  # labeled markers
        out += self.section(1, i32(7, 2) + i32(1) + f32(1.5) + i32(1) + f32(2.5))  # force plate: 2 channels
        out += self.section(1, i32(8, 1) + i32(2) + f32(0.1, 0.2))  # device: 1 channel of 2 frames
        tx = mid_ticks + latency_ticks
        out += struct.pack("<IId", 0, 0, number / 240.0) + struct.pack("<QQQ", mid_ticks, tx - 100, tx)
        if self.v >= (4, 1):
            out += struct.pack("<II", 12, 34)
        out += struct.pack("<h", params) + i32(0)
        return packet(7, out)


# Y-up bodies: id, Motive name, position, quaternion, tracked
SQ = 2 ** -0.5
BODIES = [
    (1, "Helmet", (1.0, 1.7, -2.0), (0.0, SQ, 0.0, SQ), True),  # 90° about Motive's up (+y)
    (2, "Drone", (0.5, 1.2, 0.5), (0.0, 0.0, 0.0, 1.0), True),
    (3, "Ped1", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0), False),  # untracked: Motive sends zeros
    (4, "Pillar", (3.0, 2.0, 1.0), (0.0, 0.0, 0.0, 1.0), True),
    (5, "Stranger", (9.0, 9.0, 9.0), (0.0, 0.0, 0.0, 1.0), True),  # not in the body map
]
BODY_MAP = {"bodies": {
    "Helmet": {"kind": "human", "name": "human"},
    "Drone": {"kind": "drone", "name": "drone1"},
    "Ped*": {"kind": "pedestrian"},
    "Pillar": {"kind": "obstacle", "shape": {"type": "cylinder", "radius_m": 0.3, "height_m": 2.5}},
}}
BODY_MAP_TOML = """
[bodies.Helmet]
kind = "human"
name = "human"
[bodies.Drone]
kind = "drone"
name = "drone1"
[bodies."Ped*"]
kind = "pedestrian"
[bodies.Pillar]
kind = "obstacle"
shape = { type = "cylinder", radius_m = 0.3, height_m = 2.5 }
"""


def frame_bodies():
    return [(i, p, q, ok) for i, _n, p, q, ok in BODIES]


def check_enu(frame):
    """The bridge's frame of BODIES: names, kinds, ENU axes, validity, shapes; Stranger left out."""
    by = {b.name: b for b in frame.bodies}
    assert set(by) == {"human", "drone1", "Ped1", "Pillar"}
    h = by["human"]
    assert h.kind == "human" and h.valid
    assert h.position == pytest.approx((1.0, 2.0, 1.7), abs=1e-6)  # (x, −z, y)
    assert h.orientation == pytest.approx((0.0, 0.0, SQ, SQ), abs=1e-6)  # yaw +90° about ENU z
    assert by["drone1"].kind == "drone" and by["drone1"].position == pytest.approx((0.5, -0.5, 1.2), abs=1e-6)
    p = by["Ped1"]
    assert p.kind == "pedestrian" and p.valid is False
    assert p.orientation == (0.0, 0.0, 0.0, 1.0)  # the zero quaternion is not passed on
    ob = by["Pillar"]
    assert ob.kind == "obstacle" and ob.shape is not None and ob.shape.radius_m == 0.3
    assert ob.position == pytest.approx((3.0, -1.0, 2.0), abs=1e-6)


# ----------------------------------------------------------------------------- decoding
def test_recorded_motive_packets_decode():
    """Packets recorded from Motive 2.1 (NatNet 3.0) by python_natnet (BSD-3, see data/natnet/README)."""
    if not DATA.is_dir():
        pytest.skip("tests/data/natnet is absent")
    _, pl = nn.split_packet((DATA / "serverinfo_packet_v3.bin").read_bytes())
    info = nn.decode_server_info(pl)
    assert info.app_name == "Motive" and info.app_version[:2] == (2, 1) and info.version == (3, 0)
    assert info.clock_hz == 3312787 and info.data_port == 1511 and info.multicast
    assert info.multicast_group == GROUP
    mid, pl = nn.split_packet((DATA / "modeldef_packet_v3.bin").read_bytes())
    assert mid == nn.NAT_MODELDEF
    md = nn.decode_model_def(pl, info.version)
    assert md.rigid_bodies == {2: "RaceQuad"} and md.datasets == 3
    mid, pl = nn.split_packet((DATA / "mocapframe_packet_v3.bin").read_bytes())
    fr = nn.decode_frame(pl, info.version)
    assert fr.frame_number == 162734 and len(fr.rigid_bodies) == 1
    rb = fr.rigid_bodies[0]
    assert rb.id == 2 and rb.valid
    assert rb.position == pytest.approx((0.1744466, 1.4471314, -0.7343040))
    assert rb.orientation == pytest.approx((-0.05459423, 0.5099482, 0.04370357, -0.8573577))
    assert fr.timestamp_s == pytest.approx(1356.117, abs=1e-3)
    assert (fr.stamp_mid_exposure, fr.stamp_transmit) == (1416497730518, 1416497748722)
    assert fr.latency_s(info.clock_hz) == pytest.approx((1416497748722 - 1416497730518) / 3312787)
    mid, pl = nn.split_packet((DATA / "mocapframe_packet_occluded_v3.bin").read_bytes())
    assert nn.decode_frame(pl, info.version).frame_number == 269007


def test_recorded_frame_through_the_bridge(tmp_path):
    """Real Motive bytes → MocapFrame: Y-up → ENU, named from the real model definition."""
    if not DATA.is_dir():
        pytest.skip("tests/data/natnet is absent")
    out = []
    bm = parse_body_map({"bodies": {"RaceQuad": {"kind": "drone", "name": "drone1"}}})
    br = NatNetBridge(NatNetOptions(multicast=False), bm, out.append)
    br._server_ip = "127.0.0.1"
    src = ("127.0.0.1", 1510)
    for name in ("serverinfo_packet_v3", "modeldef_packet_v3", "mocapframe_packet_v3"):
        br.handle((DATA / f"{name}.bin").read_bytes(), src, 100.0)
    assert br.stats.malformed == 0 and len(out) == 1
    f = out[0]
    assert f.seq == 162734 and f.source == "natnet"
    assert f.stamp_s == pytest.approx(100.0 - (1416497748722 - 1416497730518) / 3312787)
    (b,) = f.bodies
    assert b.name == "drone1" and b.kind == "drone" and b.valid
    assert b.position == pytest.approx((0.1744466, 0.7343040, 1.4471314))


@pytest.mark.parametrize("version", VERSIONS, ids=lambda v: f"{v[0]}.{v[1]}")
def test_decoder_every_version(version):
    m = Motive(version)
    _, pl = nn.split_packet(m.server_info(1511, True))
    assert nn.decode_server_info(pl).version == version
    _, pl = nn.split_packet(m.model_def([(i, n) for i, n, *_ in BODIES]))
    md = nn.decode_model_def(pl, version)
    assert md.rigid_bodies == {i: n for i, n, *_ in BODIES}
    _, pl = nn.split_packet(m.frame(4711, frame_bodies(), 10_000_000, params=0x02))
    fr = nn.decode_frame(pl, version)
    assert fr.frame_number == 4711 and fr.models_changed
    assert [(r.id, r.valid) for r in fr.rigid_bodies] == [(i, ok) for i, *_, ok in frame_bodies()]
    assert fr.rigid_bodies[0].position == pytest.approx((1.0, 1.7, -2.0))
    assert fr.latency_s(CLOCK_HZ) == pytest.approx(LATENCY_TICKS / CLOCK_HZ)


def test_old_versions_are_refused():
    with pytest.raises(nn.NatNetError, match="2.9 is not supported"):
        nn.decode_frame(b"\0" * 64, (2, 9))


def test_malformed_packets_are_counted_and_skipped(caplog):
    """Every truncation of a good frame, random bytes and bit flips: nothing raises; good frames pass."""
    m = Motive((4, 1))
    out = []
    br = NatNetBridge(NatNetOptions(multicast=False), parse_body_map(BODY_MAP), out.append)
    br._server_ip = "127.0.0.1"
    src = ("127.0.0.1", 1510)
    br.handle(m.server_info(1511, False), src, 1.0)
    br.handle(m.model_def([(i, n) for i, n, *_ in BODIES]), src, 1.0)
    good = m.frame(1, frame_bodies(), 1000)
    rng = random.Random(7)
    bad = [good[:k] for k in range(len(good))]  # every truncation, header included
    bad += [bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))) for _ in range(300)]
    bad += [struct.pack("<HH", 7, 40) + i32(5) + i32(2 ** 30) + b"\0" * 32]  # absurd count
    for _ in range(300):
        b = bytearray(good)
        b[rng.randrange(4, len(b))] ^= 1 << rng.randrange(8)
        bad.append(bytes(b))
    with caplog.at_level(logging.WARNING, logger="asfm.mocap.natnet"):
        for k, data in enumerate(bad):
            br.handle(data, src, 2.0 + k * 1e-3)
    truncated = len(good)
    assert br.stats.malformed >= truncated + 300  # each truncation and each random datagram
    assert sum("NatNet packet skipped" in r.message for r in caplog.records) <= 2  # rate-limited log
    n = len(out)
    br.handle(m.frame(100_000, frame_bodies(), 2000), src, 3.0)
    assert len(out) == n + 1 and out[-1].seq == 100_000
    check_enu(out[-1])


# ----------------------------------------------------------------------------- over UDP
class Server:
    """NatNet server on loopback: answers connect and model-definition requests, streams frames."""

    def __init__(self, version, multicast_port=None, command_port=0):
        self.m = Motive(version)
        self.cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.cmd.bind(("127.0.0.1", command_port))
        self.cmd.settimeout(0.1)
        self.data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.data.bind(("127.0.0.1", 0))
        self.multicast_port = multicast_port
        if multicast_port:
            self.data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
            self.data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        self.client = None
        self.requests = {0: 0, 4: 0, 10: 0}
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.serve, daemon=True)
        self.thread.start()

    @property
    def command_port(self):
        return self.cmd.getsockname()[1]

    def serve(self):
        while not self.stop.is_set():
            try:
                data, addr = self.cmd.recvfrom(65535)
            except (TimeoutError, OSError):
                continue
            mid = struct.unpack_from("<H", data)[0]
            self.requests[mid] = self.requests.get(mid, 0) + 1
            if mid == 0:
                self.client = addr
                self.cmd.sendto(self.m.server_info(self.multicast_port or self.data.getsockname()[1],
                                                   bool(self.multicast_port)), addr)
            elif mid == 4:
                self.cmd.sendto(self.m.model_def([(i, n) for i, n, *_ in BODIES]), addr)

    def send(self, pkt):
        if self.multicast_port:
            self.data.sendto(pkt, (GROUP, self.multicast_port))
        elif self.client:
            self.data.sendto(pkt, self.client)

    def stream(self, first, n, rate_hz=200.0):
        """n frames from frame number ``first``; returns {frame number: monotonic send time}."""
        sent = {}
        for k in range(n):
            t = time.monotonic()
            self.send(self.m.frame(first + k, frame_bodies(), int(t * CLOCK_HZ) - LATENCY_TICKS))
            sent[first + k] = t
            time.sleep(1.0 / rate_hz)
        return sent

    def close(self):
        self.stop.set()
        self.thread.join(2)
        self.cmd.close()
        self.data.close()


def multicast_on_loopback_or_skip():
    r = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        r.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        r.bind((GROUP, 0))
        mreq = socket.inet_aton(GROUP) + socket.inet_aton("127.0.0.1")
        r.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
        r.settimeout(1.0)
        s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
        s.sendto(b"probe", (GROUP, r.getsockname()[1]))
        r.recvfrom(16)
    except OSError as exc:
        pytest.skip(f"multicast on loopback does not work here: {exc!r}")
    finally:
        r.close()
        s.close()


class Subscriber:
    """Listening Zenoh peer on loopback collecting MocapFrames (with their arrival time)."""

    def __init__(self, endpoint):
        import zenoh

        from asfm.drivers.zenoh_io import make_config
        from asfm.schemas import Keys

        self.frames = []
        self.lock = threading.Lock()
        self.session = zenoh.open(make_config("listen", endpoint=endpoint))
        self.sub = self.session.declare_subscriber(Keys().mocap, self.on)

    def on(self, sample):
        from asfm.schemas import MocapFrame, decode

        f = decode(MocapFrame, sample.payload.to_bytes())
        with self.lock:
            self.frames.append((time.monotonic(), f))

    def close(self):
        self.sub.undeclare()
        self.session.close()


@pytest.mark.integration
@pytest.mark.parametrize("mode,version", [("unicast", (4, 1)), ("unicast", (3, 1)), ("multicast", (4, 2))])
def test_bridge_process_publishes_enu_frames(mode, version, tmp_path):
    """asfm mocap natnet as a process: NatNet UDP in, MocapFrames on Zenoh out, decoded here."""
    if mode == "multicast":
        multicast_on_loopback_or_skip()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bm = tmp_path / "bodies.toml"
    bm.write_text(BODY_MAP_TOML)
    mport = free_port(socket.SOCK_DGRAM) if mode == "multicast" else None
    srv = Server(version, multicast_port=mport)
    sub = Subscriber(endpoint)
    cmd = [sys.executable, "-m", "asfm.cli", "mocap", "natnet", "--server", "127.0.0.1",
           "--local", "127.0.0.1",
           "--command-port", str(srv.command_port), "--body-map", str(bm), "--zenoh-endpoint", endpoint,
           "--report-every", "0.5", "--source", "lab-motive"]
    cmd += ["--multicast-group", GROUP, "--data-port", str(mport)] if mode == "multicast" else ["--unicast"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 20
        while srv.requests[4] == 0 and time.monotonic() < deadline and proc.poll() is None:
            srv.stream(1, 5)  # frames before the model definitions arrive are not published
        time.sleep(0.3)  # let Zenoh connect
        sent = srv.stream(1000, 200)
        time.sleep(1.0)  # one statistics line
    finally:
        proc.terminate()
        try:
            out, err = proc.communicate(timeout=10)
        finally:
            sub.close()
            srv.close()
    assert proc.returncode in (0, -15), err[-3000:]
    frames = [(t, f) for t, f in sub.frames if f.seq >= 1000]
    assert len(frames) >= 150, f"{len(frames)} frames of 200 reached Zenoh\n{err[-3000:]}"
    for t_here, f in frames:
        assert f.source == "lab-motive"
        # stamp = reception in the bridge − the server's 5 ms latency: after the send, before here
        assert sent[f.seq] - 0.005 - 1e-3 <= f.stamp_s <= t_here - 0.005 + 1e-3
    check_enu(frames[-1][1])
    seqs = [f.seq for _, f in frames]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert err.count("'Stranger' is not in the body map") == 1, err[-3000:]
    assert "input" in err and "Hz" in err  # the input-rate line
    if mode == "unicast":
        assert srv.requests.get(10, 0) >= 1  # keep-alives


def test_reconnect_after_server_restart_with_restarted_counter():
    """The server goes away (silence > timeout) and comes back on the same port from frame 1."""
    out = []
    srv = Server((4, 1))
    port = srv.command_port
    opts = NatNetOptions(server="127.0.0.1", multicast=False, command_port=port, timeout_s=0.3, retry_s=0.1,
                         report_s=0)
    br = NatNetBridge(opts, parse_body_map(BODY_MAP), out.append).open()
    stop = threading.Event()
    th = threading.Thread(target=br.run, args=(stop,), daemon=True)
    th.start()
    try:
        deadline = time.monotonic() + 10
        while not out and time.monotonic() < deadline:
            srv.stream(50_000, 5)
        srv.stream(50_005, 20)
        srv.close()
        time.sleep(1.0)  # silence: the bridge notices and keeps asking to connect
        assert br.stats.reconnects >= 1 and br.server_info is None
        srv = Server((4, 1), command_port=port)
        deadline = time.monotonic() + 10
        while not any(f.seq < 100 for f in out) and time.monotonic() < deadline:
            srv.stream(1, 5)
        srv.stream(6, 20)
        time.sleep(0.2)
    finally:
        stop.set()
        th.join(5)
        br.close()
        srv.close()
    before = [f.seq for f in out if f.seq >= 50_000]
    after = [f.seq for f in out if f.seq < 50_000]
    assert before and after, (before[:3], after[:3])
    assert after[-1] == 25 and after == sorted(after)
    check_enu(out[-1])
    assert br.stats.malformed == 0


def test_restarted_counter_without_silence_is_accepted():
    """A server restart faster than the time-out: the counter jumps back; the bridge follows it."""
    m = Motive((4, 1))
    out = []
    br = NatNetBridge(NatNetOptions(multicast=False), parse_body_map(BODY_MAP), out.append)
    br._server_ip = "127.0.0.1"
    src = ("127.0.0.1", 1510)
    br.handle(m.server_info(1511, False), src, 1.0)
    br.handle(m.model_def([(i, n) for i, n, *_ in BODIES]), src, 1.0)
    for k, fn in enumerate([5000, 5001, 5003, 5003, 4999, 1, 2]):
        br.handle(m.frame(fn, frame_bodies(), 1000), src, 2.0 + k)
    assert [f.seq for f in out] == [5000, 5001, 5003, 1, 2]
    assert (br.stats.dropped, br.stats.duplicates, br.stats.restarts) == (1, 2, 1)


@pytest.mark.integration
@pytest.mark.slow
def test_print_mode_shows_enu_axes_without_zenoh(tmp_path):
    """The lab's axis check: --no-zenoh --print shows the converted pose and yaw, no daemon needed."""
    bm = tmp_path / "bodies.toml"
    bm.write_text(BODY_MAP_TOML)
    srv = Server((4, 1))
    proc = subprocess.Popen([sys.executable, "-m", "asfm.cli", "mocap", "natnet", "--unicast",
                             "--command-port", str(srv.command_port), "--body-map", str(bm),
                             "--no-zenoh", "--print", "--duration", "4"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 8
        while proc.poll() is None and time.monotonic() < deadline:
            srv.stream(1 + int(time.monotonic() * 1000) % 100_000, 10)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
        srv.close()
    assert proc.returncode == 0, err[-2000:]
    line = next(ln for ln in out.splitlines() if "human(human)" in ln)
    assert "human(human) x=+1.000 y=+2.000 z=+1.700 yaw=+90°" in line
    assert "Ped1(pedestrian, untracked)" in line


def test_frames_without_server_info_warn_then_forced_version_decodes(caplog):
    """A multicast stream whose command channel never answers: one clear warning; --natnet-version helps."""
    m = Motive((4, 1))
    src = ("127.0.0.1", 1511)
    out = []
    br = NatNetBridge(NatNetOptions(multicast=False), parse_body_map(BODY_MAP), out.append)
    br._server_ip = "127.0.0.1"
    with caplog.at_level(logging.WARNING, logger="asfm.mocap.natnet"):
        for k in range(10):
            br.handle(m.frame(k + 1, frame_bodies(), 1000), src, 1.0 + k)
            br.housekeeping(1.0 + k)
    assert not out and br.stats.waiting == 10
    assert sum("no NAT_SERVERINFO answers" in r.message for r in caplog.records) == 1
    br = NatNetBridge(NatNetOptions(multicast=False, version=(4, 1)), parse_body_map(BODY_MAP), out.append)
    br._server_ip = "127.0.0.1"
    br.handle(m.model_def([(i, n) for i, n, *_ in BODIES]), src, 1.0)
    br.handle(m.frame(7, frame_bodies(), 1000), src, 2.0)
    assert [f.seq for f in out] == [7]
    check_enu(out[0])


@pytest.mark.parametrize("version", [(3, 1), (4, 0), (4, 1)], ids=lambda v: f"{v[0]}.{v[1]}")
def test_simulated_motive_decodes_with_the_natnet_client_too(version):
    """asfm.sim.natnet_feed's packets, read by a third-party decoder (natnet 0.3, PyPI)."""
    pytest.importorskip("natnet")
    from natnet.data_descriptions import DataDescriptions
    from natnet.data_frame import DataFrame
    from natnet.packet_buffer import PacketBuffer
    from natnet.version import Version

    from asfm.sim.natnet_feed import NatNetServer

    srv = NatNetServer(version=version)
    try:
        pkt = srv.frame_packet(42, [("a", (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0), True),
                                    ("b", (4.0, 5.0, 6.0), (0.0, 0.0, 0.0, 1.0), False)], 100.0, 100.005)
        df = DataFrame.read_from_buffer(PacketBuffer(pkt[4:]), Version(*version))
        md = DataDescriptions.read_from_buffer(PacketBuffer(srv.model_def()[4:]), Version(*version))
    finally:
        srv.close()
    assert df.prefix.frame_number == 42
    assert [(r.id_num, r.pos, r.tracking_valid) for r in df.rigid_bodies] == [
        (1, (1.0, 2.0, 3.0), True), (2, (4.0, 5.0, 6.0), False)]
    ticks = df.suffix.stamp_transmit - df.suffix.stamp_camera_mid_exposure
    assert ticks == pytest.approx(0.005 * srv.clock_hz, abs=2)
    assert [(r.id_num, r.name) for r in md.rigid_bodies] == [(1, "a"), (2, "b")]


# ----------------------------------------------------------------------------- faults (a hostile lab)
def described_bridge(opts=None, out=None):
    """A bridge fed by hand (times are arguments: a fake clock), the server described at t = 0."""
    m = Motive((4, 1))
    out = [] if out is None else out
    opts = opts or NatNetOptions(multicast=False, report_s=0)
    br = NatNetBridge(opts, parse_body_map(BODY_MAP), out.append)
    br._server_ip = "127.0.0.1"
    br.housekeeping(0.0)
    br.handle(m.server_info(1511, False), ("127.0.0.1", 1510), 0.0)
    br.handle(m.model_def([(i, n) for i, n, *_ in BODIES]), ("127.0.0.1", 1510), 0.0)
    return m, br, out


def natnet_warnings(caplog, text):
    lines = [r.getMessage() for r in caplog.records if r.name == "asfm.mocap.natnet"]
    return [ln for ln in lines if text in ln]


def test_server_gone_after_a_reconnect_is_said_absent_not_unanswered(caplog):
    """Frames before the server info (at start), a stream, then the server gone: the warning says
    nothing arrives (not "frames arrive but no NAT_SERVERINFO"); frames without answers later are
    said as such."""
    m = Motive((4, 1))
    out = []
    opts = NatNetOptions(multicast=False, timeout_s=1.0, warn_after_s=3.0, warn_every_s=30.0, report_s=0)
    br = NatNetBridge(opts, parse_body_map(BODY_MAP), out.append)
    br._server_ip = "127.0.0.1"
    src = ("127.0.0.1", 1510)
    with caplog.at_level(logging.INFO, logger="asfm.mocap.natnet"):
        br.housekeeping(0.0)
        br.handle(m.frame(1, frame_bodies(), 1000), src, 0.1)  # before the server info: held
        br.handle(m.server_info(1511, False), src, 0.2)
        br.handle(m.model_def([(i, n) for i, n, *_ in BODIES]), src, 0.3)
        assert br._waiting_since is None  # described: the frames held were published
        for k in range(2, 22):
            t = 0.3 + 0.1 * k
            br.handle(m.frame(k, frame_bodies(), 1000), src, t)
            br.housekeeping(t)
        t = 2.4
        while t < 12.0:  # the server is gone
            t += 0.1
            br.housekeeping(t)
        assert br.stats.reconnects == 1 and br.server_info is None and br._waiting_since is None
        absent = natnet_warnings(caplog, "nothing arrives from the NatNet server 127.0.0.1")
        assert len(absent) == 1, absent
        assert "127.0.0.1:1510" in absent[0]
        assert not natnet_warnings(caplog, "no NAT_SERVERINFO")
        # Frames come back but the command channel stays dark: now that is what is said.
        while t < 17.0:
            t += 0.1
            br.handle(m.frame(int(t * 10), frame_bodies(), 1000), ("127.0.0.1", 1511), t)
            br.housekeeping(t)
    unanswered = natnet_warnings(caplog, "frames arrive from 127.0.0.1 but no NAT_SERVERINFO answers")
    assert len(unanswered) == 1, unanswered
    assert len(natnet_warnings(caplog, "nothing arrives")) == 1
    assert [f.seq for f in out] == list(range(1, 22))


def test_server_absent_at_start_is_said_naming_where_the_bridge_listens(caplog):
    """No server at all: one line after warn_after_s naming the server, ports and multicast group,
    repeated only every warn_every_s (a fake clock)."""
    opts = NatNetOptions(server="10.0.0.5", local="10.0.0.2", multicast=True, warn_after_s=3.0,
                         warn_every_s=30.0, report_s=0)
    br = NatNetBridge(opts, parse_body_map(BODY_MAP), lambda f: None)
    said_at = []
    with caplog.at_level(logging.WARNING, logger="asfm.mocap.natnet"):
        for k in range(401):  # 40 s
            t = 100.0 + 0.1 * k
            n = len(natnet_warnings(caplog, "nothing arrives"))
            br.housekeeping(t)
            if len(natnet_warnings(caplog, "nothing arrives")) > n:
                said_at.append(t - 100.0)
    lines = natnet_warnings(caplog, "nothing arrives")
    assert len(said_at) == 2 and 3.0 < said_at[0] <= 3.2 and 33.0 <= said_at[1] <= 33.3, said_at
    assert "NatNet server 10.0.0.5" in lines[0] and "10.0.0.5:1510" in lines[0]
    assert "multicast 239.255.42.99:1511 via 10.0.0.2" in lines[0]


def test_server_absent_at_start_over_udp(caplog):
    """The same on real sockets: run() against a port where nothing answers (generous bound)."""
    port = free_port(socket.SOCK_DGRAM)
    opts = NatNetOptions(multicast=False, command_port=port, warn_after_s=0.2, report_s=0)
    br = NatNetBridge(opts, parse_body_map(BODY_MAP), lambda f: None).open()
    stop = threading.Event()
    th = threading.Thread(target=br.run, args=(stop,), daemon=True)
    with caplog.at_level(logging.WARNING, logger="asfm.mocap.natnet"):
        th.start()
        try:
            deadline = time.monotonic() + 20
            while not natnet_warnings(caplog, "nothing arrives") and time.monotonic() < deadline:
                time.sleep(0.05)
        finally:
            stop.set()
            th.join(5)
            host, cport = br.command_address
            br.close()
    lines = natnet_warnings(caplog, "nothing arrives")
    assert lines, [r.getMessage() for r in caplog.records]
    assert f"127.0.0.1:{port} from {host}:{cport}" in lines[0]


def test_frames_held_during_the_handshake_are_published():
    """After a reconnect, a restarted server's frames arrive before its server info and model
    definitions: none is lost, the first one asks the server at once."""
    m, br, out = described_bridge()
    src = ("127.0.0.1", 1510)
    for k in range(1, 4):
        br.handle(m.frame(50_000 + k, frame_bodies(), 1000), src, 0.1 * k)
        br.housekeeping(0.1 * k)
    br.housekeeping(2.0)  # silence > timeout_s: connect again
    assert br.server_info is None and br.stats.reconnects == 1
    sent = []
    br._send = sent.append
    for k in range(1, 6):  # the restarted server, from frame 1
        br.handle(m.frame(k, frame_bodies(), 1000), src, 2.5 + 0.01 * k)
    assert len(sent) == 1 and sent[0][:2] == struct.pack("<H", nn.NAT_CONNECT)  # asked at once
    assert br.stats.waiting == 5 and [f.seq for f in out] == [50_001, 50_002, 50_003]
    br.handle(m.server_info(1511, False), src, 2.56)
    br.handle(m.model_def([(i, n) for i, n, *_ in BODIES]), src, 2.57)
    br.handle(m.frame(6, frame_bodies(), 1000), src, 2.58)
    assert [f.seq for f in out][3:] == [1, 2, 3, 4, 5, 6]
    assert [f.stamp_s for f in out][3:5] == pytest.approx([2.51 - 0.005, 2.52 - 0.005])  # reception − latency
    check_enu(out[-1])


def test_multicast_restart_resumes_with_the_first_frame_of_the_restarted_server():
    """Motive stops (silence > timeout_s) and starts again from frame 1: every frame it sends is
    forwarded (counted by frame number, not timed)."""
    multicast_on_loopback_or_skip()
    mport = free_port(socket.SOCK_DGRAM)
    srv = Server((4, 1), multicast_port=mport)
    port = srv.command_port
    out = []
    opts = NatNetOptions(server="127.0.0.1", multicast=True, multicast_group=GROUP, data_port=mport,
                         command_port=port, timeout_s=0.3, retry_s=0.5, report_s=0)
    br = NatNetBridge(opts, parse_body_map(BODY_MAP), out.append).open()
    stop = threading.Event()
    th = threading.Thread(target=br.run, args=(stop,), daemon=True)
    th.start()
    try:
        deadline = time.monotonic() + 10
        while not out and time.monotonic() < deadline:
            srv.stream(50_000, 5)
        srv.stream(50_005, 20)
        srv.close()
        time.sleep(1.0)  # > timeout_s: the bridge connects again (a slow machine may take the other path)
        srv = Server((4, 1), multicast_port=mport, command_port=port)
        srv.stream(1, 100)
        deadline = time.monotonic() + 10
        while not any(f.seq == 100 for f in out) and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        stop.set()
        th.join(5)
        br.close()
        srv.close()
    after = [f.seq for f in out if f.seq < 50_000]
    assert after and after == sorted(after), after[:5]
    lost = 100 - len(set(after))
    assert after[0] == 1 and lost <= 2, (after[:5], lost, br.stats.line())


def test_garbage_is_not_counted_as_input(caplog):
    """Undecodable packets (a frame header with junk, short datagrams) have their own counter and
    rate; the input rate counts decoded frames only; another host's datagrams are foreign."""
    m, br, out = described_bridge()
    src = ("127.0.0.1", 1511)
    br.stats.tick_rate(0.0)
    with caplog.at_level(logging.WARNING, logger="asfm.mocap.natnet"):
        for k in range(10):
            br.handle(m.frame(k + 1, frame_bodies(), 1000), src, 0.1 * (k + 1))
        for k in range(50):
            junk = struct.pack("<HH", nn.NAT_FRAMEOFDATA, 10) + b"\xff" * 10 if k % 2 else b"\x07"
            br.handle(junk, src, 0.5 + 0.01 * k)
        br.handle(m.frame(11, frame_bodies(), 1000), ("10.9.9.9", 1511), 0.9)
    assert br.stats.tick_rate(1.0) == pytest.approx(10.0)
    assert br.stats.garbage_hz == pytest.approx(50.0)
    assert (br.stats.packets, br.stats.malformed, br.stats.foreign, len(out)) == (10, 50, 1, 10)
    line = br.stats.line()
    assert "input 10.0 Hz" in line and "malformed 50 (50.0/s)" in line and "foreign 1" in line
    assert len(natnet_warnings(caplog, "NatNet packet skipped")) == 1  # its own line, rate-limited


def test_frames_older_than_the_daemons_limit_are_dropped_saying_so(caplog):
    """One limit: the bridge's default is the daemon's tracker.max_stamp_offset_s; a frame older
    than it (server latency here) is dropped with one rate-limited line giving age and limit."""
    from asfm.daemon.config import TrackerSection
    from asfm.schemas import defaults

    assert NatNetOptions().max_age_s == TrackerSection().max_stamp_offset_s == defaults.MAX_STAMP_OFFSET_S
    m, br, out = described_bridge()
    src = ("127.0.0.1", 1511)
    with caplog.at_level(logging.WARNING, logger="asfm.mocap.natnet"):
        br.handle(m.frame(1, frame_bodies(), 1000, latency_ticks=int(0.3 * CLOCK_HZ)), src, 1.0)
        for k in range(100):  # 0.7 s old each: the daemon would drop them all
            br.handle(m.frame(2 + k, frame_bodies(), 1000, latency_ticks=int(0.7 * CLOCK_HZ)), src,
                      1.0 + 0.01 * k)
        br.handle(m.frame(200, frame_bodies(), 1000), src, 2.5)
    assert [f.seq for f in out] == [1, 200] and out[0].stamp_s == pytest.approx(0.7)
    assert br.stats.too_old == 100
    lines = natnet_warnings(caplog, "dropped")
    assert len(lines) == 1, lines
    assert "NatNet frame 2 dropped: 0.700 s old" in lines[0] and "0.5 s limit" in lines[0]
