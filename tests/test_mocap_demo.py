"""Integration: ``asfm demo --mocap natnet`` flies the whole loop through the NatNet bridge.

simulated world → NatNet UDP (unicast, Y-up) → ``asfm mocap natnet`` → Zenoh → daemon →
MAVLink. The report must meet the default demo's floors (tests/test_demo.py), and a Zenoh
client here checks that every mocap frame on the bus came from the bridge.
"""

import json
import socket
import subprocess
import sys
import threading
import time

import pytest
from daemon_rig import free_port
from test_demo import FLOOR_M, report_bound_m  # the default demo's floors

from asfm.schemas import Keys, MocapFrame, SchemaError, decode

pytestmark = pytest.mark.integration

class MocapTap:
    """A Zenoh client on the daemon's endpoint (routed by it: sees the bridge's frames)."""

    def __init__(self, endpoint: str) -> None:
        self.endpoint = endpoint
        self.sources: dict[str, int] = {}
        self.axes_ok = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)

    def on(self, sample) -> None:
        try:
            f = decode(MocapFrame, sample.payload.to_bytes())
        except SchemaError:
            self.sources["<undecodable>"] = self.sources.get("<undecodable>", 0) + 1
            return
        self.sources[f.source] = self.sources.get(f.source, 0) + 1
        by = {b.name: b for b in f.bodies}
        # ENU after the bridge: the human's marker is at head height, z up (not Motive's y)
        if "human" in by and 1.5 < by["human"].position[2] < 1.9 and by["human"].kind == "human":
            self.axes_ok += 1

    def run(self) -> None:
        import zenoh

        session = None
        while session is None and not self.stop.is_set():
            try:
                conf = zenoh.Config()
                conf.insert_json5("mode", '"client"')
                conf.insert_json5("scouting/multicast/enabled", "false")
                conf.insert_json5("connect/endpoints", f'["{self.endpoint}"]')
                session = zenoh.open(conf)
            except Exception:
                time.sleep(0.2)
        if session is None:
            return
        with session:
            sub = session.declare_subscriber(Keys().mocap, self.on)
            self.stop.wait()
            sub.undeclare()


@pytest.mark.slow
def test_demo_through_natnet(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    report_path = tmp_path / "report.json"
    cmd = [sys.executable, "-m", "asfm.cli", "demo", "--mocap", "natnet", "--duration", "30",
           "--report", str(report_path), "--zenoh-endpoint", endpoint,
           "--mavlink-port", str(free_port(socket.SOCK_DGRAM)), "--quiet", "--log-dir", str(tmp_path)]
    tap = MocapTap(endpoint)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    tap.thread.start()
    try:
        out, err = proc.communicate(timeout=150)
    finally:
        tap.stop.set()
        if proc.poll() is None:
            proc.kill()
        tap.thread.join(5)
    logs = "".join(f"--- {p.name}\n" + p.read_text()[-2500:] for p in tmp_path.glob("*.log"))
    assert proc.returncode == 0, f"demo failed\nstdout:{out[-2000:]}\nstderr:{err[-3000:]}\nlogs:{logs}"

    assert set(tap.sources) == {"natnet"}, tap.sources  # nothing but the bridge published mocap
    assert tap.sources["natnet"] > 1000 and tap.axes_ok > 1000
    bridge_log = (tmp_path / "natnet-bridge.log").read_text()
    assert "connected to asfm simulated Motive" in bridge_log and "malformed 0" in bridge_log

    report = json.loads(report_path.read_text())
    assert report["took_off"] and report["landed"]
    assert report["median_companion_error_m"] <= report_bound_m(report)
    assert report["min_separation_m"] >= FLOOR_M
    assert report["setpoint_rate_hz_min"] >= 20
    assert report["dropped_frames"] == 0, report.get("faults")
    assert [s["to"] for s in report["state_transitions"]][:2] == ["TAKEOFF", "FOLLOW"]
    assert report["state_transitions"][-1]["to"] == "LANDED"
    for key in ("duration_s", "latency_ms_p50", "latency_ms_p99"):
        assert report[key] is not None and report[key] > 0
