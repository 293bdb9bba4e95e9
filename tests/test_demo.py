"""Integration: ``asfm demo`` as a subprocess, with an independent Zenoh subscriber here.

Every message crosses real Zenoh (loopback TCP) and real MAVLink (loopback UDP). The test
scores the flight from the telemetry it receives itself, not from the demo's own report.
No assertion depends on how fast the machine is: the setpoint stream is judged by what the
daemon counted as sent against what its tick grid had due, and by what this subscriber saw
against what the daemon counted as published.
"""

import json
import os
import socket
import statistics
import subprocess
import sys
import threading
import time

import pytest
import zenoh
from daemon_rig import free_port

from asfm.cli.demo_cmd import VERDICT_RE
from asfm.daemon.model.params import GuardParams
from asfm.drivers.zenoh_io import make_config
from asfm.schemas import Keys, SchemaError, Telemetry, decode
from asfm.schemas.counters import COUNTERS

pytestmark = pytest.mark.integration

FLOOR_M = GuardParams().separation_floor_m
# "It accompanies the person", not a performance figure (those are in bench/RESULTS.md): the
# simulated vehicle is calibrated to be as hard to fly as a real ArduCopter (SITL: median 0.54 m
# with the daemon's defaults; the simulated one 0.45-0.50 m on the 60 s promenade). A short
# flight on a busy machine scores worse (the NatNet demo in CI at load 3: 0.90 m); 1.0 m is
# still "beside its person" (the companion point is 1.2 m from them).
FOLLOW_ERROR_BOUND_M = 1.0
# A daemon starved of CPU (the suite's other worker, or another asfm, on a 2-core machine) flies
# late, and then the bound above measures the machine: the two-drone plaza demo scored 0.44-0.50 m
# with its daemons overrunning <= 0.5 % of their ticks, and 0.56-1.27 m (drone2; CI: 1.11 m) with
# three such demos at once, 16-22 % of the ticks overrun and setpoints down to 25 Hz. Past
# STARVED_OVERRUN_SHARE the run is judged on STARVED_FOLLOW_ERROR_BOUND_M: still with its person
# (the companion point is 1.2 m from them; a drone left hovering is metres behind within seconds).
STARVED_OVERRUN_SHARE = 0.05
STARVED_FOLLOW_ERROR_BOUND_M = 1.5


def follow_error_bound_m(ticks: int, overruns: int) -> float:
    """The median companion-error bound for a run whose daemon ran ``ticks`` ticks and missed
    ``overruns`` tick slots (its own counters)."""
    starved = overruns > STARVED_OVERRUN_SHARE * max(ticks + overruns, 1)
    return STARVED_FOLLOW_ERROR_BOUND_M if starved else FOLLOW_ERROR_BOUND_M


def report_bound_m(report: dict) -> float:
    """:func:`follow_error_bound_m` from a demo report's (or one drone's part of it) counters."""
    return follow_error_bound_m(int(report["counters"]["ticks"]), int(report["overruns"]))


class Listener:
    """An independent telemetry subscriber, connected to ``endpoint`` (retrying until it is up)."""

    def __init__(self, endpoint: str | None = None) -> None:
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


def check_flight(rows: list[tuple[float, Telemetry]], rate_hz: float = 50.0) -> None:
    """What the independent subscriber saw of one demo flight: it took off, followed with a
    small companion error and kept the separation floor, landed; the setpoint stream had no
    hole (every FOLLOW tick sent a setpoint, and the tick grid either ran or counted each
    slot); and this subscriber lost no telemetry."""
    assert rows, "the independent subscriber saw no telemetry"
    states = [t.state for _, t in rows]
    assert "FOLLOW" in states and "LANDED" in states, f"states seen: {sorted(set(states))}"

    # Nothing lost on loopback: the daemon numbers what it publishes (counter "telemetry").
    published = rows[-1][1].counters["telemetry"] - rows[0][1].counters["telemetry"] + 1
    assert len(rows) >= 0.98 * published, f"saw {len(rows)} of {published} telemetry messages"

    # Companion error after 5 s of following; separation while the daemon commands the drone.
    follow = [(now, t) for now, t in rows if t.state == "FOLLOW"]
    t0 = follow[0][0]
    errs = [t.distance_companion_m for now, t in follow
            if now - t0 >= 5.0 and t.distance_companion_m is not None]
    assert len(errs) >= 50, f"only {len(errs)} scored companion errors"
    med = statistics.median(errs)
    end = follow[-1][1].counters
    bound = follow_error_bound_m(end["ticks"], end.get("overruns", 0))
    assert med <= bound, f"median companion error {med:.2f} m ({end.get('overruns', 0)} overruns)"
    seps = [t.nearest_person_m for _, t in rows if t.state in ("FOLLOW", "HOLD") and t.nearest_person_m]
    assert min(seps) >= FLOOR_M, f"minimum separation {min(seps):.2f} m"

    # Setpoint stream: every tick in FOLLOW sent one (no tick without a setpoint, no send error) ...
    without = [t.seq for _, t in follow if t.setpoint is None]
    assert len(without) <= 1, f"{len(without)} FOLLOW ticks without a setpoint"
    first, last = follow[0][1].counters, follow[-1][1].counters
    assert last.get("send_errors", 0) == first.get("send_errors", 0)
    sent = last["setpoints"] - first["setpoints"]
    ticks = last["ticks"] - first["ticks"]
    assert sent == ticks, f"{sent} setpoints for {ticks} FOLLOW ticks"
    # ... and the tick grid ran or counted every slot that fell due between those two messages
    # (a late tick skips and counts the slots it missed: the stream thins, it never bursts).
    span_s = follow[-1][1].stamp_s - follow[0][1].stamp_s
    due = span_s * rate_hz
    done = ticks + last["overruns"] - first["overruns"]
    assert 0.9 * due - 2 <= done <= 1.05 * due + 2, f"{done} tick slots for {due:.0f} due"


def run_demo(argv: list[str], timeout_s: float = 240.0, env=None):
    proc = subprocess.run([sys.executable, "-m", "asfm.cli", "demo", *argv], capture_output=True, text=True,
                          timeout=timeout_s, env=env)
    return proc


@pytest.mark.slow
@pytest.mark.parametrize("autopilot", ["ardupilot"])  # PX4 flies in test_readme (the README's demo line)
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
        out, err = proc.communicate(timeout=240)
    finally:
        listener.stop.set()
        if proc.poll() is None:
            proc.kill()
        listener.thread.join(5)
    logs = "".join(p.read_text()[-3000:] for p in tmp_path.glob("*.log"))
    assert proc.returncode == 0, f"demo failed\nstdout:{out[-2000:]}\nstderr:{err[-3000:]}\nlogs:{logs}"

    # --quiet: the verdict line alone, read at a glance
    lines = out.strip().splitlines()
    assert len(lines) == 1, out
    m = VERDICT_RE.match(lines[0])
    assert m, lines[0]
    assert m["verdict"] == "PASS" and m["took"] == "took off" and m["landed"] == "landed"
    assert 10 <= int(m["followed_s"]) <= 30
    report = json.loads(report_path.read_text())
    bound = report_bound_m(report)
    assert float(m["error_m"]) <= bound and float(m["closest_m"]) >= FLOOR_M, (lines[0], report["overruns"])

    check_flight(listener.rows)

    assert report["took_off"] and report["landed"]
    assert report["median_companion_error_m"] <= bound
    assert report["min_separation_m"] >= FLOOR_M
    errors = [report[f"{k}_companion_error_m"] for k in ("median", "p90", "max")]
    assert errors == sorted(errors)  # after settling, in FOLLOW: median ≤ p90 ≤ max
    assert abs(report["median_companion_error_m"] - float(m["error_m"])) < 0.006
    assert report["dropped_frames"] == 0
    # the verdict's reasons and every counter the daemon keeps, by name (schemas/counters.py)
    assert report["verdict"] == "PASS" and report["verdict_reasons"] == []
    assert report["floor_breaches"] == [] and report["contacts"] == 0
    # the demo sees the world's mocap (it names a breach's person from it): as a peer it got none;
    # how many arrive depends on how busy the machine is, so only that they arrive is asserted
    assert report["mocap_frames"] > 0
    assert report["separation_floor_m"] == FLOOR_M and report["follow_window_s"] == 22.0
    assert {c.name for c in COUNTERS} <= set(report["counters"]), sorted(report["counters"])
    assert report["land_requested_s"] <= report["state_transitions"][-2]["t_s"]  # the LANDING it asked for
    assert [s["to"] for s in report["state_transitions"]][:2] == ["TAKEOFF", "FOLLOW"]
    assert report["state_transitions"][-1]["to"] == "LANDED"
    assert report["log_dir"] == str(tmp_path)
    for key in ("duration_s", "latency_ms_p50", "latency_ms_p99"):
        assert report[key] is not None and report[key] > 0


def test_demo_rejects_a_bad_duration_before_starting_anything():
    for bad in ("-5", "0", "nan", "abc"):
        p = run_demo(["--duration", bad], timeout_s=60)
        assert p.returncode == 2, p.stderr
        assert "--duration" in p.stderr and "Traceback" not in p.stderr
        assert p.stdout == ""


def test_demo_never_talks_to_a_daemon_it_did_not_start(tmp_path):
    """A foreign daemon holds the endpoint the demo is told to use (spelt so the demo cannot
    see it is taken): the demo's own daemon dies on "address in use", the foreign one answers
    the status query without the demo's nonce, and the demo stops at once, saying why and
    where the logs are, having sent the foreign daemon nothing."""
    port = free_port()
    mav = free_port(socket.SOCK_DGRAM)
    flog = tmp_path / "foreign.log"
    env = {k: v for k, v in os.environ.items() if k != "ASFM_INSTANCE"}
    with open(flog, "w") as f:
        foreign = subprocess.Popen([sys.executable, "-m", "asfm.cli", "run", "--zenoh-endpoint",
                                    f"tcp/127.0.0.1:{port}", "--mavlink-url", f"udpin:127.0.0.1:{mav}"],
                                   stdout=f, stderr=subprocess.STDOUT, env=env)
    try:
        deadline = time.monotonic() + 60
        while "daemon up" not in flog.read_text():
            assert foreign.poll() is None and time.monotonic() < deadline, flog.read_text()
            time.sleep(0.2)
        logs = tmp_path / "demo-logs"
        t0 = time.monotonic()
        p = run_demo(["--zenoh-endpoint", f"tcp/localhost:{port}", "--duration", "15",
                      "--log-dir", str(logs)], timeout_s=120)
        took = time.monotonic() - t0
        assert p.returncode == 2, f"stdout:{p.stdout}\nstderr:{p.stderr}"
        err = p.stderr.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("asfm: error: "), p.stderr
        assert str(logs) in err[0] and "Traceback" not in p.stderr and ".rs:" not in p.stderr
        assert "another asfm daemon" in err[0] or "address" in err[0].lower(), err[0]
        assert "take-off requested" not in p.stdout and "starting the world" not in p.stdout
        assert took < 60
        assert not (logs / "world.log").exists()  # no simulated vehicle, no mocap went anywhere
        assert foreign.poll() is None
    finally:
        foreign.terminate()
        foreign.wait(20)
    text = flog.read_text()
    assert "operator" not in text, text  # the daemon logs every control request it answers


def test_verdict_line_wording():
    """The line the README shows, parsed by VERDICT_RE (the safety cases: tests/test_verdict.py)."""
    from asfm.cli.demo_cmd import verdict_line

    base = {"took_off": True, "landed": True, "followed_s": 53.6, "median_companion_error_m": 0.214,
            "min_separation_m": 0.853, "daemon_exit": 0}
    line = verdict_line(base)
    assert line == "PASS  took off, followed 54 s, median error 0.21 m, closest person 0.85 m, landed"
    m = VERDICT_RE.match(line)
    assert m and m["followed_s"] == "54" and m["error_m"] == "0.21" and m["closest_m"] == "0.85"
    bad = verdict_line({**base, "landed": False, "min_separation_m": 0.31})
    assert bad.startswith(f"FAIL  a person came 0.31 m from the drone (floor {FLOOR_M:g} m) — took off")
    assert "did NOT land" in bad and f"inside the {FLOOR_M:g} m floor" in bad
    assert VERDICT_RE.match(bad)["landed"] == "did NOT land"
    assert verdict_line({**base, "daemon_exit": 3}).startswith("FAIL")
    none = verdict_line({**base, "took_off": False, "landed": False, "median_companion_error_m": None,
                         "min_separation_m": None})
    assert none == "FAIL  did NOT take off, did NOT land" and VERDICT_RE.match(none)


@pytest.mark.slow
def test_demo_stops_at_once_when_its_daemon_dies(tmp_path):
    """SIGKILL the demo's daemon in flight: the demo ends within seconds, exit 2, one line with
    the cause and the log folder (not a time-out a minute later)."""
    import re
    import signal

    logs = tmp_path / "logs"
    proc = subprocess.Popen([sys.executable, "-m", "asfm.cli", "demo", "--duration", "60", "--log-dir",
                             str(logs)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen = []
    try:
        pid = None
        for line in proc.stdout:
            seen.append(line)
            m = re.search(r"daemon up \(pid (\d+)\)", line)
            pid = int(m.group(1)) if m else pid
            if "following the human" in line:
                break
        assert pid is not None, "".join(seen)
        os.kill(pid, signal.SIGKILL)
        t_kill = time.monotonic()
        out, err = proc.communicate(timeout=60)
        took = time.monotonic() - t_kill
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 2, "".join(seen) + out + err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "the demo's daemon exited with status -9" in lines[0], err
    assert f"(logs in {logs})" in lines[0]
    assert took < 40, f"the demo took {took:.1f} s to notice"  # it would wait > 60 s for a landing
    assert "PASS" not in out
