"""``asfm demo``: the closed-loop simulated demo, no hardware, no router.

Starts the control daemon (``asfm run``) and the simulated world (``asfm sim world``: a
social-force crowd publishing mocap frames over Zenoh, and a simulated PX4 or ArduCopter
speaking MAVLink on loopback UDP) as two processes, then acts as the operator: takes off,
accompanies the human through the scenario, lands, and exits 0 when all of it happened.
Every message crosses real Zenoh and real MAVLink. The report is computed from the daemon's
telemetry as any subscriber sees it.
"""

from __future__ import annotations

import json
import os
import signal
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

from asfm.schemas import Keys, SchemaError, Telemetry, Transition, decode

from .common import connect, query_status, send_control
from .main import CliError

DROP_COUNTERS = ("dropped_old", "dropped_nonfinite", "decode_errors")
SETTLE_S = 5.0  # companion error is scored after this long in FOLLOW


def register(sub) -> None:
    p = sub.add_parser("demo", help="closed-loop simulated demo: take off, accompany the human, land")
    p.add_argument("--scenario", default="promenade", help="scenario name or TOML file (default promenade)")
    p.add_argument("--duration", type=float, default=60.0, help="seconds from take-off request to landed")
    p.add_argument("--autopilot", choices=["px4", "ardupilot"], default="px4")
    p.add_argument("--report", default=None, metavar="PATH", help="write a JSON report here")
    p.add_argument("--zenoh-endpoint", default=None, metavar="EP",
                   help="loopback endpoint the demo's daemon listens on (default: the asfm default)")
    p.add_argument("--mavlink-port", type=int, default=14540, help="loopback UDP port of the MAVLink link")
    p.add_argument("--quiet", action="store_true", help="no live summary")
    p.add_argument("--log-dir", default=None, help="keep the daemon's and the world's logs here")
    p.set_defaults(func=_demo, zenoh_config=None, site="lab", drone="drone1")


class _Recorder:
    """Collects telemetry and transitions from Zenoh threads."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.telemetry: list[tuple[float, Telemetry]] = []
        self.transitions: list[tuple[float, Transition]] = []
        self.bad = 0

    def on_tel(self, s) -> None:
        try:
            t = decode(Telemetry, s.payload.to_bytes())
        except SchemaError:
            self.bad += 1
            return
        with self.lock:
            self.telemetry.append((time.monotonic(), t))

    def on_evt(self, s) -> None:
        try:
            t = decode(Transition, s.payload.to_bytes())
        except SchemaError:
            self.bad += 1
            return
        with self.lock:
            self.transitions.append((time.monotonic(), t))

    def latest(self) -> Telemetry | None:
        with self.lock:
            return self.telemetry[-1][1] if self.telemetry else None


def _percentile(xs: list[float], q: float) -> float | None:
    if not xs:
        return None
    xs = sorted(xs)
    i = min(len(xs) - 1, max(0, int(round(q / 100 * (len(xs) - 1)))))
    return xs[i]


def build_report(rec: _Recorder, started: float, ended: float) -> dict:
    """The demo's JSON report, from telemetry alone (what any subscriber could compute)."""
    with rec.lock:
        tel = list(rec.telemetry)
        trans = [t for _, t in rec.transitions]
    states = [t.state for _, t in tel]
    took_off = any(t.to_state == "FOLLOW" for t in trans) or "FOLLOW" in states
    landed = any(t.to_state == "LANDED" for t in trans)
    follow_start = None
    errs, seps, rates, lats = [], [], [], []
    for now, t in tel:
        if t.state == "FOLLOW":
            follow_start = follow_start or now
            if now - follow_start >= SETTLE_S and t.distance_companion_m is not None:
                errs.append(t.distance_companion_m)
            if now - follow_start >= 1.0:
                rates.append(t.setpoint_rate_hz)
        else:
            follow_start = None if t.state not in ("HOLD",) else follow_start
        if t.state in ("FOLLOW", "HOLD") and t.nearest_person_m is not None:
            seps.append(t.nearest_person_m)
        if t.latency_ms is not None and t.setpoint is not None:
            lats.append(t.latency_ms)
    last = tel[-1][1] if tel else None
    c = last.counters if last else {}
    return {
        "took_off": took_off,
        "landed": landed,
        "duration_s": round(ended - started, 3),
        "median_companion_error_m": statistics.median(errs) if errs else None,
        "min_separation_m": min(seps) if seps else None,
        "setpoint_rate_hz_min": min(rates) if rates else None,
        "state_transitions": [
            {"from": t.from_state, "to": t.to_state, "reason": t.reason} for t in trans
        ],
        "dropped_frames": int(sum(c.get(k, 0) for k in DROP_COUNTERS)),
        "latency_ms_p50": _percentile(lats, 50),
        "latency_ms_p99": _percentile(lats, 99),
        "telemetry_messages": len(tel),
        "overruns": int(c.get("overruns", 0)),
    }


def _spawn(argv: list[str], log_path: Path | None) -> subprocess.Popen:
    out = open(log_path, "w") if log_path else subprocess.DEVNULL  # noqa: SIM115 (closed by the child's exit)
    return subprocess.Popen([sys.executable, "-m", "asfm.cli", *argv], stdout=out, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, start_new_session=True)


def _stop(p: subprocess.Popen, name: str, timeout_s: float = 8.0) -> int:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            print(f"asfm demo: {name} did not stop in {timeout_s:g} s; killing it", file=sys.stderr)
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    return p.returncode


def _wait(pred, timeout_s: float, procs, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        for name, p in procs:
            if p.poll() is not None:
                raise CliError(f"{name} exited with status {p.returncode} while waiting for {what}")
        time.sleep(0.1)
    raise CliError(f"timed out after {timeout_s:g} s waiting for {what}")


def _demo(args) -> int:
    import tempfile

    from asfm.drivers.zenoh_io import default_endpoint

    from .scenario_arg import scenario_from_arg
    from .watch_cmd import summary_line

    scenario_from_arg(args.scenario)  # a bad scenario is reported here, before anything starts
    endpoint = args.zenoh_endpoint or default_endpoint()
    args.zenoh_endpoint = endpoint
    keys = Keys(args.site, args.drone)
    log_dir = Path(args.log_dir or tempfile.mkdtemp(prefix="asfm-demo-"))
    log_dir.mkdir(parents=True, exist_ok=True)
    port = args.mavlink_port
    daemon = _spawn(["run", "--zenoh-endpoint", endpoint, "--mavlink-url", f"udpin:127.0.0.1:{port}"],
                    log_dir / "daemon.log")
    procs = [("daemon", daemon)]
    world = None
    rec = _Recorder()
    started = time.monotonic()
    rc = 1
    try:
        session = connect(args, wait_s=15.0, what="asfm demo")
        with session:
            sub_t = session.declare_subscriber(keys.telemetry, rec.on_tel)
            sub_e = session.declare_subscriber(keys.events, rec.on_evt)
            _wait(lambda: query_status(session, keys, 0.5) is not None, 15.0, procs, "the daemon's status")
            world = _spawn(["sim", "world", "--scenario", args.scenario, "--autopilot", args.autopilot,
                            "--zenoh-endpoint", endpoint, "--mavlink-url", f"udpout:127.0.0.1:{port}",
                            "--duration", str(args.duration + 60.0), "--wait-for-follow"],
                           log_dir / "world.log")
            procs.append(("simulated world", world))

            def ready() -> bool:
                st = query_status(session, keys, 0.5)
                return bool(st and st.vehicle_connected and st.human_seen and st.drone_seen)

            _wait(ready, 20.0, procs, "vehicle link and mocap of human and drone")
            t_request = time.monotonic()
            land_at = t_request + max(args.duration - 8.0, 5.0)

            def show() -> None:
                if args.quiet:
                    return
                t = rec.latest()
                if t is not None:
                    line = f"[{time.monotonic() - started:5.1f}s] " + summary_line(t)
                    tty = sys.stdout.isatty()
                    print(("\r\033[K" + line) if tty else line, end="" if tty else "\n", flush=True)

            _wait(lambda: send_control(session, keys, "takeoff").ok, 10.0, procs, "take-off accepted")
            last_show = 0.0
            landing = False
            while True:
                now = time.monotonic()
                for name, p in procs:
                    if p.poll() is not None:
                        raise CliError(f"{name} exited with status {p.returncode}; logs in {log_dir}")
                t = rec.latest()
                state = t.state if t else "?"
                if not landing and now >= land_at:
                    reply = send_control(session, keys, "land")
                    landing = reply.ok
                if state == "LANDED" and landing:
                    break
                if now > land_at + 30.0:
                    raise CliError(f"not landed 30 s after the land request (state {state})")
                if now - last_show >= (0.5 if sys.stdout.isatty() else 2.0):
                    last_show = now
                    show()
                time.sleep(0.05)
            if not args.quiet:
                print()
            ended = time.monotonic()
            report = build_report(rec, started, ended)
            rc = 0 if report["took_off"] and report["landed"] else 1
            del sub_t, sub_e
    finally:
        if world is not None:
            _stop(world, "simulated world")
        d_rc = _stop(daemon, "daemon")
    if d_rc not in (0, -signal.SIGTERM):
        print(f"asfm demo: daemon exited with status {d_rc}; log {log_dir / 'daemon.log'}", file=sys.stderr)
        rc = 1
    report["daemon_exit"] = d_rc
    text = json.dumps(report, indent=2)
    if args.report:
        Path(args.report).write_text(text + "\n")
    print(text)
    return rc
