"""Cost of seeing a flight: the daemon's sinks, the Foxglove scene, MCAP writing.

    /tmp/heavy python bench/bench_viz.py [--n 2000] [--pedestrians 30]

Reports, per operation, the median and p99 over ``--n`` repetitions [µs]:
- ``sinks.telemetry()``: what the daemon's event loop pays per tick with [foxglove] and
  [record] on (a queue append; the rest runs on the sink thread);
- the plot channels of one telemetry message (6 JSON channel logs), one scene update
  (build + protobuf log) with ``--pedestrians`` people and 3 obstacles, no client connected
  and with one WebSocket client subscribed to everything;
- one telemetry message into MCAP (JSON encode + chunk append) and the bytes per message in the
  file (zstd chunks of a real-looking telemetry stream).

With ``--daemon-seconds S`` it also runs bench/latency.py's end-to-end measurement (mocap frame
published → setpoint datagram, 240 Hz, 30 pedestrians, simulated PX4 in FOLLOW) twice: the
daemon as deployed by default, then with ``[foxglove]`` (one WebSocket client subscribed to
every channel) and ``[record]`` on.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import tempfile
import threading
import time
from pathlib import Path

from asfm.daemon.config import load_config
from asfm.daemon.sinks import TelemetrySinks
from asfm.drivers.foxglove_view import FoxgloveView
from asfm.drivers.mcap_io import McapRecorder
from asfm.schemas import Body, Cylinder, Forces, MocapFrame, Prediction, Setpoint, Telemetry


def frame(n_ped: int, k: int) -> MocapFrame:
    bodies = [Body(name="human", kind="human", position=(0.01 * k, 0.0, 1.0)),
              Body(name="drone1", kind="drone", position=(0.01 * k, 1.2, 1.8))]
    bodies += [Body(name=f"ped{i}", kind="pedestrian", position=(i * 0.7, -3.0 + 0.01 * k, 1.0))
               for i in range(n_ped)]
    bodies += [Body(name=f"obs{i}", kind="obstacle", position=(i * 4.0, 5.0, 0.0),
                    shape=Cylinder(radius_m=0.5)) for i in range(3)]
    return MocapFrame(seq=k, stamp_s=time.monotonic(), bodies=bodies)


def telemetry(k: int) -> Telemetry:
    f = Forces(goal=(1.0, 0.5 + 1e-4 * k, 0.0), goal_pred=(0.8, 0.9, 0.0), people=(-0.6, 0.2, 0.0),
               obstacles=(0.0, -0.3, 0.0), height=(0.0, 0.0, 0.4), total=(0.9, 0.8, 0.4),
               filtered=(0.7, 0.7, 0.3))
    return Telemetry(seq=k, stamp_s=time.monotonic(), state="FOLLOW", reason="take-off complete", forces=f,
                     prediction=Prediction(dt_s=0.4,
                                           points=[(0.1 * i, 0.05 * i + 1e-4 * k) for i in range(12)]),
                     setpoint_raw=(1.9, 1.0, 0.1), setpoint=Setpoint(velocity=(1.2, 0.8, 0.1), yaw_rad=0.3),
                     drone_position=(1.5 + 1e-3 * k, 3.1, 1.8), drone_velocity=(1.0, 0.5, 0.0),
                     human_position=(1.0, 2.0, 1.0), companion_point=(1.0, 3.2, 1.8),
                     companion_point_pred=(1.3, 3.6, 1.8), distance_human_m=1.2, distance_companion_m=0.52,
                     nearest_person_m=1.15, tick_rate_hz=50.0, setpoint_rate_hz=49.0, latency_ms=1.3,
                     mocap_age_ms=4.0, guards=["approach"],
                     counters={c: k for c in ("ticks", "overruns", "setpoints", "telemetry", "frames",
                                              "accepted")})


def stats(xs_s: list[float]) -> str:
    xs = sorted(x * 1e6 for x in xs_s)
    return f"median {statistics.median(xs):8.1f} µs   p99 {xs[int(0.99 * (len(xs) - 1))]:8.1f} µs"


def timed(fn, n: int) -> list[float]:
    out = []
    for k in range(n):
        t0 = time.perf_counter()
        fn(k)
        out.append(time.perf_counter() - t0)
    return out


class Subscriber:
    """One WebSocket client subscribed to every channel (what Foxglove with the layout does)."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.messages = 0
        self.stop = threading.Event()
        self.ready = threading.Event()
        self.thread = threading.Thread(target=self.run_blocking, daemon=True)

    def run_blocking(self) -> None:
        asyncio.run(self.run())

    async def run(self) -> None:
        import websockets

        async with websockets.connect(f"ws://127.0.0.1:{self.port}", subprotocols=["foxglove.sdk.v1"],
                                      max_size=None) as ws:
            sid = 0
            while not self.stop.is_set():
                try:
                    m = await asyncio.wait_for(ws.recv(), 0.2)
                except TimeoutError:
                    continue
                except websockets.ConnectionClosed:  # the daemon stopped
                    return
                if isinstance(m, str):
                    msg = json.loads(m)
                    if msg["op"] == "advertise":
                        subs = []
                        for c in msg["channels"]:
                            sid += 1
                            subs.append({"id": sid, "channelId": c["id"]})
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                        self.ready.set()
                else:
                    self.messages += 1


def daemon_latency(seconds: float, rounds: int) -> None:
    import socket
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from latency import measure_daemon

    with socket.socket() as so:
        so.bind(("127.0.0.1", 0))
        port = so.getsockname()[1]
    print(f"{'daemon end to end':44}{'n':>7}{'p50 ms':>9}{'p99 ms':>9}{'max ms':>9}{'CPU %':>7}")
    with tempfile.TemporaryDirectory() as d:
        cfg = Path(d) / "asfm.toml"
        cfg.write_text(f'[foxglove]\nenabled = true\nport = {port}\n[record]\ndir = "{d}"\n')
        wrapper = [sys.executable, "-c", "import sys; from asfm.cli.main import main; "
                   f"sys.exit(main(sys.argv[1:] + ['--config', {str(cfg)!r}]))"]
        runs = [("sinks off (default)", None), ("foxglove + 1 client + record", wrapper)] * rounds
        for label, cmd in runs:
            sub = None
            if cmd is not None:
                sub = Subscriber(port)
                threading.Thread(target=_connect_when_up, args=(sub,), daemon=True).start()
            r = measure_daemon(seconds, -1, daemon_cmd=cmd)
            if sub is not None:
                sub.stop.set()
                label += f" ({sub.messages} ws msgs)"
            print(f"{label:44}{r['n']:7d}{r['p50_ms']:9.3f}{r['p99_ms']:9.3f}{r['max_ms']:9.3f}"
                  f"{r['daemon_cpu_pct']:7.0f}")


def _connect_when_up(sub: Subscriber) -> None:
    import socket

    for _ in range(200):  # the daemon starts its server a second or two after launch
        try:
            socket.create_connection(("127.0.0.1", sub.port), 0.2).close()
            break
        except OSError:
            time.sleep(0.1)
    sub.run_blocking()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--pedestrians", type=int, default=30)
    ap.add_argument("--daemon-seconds", type=float, default=0.0)
    ap.add_argument("--rounds", type=int, default=2, help="--daemon-seconds: alternate off/on this often")
    a = ap.parse_args()
    if a.daemon_seconds > 0:
        daemon_latency(a.daemon_seconds, a.rounds)
        return
    n = a.n
    tels = [telemetry(k) for k in range(n)]
    frames = [frame(a.pedestrians, k) for k in range(n)]
    print(f"{n} repetitions, {a.pedestrians} pedestrians + human + drone + 3 obstacles")

    with tempfile.TemporaryDirectory() as d:
        cfg = load_config(overrides={"foxglove": {"enabled": True, "port": 0}, "record": {"dir": d}})
        sinks = TelemetrySinks(cfg)
        sinks.start()
        put = timed(lambda k: sinks.telemetry(tels[k]), n)
        sinks.close()
        print(f"daemon loop, sinks.telemetry() per tick:        {stats(put)}   (dropped {sinks.dropped})")

    for label, client in (("no client", False), ("1 client subscribed", True)):
        view = FoxgloveView(scene_rate_hz=1e9, drones=("drone1",))
        view.serve("127.0.0.1", 0)
        sub = None
        if client:
            sub = Subscriber(view.port)
            sub.thread.start()
            sub.ready.wait(10)
            time.sleep(0.3)
        plots, scenes = [], []
        for k in range(n):
            view.on_frame(frames[k])
            view.scene_period_s = 1e9  # plot channels only
            t0 = time.perf_counter()
            view.on_telemetry("drone1", tels[k])
            plots.append(time.perf_counter() - t0)
            view.scene_period_s = 0.0  # plot channels + one scene update
            view._last_scene = -1e18
            t0 = time.perf_counter()
            view.on_telemetry("drone1", tels[k])
            scenes.append(time.perf_counter() - t0 - plots[-1])
        if sub is not None:
            time.sleep(0.5)
            sub.stop.set()
            sub.thread.join(5)
        view.close()
        got = f", client received {sub.messages} messages" if sub else ""
        print(f"plot channels (6 JSON logs), {label}:  {stats(plots)}")
        print(f"one scene update (build + log), {label}: {stats(scenes)}{got}")

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "b.mcap"
        rec = McapRecorder(path, flush_s=1.0)
        w = timed(lambda k: rec.write("asfm/lab/drone1/telemetry", tels[k]), n)
        rec.close()
        print(f"MCAP write of one telemetry message:            {stats(w)}   "
              f"{path.stat().st_size / n:.0f} bytes/message in the file (zstd)")


if __name__ == "__main__":
    main()
