"""Integration: ``asfm demo`` as a subprocess, with an independent Zenoh subscriber here.

Every message crosses real Zenoh (loopback TCP) and real MAVLink (loopback UDP). The test
scores the flight from the telemetry it receives itself, not from the demo's own report.
"""

import json
import socket
import statistics
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from asfm.drivers.zenoh_io import make_config
from asfm.schemas import Keys, SchemaError, Telemetry, decode

pytestmark = pytest.mark.integration

FLOOR_M = 0.5


def free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Listener:
    def __init__(self, endpoint: str) -> None:
        self.endpoint = endpoint
        self.rows: list[tuple[float, Telemetry]] = []
        self.bad = 0
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)

    def on(self, sample) -> None:
        try:
            t = decode(Telemetry, sample.payload.to_bytes())
        except SchemaError:
            self.bad += 1
            return
        with self.lock:
            self.rows.append((time.monotonic(), t))

    def run(self) -> None:
        session = None
        while session is None and not self.stop.is_set():
            try:
                session = zenoh.open(make_config("connect", endpoint=self.endpoint, connect_timeout_ms=500))
            except Exception:
                time.sleep(0.2)
        if session is None:
            return
        with session:
            sub = session.declare_subscriber(Keys().telemetry, self.on)
            self.stop.wait()
            sub.undeclare()


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_demo_takes_off_accompanies_and_lands(autopilot, tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    report_path = tmp_path / "report.json"
    cmd = [sys.executable, "-m", "asfm.cli", "demo", "--duration", "30", "--autopilot", autopilot,
           "--report", str(report_path), "--zenoh-endpoint", endpoint,
           "--mavlink-port", str(free_port(socket.SOCK_DGRAM)), "--quiet", "--log-dir", str(tmp_path)]
    listener = Listener(endpoint)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    listener.thread.start()
    try:
        out, err = proc.communicate(timeout=150)
    finally:
        listener.stop.set()
        if proc.poll() is None:
            proc.kill()
        listener.thread.join(5)
    logs = "".join(p.read_text()[-3000:] for p in tmp_path.glob("*.log"))
    assert proc.returncode == 0, f"demo failed\nstdout:{out[-2000:]}\nstderr:{err[-3000:]}\nlogs:{logs}"

    rows = listener.rows
    assert len(rows) > 500, "the independent subscriber saw too little telemetry"
    states = [t.state for _, t in rows]
    assert "FOLLOW" in states and states[-1] in ("LANDED", "LANDING")
    assert "LANDED" in states

    # Companion error after 5 s of following; separation while the daemon commands the drone.
    follow = [(now, t) for now, t in rows if t.state == "FOLLOW"]
    t0 = follow[0][0]
    errs = [t.distance_companion_m for now, t in follow
            if now - t0 >= 5.0 and t.distance_companion_m is not None]
    assert len(errs) > 200
    assert statistics.median(errs) <= 0.5, f"median companion error {statistics.median(errs):.2f} m"
    seps = [t.nearest_person_m for _, t in rows if t.state in ("FOLLOW", "HOLD") and t.nearest_person_m]
    assert min(seps) >= FLOOR_M, f"minimum separation {min(seps):.2f} m"

    # Setpoint stream: count the setpoints this subscriber saw per second while following.
    sent = [now for now, t in follow if t.setpoint is not None]
    span = sent[-1] - sent[0]
    windows = [sum(1 for s in sent if a <= s < a + 1.0) for a in [sent[0] + k for k in range(int(span) - 1)]]
    assert min(windows) >= 20, f"setpoint stream fell to {min(windows)} per second"

    report = json.loads(report_path.read_text())
    assert report["took_off"] and report["landed"]
    assert report["median_companion_error_m"] <= 0.5
    assert report["min_separation_m"] >= FLOOR_M
    assert report["setpoint_rate_hz_min"] >= 20
    assert report["dropped_frames"] == 0
    assert [s["to"] for s in report["state_transitions"]][:2] == ["TAKEOFF", "FOLLOW"]
    assert report["state_transitions"][-1]["to"] == "LANDED"
    for key in ("duration_s", "latency_ms_p50", "latency_ms_p99"):
        assert report[key] is not None and report[key] > 0
