"""What a drone daemon costs on a site of several drones (issue #27): its CPU at 240 Hz mocap with
1, 3 and 10 drones on the site, and the bandwidth each drone adds.

    python bench/bench_site_cost.py --rounds 3 --seconds 20 --drones 1,3,10

Each arm is ``bench/latency.py``'s daemon (``asfm run`` flying a simulated PX4 in FOLLOW, 240 Hz
frames of the human, this drone, 30 pedestrians and 10 cylinders) on a site of N drones: the
frames also carry the other N − 1 drones (hovering on a ring 8 m out, with 2 mm of mocap noise)
and their N − 1 people, and each other drone's daemon is stood in for by a publisher of its
Telemetry at 50 Hz on ``asfm/<site>/<name>/telemetry``: the daemon under test's own latest
telemetry (so as large as a real daemon's: forces, prediction, its neighbours) with the other
drone's name, pose, velocity and setpoint. The daemon under test is configured with
``[drones] names`` = all N, so it tracks, shares with and guards against every one.

The daemon's CPU is read from /proc over ``--seconds`` once it follows. The arms run in turn,
in rotated order round by round, so a drift of the machine's speed falls on all of them; the
figure is the median over the rounds of each arm's CPU against the single-drone arm's of the
same round. Bandwidth per drone: its share of the mocap (its own body and its person's in each
frame, at the frame rate) and its telemetry, the encoded sizes the daemon receives and sends.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgspec
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import latency as L  # noqa: E402  (the daemon arm's pieces: scene, frames, vehicle, take-off)

TELEMETRY_HZ = 50.0
RING_M = 8.0


def names(n: int) -> list[str]:
    return [f"drone{k + 1}" for k in range(n)]


def config_text(n: int) -> str:
    """The daemon's TOML: a site, its geofence and, with other drones, ``[drones] names``."""
    site = ('site = "lab"\ndrone = "drone1"\n\n[model.guards]\nfence_min = [-20.0, -20.0, 0.0]\n'
            "fence_max = [20.0, 20.0, 5.0]\n")
    if n > 1:
        site += "\n[drones]\nnames = [" + ", ".join(f'"{d}"' for d in names(n)) + "]\n"
    return site


def others(n: int, t: float) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(name, position, velocity) of drones 2..n hovering on the ring, drifting slowly round it."""
    out = []
    for k in range(1, n):
        a = 2 * math.pi * k / max(n - 1, 1) + 0.05 * t
        p = np.array([RING_M * math.cos(a), RING_M * math.sin(a), 1.5])
        v = 0.05 * RING_M * np.array([-math.sin(a), math.cos(a), 0.0])
        out.append((f"drone{k + 1}", p, v))
    return out


class SitePublisher(L.Publisher):
    """latency.Publisher's frames plus the other drones and their people; the other daemons'
    telemetry at 50 Hz from a second thread."""

    def __init__(self, session, keys, drone_state, n: int, template=lambda: None) -> None:
        super().__init__(session, keys.mocap_for("bench"), drone_state)
        self.template = template  # → the latest Telemetry of the daemon under test, or None
        from asfm.schemas import Keys

        self.n = n
        self.rng = np.random.default_rng(1)
        self.tel_pubs = {d: session.declare_publisher(Keys(keys.site, d).telemetry) for d in names(n)[1:]}
        self.tel_bytes: list[int] = []
        self._tel = threading.Thread(target=self._telemetry, daemon=True)

    def start(self) -> None:
        super().start()
        self._tel.start()

    def build(self, seq: int):
        """latency.Publisher's frame with the other drones and their people added."""
        from asfm.schemas import Body

        frame = super().build(seq)
        extra = []
        for k, (name, pos, _v) in enumerate(others(self.n, self.scene.t)):
            pos = pos + self.rng.normal(0, 0.002, 3)
            extra.append(Body(name=name, kind="drone", position=tuple(map(float, pos))))
            extra.append(Body(name=f"human{k + 2}", kind="pedestrian",
                              position=(float(pos[0]) + 1.0, float(pos[1]), 1.7)))
        return msgspec.structs.replace(frame, bodies=list(frame.bodies) + extra)

    def _telemetry(self) -> None:
        from asfm.schemas import Setpoint, Telemetry

        period = 1.0 / TELEMETRY_HZ
        nxt = time.monotonic()
        seq = 0
        while not self.stop.is_set():
            seq += 1
            for name, pos, vel in others(self.n, self.scene.t):
                v = tuple(map(float, vel))
                # as large as a real daemon's: the daemon under test's own latest telemetry (forces,
                # prediction, its neighbours, …) with this drone's name, pose and command
                base = self.template() or Telemetry(state="FOLLOW")
                msg = msgspec.structs.replace(
                    base, state="FOLLOW", source=name, seq=seq, stamp_s=time.monotonic(), frame_seq=seq,
                    drone_position=tuple(map(float, pos)), drone_velocity=v, setpoint=Setpoint(velocity=v),
                    setpoint_raw=v, guards=[])
                data = self.encode(msg)
                self.tel_pubs[name].put(data)
                self.tel_bytes.append(len(data))
            nxt += period
            d = nxt - time.monotonic()
            if d > 0:
                time.sleep(d)
            else:
                nxt = time.monotonic()


def wait_listening(ep: str, proc: subprocess.Popen, timeout_s: float = 30.0) -> None:
    """Until the daemon's Zenoh endpoint (tcp/HOST:PORT) accepts connections (a deadline only)."""
    host, port = ep.split("/", 1)[1].rsplit(":", 1)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"the daemon exited with {proc.returncode} before listening")
        try:
            socket.create_connection((host, int(port)), timeout=0.5).close()
            return
        except OSError:
            time.sleep(0.1)
    raise SystemExit(f"the daemon is not listening on {ep} after {timeout_s:g} s")


def measure(n: int, seconds: float) -> dict:
    """The daemon's CPU [% of one core] following on a site of n drones, and what it sent and got."""
    import zenoh

    from asfm.drivers.zenoh_io import make_config
    from asfm.schemas import Keys, Telemetry, decode

    ep = f"tcp/127.0.0.1:{L.free_port()}"
    dport = L.free_port(socket.SOCK_DGRAM)
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "daemon.toml"
        cfg.write_text(config_text(n))
        daemon = subprocess.Popen([sys.executable, "-m", "asfm.cli", "run", "--config", str(cfg),
                                   "--zenoh-endpoint", ep, "--mavlink-url", f"udpin:127.0.0.1:{dport}",
                                   "--log-level", "WARNING"])
        keys = Keys()
        tel: list[Telemetry] = []
        tel_size: list[int] = []

        def on_tel(smp) -> None:
            raw = smp.payload.to_bytes()
            tel_size.append(len(raw))
            tel.append(decode(Telemetry, raw))

        try:
            ctx = mp.get_context("spawn")
            pose, stop = ctx.Array("d", [4.0, -1.2, 0.0, 0.0, 0.0, 0.0, 1.0]), ctx.Event()
            sim = ctx.Process(target=L.vehicle_main, args=(f"udpout:127.0.0.1:{dport}", pose, stop),
                              daemon=True)
            sim.start()
            try:
                wait_listening(ep, daemon)
                with zenoh.open(make_config("connect", endpoint=ep, connect_timeout_ms=5000)) as s:
                    def drone():
                        p = pose[:]
                        return tuple(p[:3]), tuple(p[3:])

                    pub = SitePublisher(s, keys, drone, n, lambda: tel[-1] if tel else None)
                    _sub = s.declare_subscriber(keys.telemetry, on_tel)
                    pub.start()
                    time.sleep(2.0)
                    L.take_off_to_follow(s, keys, "bench", lambda: tel[-1].state if tel else "")
                    time.sleep(2.0)
                    n0 = len(tel)
                    c0, w0 = L.cpu_seconds(daemon.pid), time.monotonic()
                    time.sleep(seconds)
                    c1, w1 = L.cpu_seconds(daemon.pid), time.monotonic()
                    window = tel[n0:]
                    pub.stop.set()
                    pub.join()
            finally:
                stop.set()
                sim.join(5)
        finally:
            daemon.terminate()
            daemon.wait(10)
    seen = [len(t.drones) for t in window]
    return {
        "drones": n,
        "cpu_pct": 100.0 * (c1 - c0) / (w1 - w0),
        "follow_fraction": sum(t.state == "FOLLOW" for t in window) / max(len(window), 1),
        "neighbours_seen": int(np.median(seen)) if seen else 0,
        "frame_bytes": float(pub.sent_bytes),  # the last frame's (the same bodies in every one)
        "neighbour_telemetry_bytes": float(np.median(pub.tel_bytes)) if pub.tel_bytes else 0.0,
        "own_telemetry_bytes": float(np.median(tel_size[n0:])) if tel_size[n0:] else 0.0,
        "telemetry_hz": len(window) / (w1 - w0),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--drones", default="1,3,10", help="the site sizes, comma-separated (1 is the reference)")
    a = ap.parse_args()
    sizes = [int(x) for x in a.drones.split(",")]
    if 1 not in sizes:
        sizes = [1, *sizes]
    rows: dict[int, list[dict]] = {n: [] for n in sizes}
    ratios: dict[int, list[float]] = {n: [] for n in sizes}
    print(f"load before: {os.getloadavg()[0]:.2f}", flush=True)
    for r in range(a.rounds):
        order = sizes[r % len(sizes):] + sizes[:r % len(sizes)]
        got = {}
        for n in order:
            got[n] = measure(n, a.seconds)
            rows[n].append(got[n])
            g = got[n]
            print(f"round {r + 1} drones {n:2d}: CPU {g['cpu_pct']:5.1f} % of one core, FOLLOW "
                  f"{100 * g['follow_fraction']:.0f} %, neighbours seen {g['neighbours_seen']}, "
                  f"frame {g['frame_bytes']:.0f} B, own telemetry {g['own_telemetry_bytes']:.0f} B at "
                  f"{g['telemetry_hz']:.0f} Hz", flush=True)
        for n in sizes:
            ratios[n].append(got[n]["cpu_pct"] / got[1]["cpu_pct"])
    print("\n| drones on the site | daemon CPU, median [% of one core] | vs one drone, median of rounds "
          "(range) | frame [B] | neighbours' telemetry in [kB/s] |")
    print("|---|---|---|---|---|")
    for n in sizes:
        cpu = np.median([g["cpu_pct"] for g in rows[n]])
        rr = ratios[n]
        tel_in = (n - 1) * TELEMETRY_HZ * np.median([g["neighbour_telemetry_bytes"] for g in rows[n]]) / 1e3
        print(f"| {n} | {cpu:.1f} | {np.median(rr):.3f} ({min(rr):.3f}–{max(rr):.3f}) | "
              f"{np.median([g['frame_bytes'] for g in rows[n]]):.0f} | {tel_in:.1f} |")
    one = rows[sizes[-1]][-1]
    if len(sizes) > 1 and sizes[-1] > 1:
        per_frame = (one["frame_bytes"] - rows[1][-1]["frame_bytes"]) / (sizes[-1] - 1)
        own = one["own_telemetry_bytes"]
        print(f"\nper drone: {per_frame:.0f} B of each frame ({per_frame * L.RATE_HZ / 1e3:.1f} kB/s of "
              f"mocap at {L.RATE_HZ:.0f} Hz: its body and its person's), telemetry {own:.0f} B at "
              f"{TELEMETRY_HZ:.0f} Hz ({own * TELEMETRY_HZ / 1e3:.1f} kB/s, heard by every other daemon)")


if __name__ == "__main__":
    main()
