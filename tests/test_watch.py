"""``asfm watch``: renders what was received, with its age, and says so when the feed stops."""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time

import pytest
import zenoh
from rich.console import Console

from asfm.cli.watch_cmd import WatchModel
from asfm.drivers.mcap_io import McapRecorder, read_messages
from asfm.drivers.zenoh_io import make_config
from asfm.schemas import Forces, Setpoint, Telemetry, Transition, VehicleState, encode

FORCES = Forces(goal=(1.0, 0.5, 0.0), goal_pred=(0.8, 0.9, 0.0), people=(-0.6, 0.2, 0.0),
                obstacles=(0.0, -0.3, 0.0),
                height=(0.0, 0.0, 0.4), total=(0.9, 0.8, 0.4), filtered=(0.7, 0.7, 0.3))


def free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def telemetry(seq: int, stamp_s: float) -> Telemetry:
    return Telemetry(seq=seq, stamp_s=stamp_s, state="FOLLOW", reason="take-off complete", forces=FORCES,
                     setpoint_raw=(3.1, 0.0, 0.2), setpoint=Setpoint(velocity=(2.4, 0.3, 0.2), yaw_rad=0.0),
                     drone_position=(1.0, 2.0, 1.8), distance_companion_m=0.37, distance_human_m=1.25,
                     nearest_person_m=0.93, tick_rate_hz=50.0, setpoint_rate_hz=49.0,
                     latency_ms=1.0 + (seq % 10) * 0.1, mocap_age_ms=3.0, guards=["approach"],
                     counters={"overruns": 2, "send_errors": 0, "ticks": seq})


def _recorded(tmp_path, n=100):
    """Telemetry, a transition and vehicle states written to MCAP and read back (log times 20 ms apart)."""
    path = tmp_path / "w.mcap"
    t0 = 1_700_000_000 * 10**9
    with McapRecorder(path) as rec:
        rec.write("asfm/lab/drone1/events", Transition(from_state="TAKEOFF", to_state="FOLLOW",
                                                       reason="take-off complete"), log_time_ns=t0)
        for i in range(n):
            ts = t0 + i * 20_000_000
            rec.write("asfm/lab/drone1/telemetry", telemetry(i, i * 0.02), log_time_ns=ts)
            if i % 10 == 0:
                vs = VehicleState(connected=True, autopilot="px4", mode="OFFBOARD", armed=True,
                                  landed_state="in_air", guided=True, battery_pct=81.0)
                rec.write("asfm/lab/drone1/vehicle", vs, log_time_ns=ts)
    return list(read_messages(path))


def _text(model: WatchModel, now_s: float) -> str:
    console = Console(record=True, width=140, color_system=None)
    console.print(model.renderable(now_s))
    return console.export_text()


def test_snapshot_from_recorded_telemetry_and_the_stale_marker(tmp_path):
    msgs = _recorded(tmp_path)
    model = WatchModel(stale_s=1.0, max_speed_h_mps=2.5, max_speed_v_mps=1.0, expected=["drone1"])
    base = 1000.0
    t0 = msgs[0].log_time_ns
    for r in msgs:  # as received: msgpack on the wire, receipt time from the recording
        model.ingest(r.topic, encode(r.typed()), base + (r.log_time_ns - t0) * 1e-9)
    last = base + (msgs[-1].log_time_ns - t0) * 1e-9
    live = _text(model, last + 0.05)
    for s in ("live, last message 50 ms ago (seq 99)", "FOLLOW (from TAKEOFF): take-off complete",
              "connected px4 mode OFFBOARD (guided), armed, in_air", "battery 81%", "companion 0.37 m",
              "nearest person 0.93 m", "people", "|f|  0.63 m/s²", "goal (predicted)", "height",
              "raw h 3.10 v +0.20 m/s", "shaped h 2.42 v +0.20 m/s", "limits h 2.5, v 1", "approach",
              "tick 50 Hz  setpoints 49 Hz", "p50 1.50 ms  p99 1.90 ms (last 100)", "total |f| 1.27 m/s²",
              "overruns 2"):
        assert s in live, f"{s!r} not in\n{live}"
    assert "NO TELEMETRY" not in live and "OVER LIMIT" not in live
    assert model.live(last + 0.05)
    stale = _text(model, last + 7.3)
    assert "NO TELEMETRY for 7 s" in stale and "FOLLOW" in stale
    assert not model.live(last + 7.3)
    lines = model.plain_lines(last + 7.3)
    assert lines[0].startswith("drone1: NO TELEMETRY for 7 s (last: FOLLOW)")
    assert model.plain_lines(last + 0.2)[0].startswith("drone1: age 200ms")


def test_every_counter_is_shown_the_faults_not_at_zero_first():
    """A secure demo had 100 sequence jumps and 311 glitches that no view showed: every counter
    received is shown (from the one list, schemas/counters.py), unknown names as faults."""
    from msgspec.structs import replace

    from asfm.schemas.counters import COUNTERS

    counters = {c.name: 0 for c in COUNTERS} | {"dropped_seq_jump": 100, "glitches": 311, "resyncs": 2,
                                                 "ticks": 5000, "from_a_newer_daemon": 7}
    model = WatchModel(stale_s=1.0, expected=["drone1"])
    model.ingest("asfm/lab/drone1/telemetry", encode(replace(telemetry(1, 0.0), counters=counters)), 10.0)
    rows = {label: (value, style) for label, value, style in model.rows("drone1", 10.1)}
    assert rows["faults"] == ("dropped_seq_jump 100  resyncs 2  glitches 311  from_a_newer_daemon 7",
                              "bold yellow")
    assert "dropped_stamp" in rows["faults at 0"][0] and "glitches" not in rows["faults at 0"][0]
    assert rows["counts"][0].startswith("ticks 5000  setpoints 0")
    text = _text(model, 10.1) + "\n".join(model.plain_lines(10.1))
    for c in COUNTERS:
        assert c.name in text, c.name
    assert "faults dropped_seq_jump 100  resyncs 2  glitches 311" in model.plain_lines(10.1)[0]
    # none at all: said so, not a blank
    zero = replace(telemetry(2, 0.02), counters={c.name: 0 for c in COUNTERS})
    model.ingest("asfm/lab/drone1/telemetry", encode(zero), 10.2)
    assert dict((k, v) for k, v, _ in model.rows("drone1", 10.3))["faults"] == "none"


def test_nothing_received_and_bad_messages():
    model = WatchModel(stale_s=1.0, expected=["drone1"])
    model.ingest("asfm/lab/drone1/telemetry", b"\x93garbage", 5.0)
    model.ingest("asfm/lab/drone1/telemetry", encode(VehicleState()), 5.0)  # wrong type on the key
    out = model.plain_lines(model.started_s + 4.0)
    assert out[0] == "drone1: NO TELEMETRY for 4 s (none received yet)"
    assert out[1].startswith("bad messages: 2 (last: asfm/lab/drone1/telemetry: invalid Telemetry")
    # every daemon of a site: drones appear as they are heard
    every = WatchModel(stale_s=1.0)
    first = every.plain_lines(every.started_s + 2)[0]
    assert first.startswith("NO TELEMETRY for 2 s on asfm/lab/*/telemetry")
    every.ingest("asfm/lab/d7/telemetry", encode(telemetry(1, 0.0)), 10.0)
    every.ingest("asfm/lab/d3/telemetry", encode(telemetry(1, 0.0)), 10.5)
    lines = every.plain_lines(11.0)
    assert lines[0].startswith("d3: age 500ms") and lines[1].startswith("d7: NO TELEMETRY for 1 s")


class Feed:
    """The listening peer: publishes telemetry at 50 Hz for ``for_s`` seconds, then nothing."""

    def __init__(self, endpoint: str, for_s: float) -> None:
        self.endpoint, self.for_s = endpoint, for_s
        self.up = threading.Event()
        self.done = threading.Event()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)

    def run(self) -> None:
        with zenoh.open(make_config("listen", endpoint=self.endpoint)) as s:
            pub = s.declare_publisher("asfm/lab/drone1/telemetry")
            self.up.set()
            self.stop.wait(1.0)  # let the watcher connect
            t_end, seq = time.monotonic() + self.for_s, 0
            while time.monotonic() < t_end and not self.stop.is_set():
                pub.put(encode(telemetry(seq, time.monotonic())))
                seq += 1
                time.sleep(0.02)
            self.done.set()
            self.stop.wait(30)


@pytest.mark.integration
@pytest.mark.slow
def test_watch_command_once_then_stale(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    feed = Feed(endpoint, for_s=2.5)
    feed.thread.start()
    assert feed.up.wait(10)
    try:
        cmd = [sys.executable, "-m", "asfm.cli", "watch", "--zenoh-endpoint", endpoint]
        once = subprocess.run([*cmd, "--once", "--wait-s", "8"], capture_output=True, text=True, timeout=60)
        assert once.returncode == 0, once.stderr
        assert once.stdout.startswith("drone1: age ") and "state FOLLOW" in once.stdout
        assert "distances companion 0.37 m" in once.stdout
        # not a terminal: plain lines; the feed stops → the lines say so, with the growing age
        assert feed.done.wait(20)
        run = subprocess.run([*cmd, "--duration", "3.2", "--interval-s", "1", "--stale-s", "1"],
                             capture_output=True, text=True, timeout=60)
        assert run.returncode == 0, run.stderr
        lines = [ln for ln in run.stdout.splitlines() if ln.startswith("drone1:")]
        assert len(lines) >= 2 and all("NO TELEMETRY" in ln for ln in lines), run.stdout
        late = subprocess.run([*cmd, "--once", "--wait-s", "1"], capture_output=True, text=True, timeout=60)
        assert late.returncode == 1 and "NO TELEMETRY" in late.stdout and "no live telemetry" in late.stderr
    finally:
        feed.stop.set()
        feed.thread.join(10)
