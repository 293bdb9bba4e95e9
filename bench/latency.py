"""End-to-end latency of the daemon, measured from outside its process, against the bare hop.

One run, two measurements on the same machine, same payloads, same 240 Hz rate:

1. Bare hop: a child process subscribes to the mocap key the way the daemon does (Zenoh
   callback → batched hand-off → asyncio loop) and, for every frame, sends one UDP datagram
   back. Latency = frame publication → datagram received here.
2. Daemon: ``asfm run`` as a child process, flying a simulated PX4 in FOLLOW, with 30
   pedestrians and 10 obstacles in every frame. A UDP tap between the daemon and the simulated
   vehicle timestamps every SET_POSITION_TARGET_LOCAL_NED the daemon sends; the telemetry of
   the same tick names the mocap frame it used (matched on the float32 velocity). Latency =
   that frame's publication → the setpoint datagram received here.

Both measurements use the same clocks: CLOCK_REALTIME read just before the frame is handed to
Zenoh, and the kernel's receive timestamp of the datagram (SO_TIMESTAMPNS), so the bench's own
threads (publisher, tap, telemetry decoding) waiting for this process's GIL add nothing to
either figure. The simulated vehicle runs in its own process for the same reason; it shares
its true pose with the publisher through shared memory.

With ``--pm-qos`` both measurements are repeated while a PM QoS request for 0 µs of CPU
wake-up latency is held (what ``control.cpu_latency_us = 0`` in ``deploy/asfm.toml`` makes
the deployed daemon do; the request is system-wide, so the bare hop gets it too).

Run: python bench/latency.py [--seconds 20] [--json out.json] [--pm-qos]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import multiprocessing as mp
import os
import socket
import struct
import subprocess
import sys
import threading
import time

import numpy as np

RATE_HZ = 240.0
N_PED = 30
N_OBST = 10


def free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cpu_seconds(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        parts = f.read().rsplit(")", 1)[1].split()
    return (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK")


SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # = SCM_TIMESTAMPNS on Linux


def stamped_socket() -> socket.socket:
    """A UDP socket on loopback whose datagrams carry the kernel's receive time."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    return s


def recv_stamped(sock: socket.socket, n: int = 4096) -> tuple[bytes, tuple, float]:
    """(data, sender, kernel receive time in CLOCK_REALTIME seconds)."""
    data, anc, _flags, addr = sock.recvmsg(n, socket.CMSG_SPACE(16))
    for level, kind, raw in anc:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
            sec, nsec = struct.unpack("qq", raw[:16])
            return data, addr, sec + nsec * 1e-9
    return data, addr, time.time()  # no stamp (not Linux): the next best thing


def stats(xs_ms: list[float]) -> dict:
    a = np.asarray(xs_ms)
    return {"n": int(a.size), "p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(a.max())}


# ----------------------------------------------------------------------------- world
class Scene:
    """Cheap kinematic crowd for the frames: the point is the payload, not the physics."""

    def __init__(self, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        self.ped = rng.uniform(-8, 8, (N_PED, 2))
        self.ped[:, 0] = np.where(np.abs(self.ped[:, 0]) < 2.5, self.ped[:, 0] + 6, self.ped[:, 0])
        ang = rng.uniform(0, 2 * math.pi, N_PED)
        self.vel = np.c_[np.cos(ang), np.sin(ang)] * 1.0
        self.obst = rng.uniform(-9, 9, (N_OBST, 2))
        self.obst[:, 1] = np.where(np.abs(self.obst[:, 1]) < 6, self.obst[:, 1] + 12, self.obst[:, 1])
        self.t = 0.0

    def step(self, dt: float) -> None:
        self.t += dt
        self.ped += self.vel * dt
        out = np.abs(self.ped) > 9
        self.vel[out] *= -1

    def human(self) -> tuple[float, float]:
        w = 1.0 / 4.0  # 1 m/s on a 4 m circle
        return 4 * math.cos(w * self.t), 4 * math.sin(w * self.t)


def make_frame(scene: Scene, seq: int, drone_pos, drone_q):
    from asfm.schemas import Body, Cylinder, MocapFrame

    hx, hy = scene.human()
    bodies = [Body(name="human", kind="human", position=(hx, hy, 1.7)),
              Body(name="drone1", kind="drone", position=tuple(map(float, drone_pos)),
                   orientation=tuple(map(float, drone_q)))]
    bodies += [Body(name=f"ped{i}", kind="pedestrian", position=(float(p[0]), float(p[1]), 1.7))
               for i, p in enumerate(scene.ped)]
    bodies += [Body(name=f"obst{i}", kind="obstacle", position=(float(o[0]), float(o[1]), 0.0),
                    shape=Cylinder(radius_m=0.3, height_m=2.5)) for i, o in enumerate(scene.obst)]
    return MocapFrame(seq=seq, stamp_s=time.monotonic(), source="bench", bodies=bodies)


class Publisher(threading.Thread):
    """Publishes frames at RATE_HZ; records each frame's publication time by seq."""

    def __init__(self, session, key: str, drone_state) -> None:
        super().__init__(daemon=True)
        from asfm.drivers.zenoh_io import MocapPublisher
        from asfm.schemas import encode

        self.encode = encode
        self.pub = MocapPublisher(session, key)  # what the bridges and the simulated feed publish with
        self.scene = Scene()
        self.drone_state = drone_state
        self.sent: dict[int, float] = {}
        self.stop = threading.Event()

    def build(self, seq: int):
        """The frame of sequence number ``seq`` (the scene has just stepped)."""
        p, q = self.drone_state()
        return make_frame(self.scene, seq, p, q)

    def run(self) -> None:
        period = 1.0 / RATE_HZ
        nxt = time.monotonic()
        seq = 0
        while not self.stop.is_set():
            seq += 1
            self.scene.step(period)
            data = self.encode(self.build(seq))
            t = time.time()  # CLOCK_REALTIME, the clock of the kernel's receive stamps
            self.pub.put(data)
            self.sent[seq] = t
            self.sent_bytes = len(data)
            nxt += period
            d = nxt - time.monotonic()
            if d > 0:
                time.sleep(d)
            else:
                nxt = time.monotonic()


# ----------------------------------------------------------------------------- bare hop
def hop_echo_main(endpoint: str, udp_port: int) -> None:
    """Child: the daemon's receive path (callback → BatchHandoff → loop), one datagram per frame."""
    from asfm.drivers.zenoh_io import BatchHandoff, make_config, open_session
    from asfm.schemas import Keys, MocapFrame, decode

    out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    async def main() -> None:
        loop = asyncio.get_running_loop()

        def drain(items) -> None:
            for data in items:
                f = decode(MocapFrame, data)
                out.sendto(f.seq.to_bytes(8, "little"), ("127.0.0.1", udp_port))

        h = BatchHandoff(loop, drain)
        with open_session(make_config("listen", endpoint=endpoint)) as s:
            _sub = s.declare_subscriber(Keys().mocap, lambda smp: h.push(smp.payload.to_bytes()))
            await asyncio.sleep(1e9)

    asyncio.run(main())


def measure_hop(seconds: float) -> dict:
    import zenoh

    from asfm.drivers.zenoh_io import make_config
    from asfm.schemas import Keys

    ep = f"tcp/127.0.0.1:{free_port()}"
    rx = stamped_socket()
    rx.settimeout(0.5)
    child = subprocess.Popen([sys.executable, __file__, "--hop-echo", ep, str(rx.getsockname()[1])])
    try:
        time.sleep(1.0)
        with zenoh.open(make_config("connect", endpoint=ep)) as s:
            pub = Publisher(s, Keys().mocap_for("bench"), lambda: ((0.0, 0.0, 1.8), (0, 0, 0, 1)))
            got: dict[int, float] = {}
            pub.start()
            t_end = time.monotonic() + seconds
            while time.monotonic() < t_end:
                try:
                    data, _, t_rx = recv_stamped(rx, 64)
                except TimeoutError:
                    continue
                got[int.from_bytes(data, "little")] = t_rx
            pub.stop.set()
            pub.join()
    finally:
        child.terminate()
        child.wait(5)
    lat = [(got[k] - pub.sent[k]) * 1e3 for k in got if k in pub.sent and k > RATE_HZ]  # skip warm-up
    return stats(lat)


# ----------------------------------------------------------------------------- daemon
class Tap(threading.Thread):
    """UDP proxy daemon ⇄ simulated vehicle; timestamps the daemon's setpoint datagrams."""

    def __init__(self, daemon_port: int) -> None:
        super().__init__(daemon=True)
        from pymavlink.dialects.v20 import common as mavlink2

        self.mav = mavlink2.MAVLink(None)
        self.mav.robust_parsing = True
        self.vehicle_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.vehicle_side.bind(("127.0.0.1", 0))
        self.daemon_side = stamped_socket()
        self.daemon_addr = ("127.0.0.1", daemon_port)
        self.vehicle_addr = None
        self.setpoints: list[tuple[float, tuple]] = []
        self.stop = threading.Event()

    @property
    def port(self) -> int:
        return self.vehicle_side.getsockname()[1]

    def run(self) -> None:
        import select

        while not self.stop.is_set():
            r, _, _ = select.select([self.vehicle_side, self.daemon_side], [], [], 0.2)
            for sock in r:
                if sock is self.daemon_side:
                    data, addr, now = recv_stamped(sock)
                else:
                    data, addr = sock.recvfrom(4096)
                if sock is self.vehicle_side:
                    self.vehicle_addr = addr
                    self.daemon_side.sendto(data, self.daemon_addr)
                else:
                    if self.vehicle_addr is not None:
                        self.vehicle_side.sendto(data, self.vehicle_addr)
                    for m in self.mav.parse_buffer(data) or []:
                        if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                            key = tuple(np.float32([m.vx, m.vy, m.vz]).tolist())
                            self.setpoints.append((now, key))


def vehicle_main(url: str, pose, stop, battery_drain_pct_per_s: float | None = None) -> None:
    """Child process: the simulated PX4, its true pose written to shared memory at 500 Hz.
    ``battery_drain_pct_per_s`` (None: the simulator's default) for runs longer than its battery."""
    from asfm.sim.vehicle import SimVehicle

    kw = {} if battery_drain_pct_per_s is None else {"battery_drain_pct_per_s": battery_drain_pct_per_s}
    with SimVehicle(url, autopilot="px4", home_enu=(4.0, -1.2, 0.0), **kw) as sim:
        while not stop.is_set():
            st = sim.true_state()
            pose[:] = (*st.position, *st.orientation)
            time.sleep(0.002)


def take_off_to_follow(session, keys, operator: str, state) -> None:
    """Ask the daemon to take off; wait up to 30 s until ``state()`` (its telemetry) is FOLLOW."""
    from asfm.schemas import ControlRequest, encode

    req = encode(ControlRequest(command="takeoff", operator=operator, stamp_s=time.time(),
                                seq=time.time_ns()))
    for r in session.get(keys.control, payload=req, timeout=3.0):
        print("takeoff:", r.ok.payload.to_bytes() if r.ok else r.err, file=sys.stderr)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and state() != "FOLLOW":
        time.sleep(0.1)
    if state() != "FOLLOW":
        raise SystemExit(f"daemon never reached FOLLOW (state {state() or '?'})")


def measure_daemon(seconds: float, cpu_latency_us: int = -1, daemon_cmd: list[str] | None = None) -> dict:
    """The daemon's end-to-end latency; ``daemon_cmd`` replaces ``python -m asfm.cli`` (the
    instrumented daemon of bench/latency_breakdown.py)."""
    import zenoh

    from asfm.drivers.zenoh_io import make_config
    from asfm.schemas import Keys, Telemetry, decode

    ep = f"tcp/127.0.0.1:{free_port()}"
    dport = free_port(socket.SOCK_DGRAM)
    tap = Tap(dport)
    tap.start()
    daemon = subprocess.Popen((daemon_cmd or [sys.executable, "-m", "asfm.cli"])
                              + ["run", "--zenoh-endpoint", ep, "--mavlink-url", f"udpin:127.0.0.1:{dport}",
                                 "--log-level", "WARNING", "--cpu-latency-us", str(cpu_latency_us)])
    keys = Keys()
    tel: list[Telemetry] = []
    try:
        ctx = mp.get_context("spawn")
        pose, stop = ctx.Array("d", [4.0, -1.2, 0.0, 0.0, 0.0, 0.0, 1.0]), ctx.Event()
        sim = ctx.Process(target=vehicle_main, args=(f"udpout:127.0.0.1:{tap.port}", pose, stop), daemon=True)
        sim.start()
        try:
            time.sleep(2.5)
            with zenoh.open(make_config("connect", endpoint=ep, connect_timeout_ms=5000)) as s:
                def drone():
                    p = pose[:]
                    return tuple(p[:3]), tuple(p[3:])

                pub = Publisher(s, keys.mocap_for("bench"), drone)
                _sub = s.declare_subscriber(keys.telemetry, lambda smp: tel.append(
                    decode(Telemetry, smp.payload.to_bytes())))
                pub.start()
                time.sleep(2.0)
                take_off_to_follow(s, keys, "bench", lambda: tel[-1].state if tel else "")
                time.sleep(2.0)  # settle
                n0, sp0 = len(tel), len(tap.setpoints)
                c0, w0 = cpu_seconds(daemon.pid), time.monotonic()
                time.sleep(seconds)
                c1, w1 = cpu_seconds(daemon.pid), time.monotonic()
                window_tel, window_sp = tel[n0:], tap.setpoints[sp0:]
                pub.stop.set()
                pub.join()
        finally:
            stop.set()
            sim.join(5)
    finally:
        daemon.terminate()
        daemon.wait(10)
        tap.stop.set()
    by_key: dict[tuple, float] = {}
    for t_recv, key in window_sp:
        by_key.setdefault(key, t_recv)
    lat, inside = [], []
    for t in window_tel:
        if t.setpoint is None or t.state != "FOLLOW":
            continue
        e, n, u = t.setpoint.velocity
        key = tuple(np.float32([n, e, -u]).tolist())
        if key in by_key and t.frame_seq in pub.sent:
            lat.append((by_key[key] - pub.sent[t.frame_seq]) * 1e3)
            if t.latency_ms is not None:
                inside.append(t.latency_ms)
    out = stats(lat)
    out["matched"] = len(lat)
    out["setpoints_in_window"] = len(window_sp)
    out["daemon_cpu_pct"] = 100.0 * (c1 - c0) / (w1 - w0)
    out["daemon_reported_p50_ms"] = float(np.percentile(inside, 50)) if inside else None
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--json", default=None)
    ap.add_argument("--pm-qos", action="store_true", help="repeat both with a 0 µs PM QoS request held")
    ap.add_argument("--hop-echo", nargs=2, metavar=("ENDPOINT", "UDP_PORT"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.hop_echo:
        hop_echo_main(a.hop_echo[0], int(a.hop_echo[1]))
        return
    runs = [("", -1)]
    if a.pm_qos:
        runs.append((" (PM QoS 0 µs)", 0))
    res = {"rate_hz": RATE_HZ, "pedestrians": N_PED, "obstacles": N_OBST,
           "target": "end-to-end p99 <= 1 ms and <= 10x the bare hop"}
    print(f"{'':28}{'n':>7}{'p50 ms':>9}{'p99 ms':>9}{'max ms':>9}")
    for label, us in runs:
        from asfm.daemon.cpu_latency import CpuLatencyRequest

        with CpuLatencyRequest(us) as req:
            if us >= 0 and not req.status.startswith("held"):
                print(f"PM QoS run skipped: {req.status}")
                continue
            hop = measure_hop(min(a.seconds, 10.0))
            e2e = measure_daemon(a.seconds, us)
        key = "pm_qos" if us >= 0 else "default"
        res[key] = {"bare_hop": hop, "daemon": e2e, "ratio_p50": e2e["p50_ms"] / hop["p50_ms"],
                    "ratio_p99": e2e["p99_ms"] / hop["p99_ms"]}
        for name, r in (("bare hop" + label, hop), ("daemon e2e" + label, e2e)):
            print(f"{name:28}{r['n']:7d}{r['p50_ms']:9.3f}{r['p99_ms']:9.3f}{r['max_ms']:9.3f}")
        print(f"ratio e2e/hop{label}: p50 {res[key]['ratio_p50']:.1f}x  p99 {res[key]['ratio_p99']:.1f}x; "
              f"daemon CPU {e2e['daemon_cpu_pct']:.0f}% of one core")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
