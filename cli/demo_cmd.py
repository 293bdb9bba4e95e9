"""``asfm demo``: the closed-loop simulated demo, no hardware, no router.

Starts the control daemon (``asfm run``) and the simulated world (``asfm sim world``: a
social-force crowd publishing mocap frames over Zenoh, and a simulated PX4 or ArduCopter
speaking MAVLink on loopback UDP) as two processes, then acts as the operator: takes off,
accompanies the human through the scenario, lands, and exits 0 when all of it happened and it
was safe (the verdict: :mod:`asfm.sim.verdict`). Every message crosses real Zenoh and real
MAVLink. The report is computed from the daemon's telemetry as any subscriber sees it, and
from the world's mocap frames only to name the person in a breach of the separation floor.

Isolation: by default the demo's daemon listens on a free loopback TCP port and a free UDP
port, so a daemon already running on the machine (the service, on the default Zenoh endpoint
and MAVLink port of ``asfm.schemas.defaults``) is never touched. The demo gives its daemon a
random nonce (``ASFM_INSTANCE``) and checks that every status reply carries it before it
starts the world and before each command it sends, so no frame, vehicle or command of the demo
reaches another daemon.

Output: one line per phase from the first second, a live summary, and a verdict line
(``PASS  took off, followed 54 s, ...`` or ``FAIL  <why> — took off, ...``); the JSON report
(with the verdict's reasons, the floor breaches and every daemon counter by name) only with
--report. Times are seconds since the demo started, as its phase lines print them.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import secrets
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

from asfm.schemas import Keys, MocapFrame, SchemaError, Telemetry, Transition, decode, defaults
from asfm.schemas.counters import dropped_frames, fault_counters, ordered
from asfm.sim.verdict import (  # noqa: F401  (VERDICT_RE: what tests parse the verdict line with)
    CONTACT_M,
    FLYING_STATES,
    VERDICT_RE,
    gap_closer,
    nearest_in_frame,
    separation_episodes,
    separation_floor_m,
    verdict,
    verdict_line,
)

from .common import CliError, connect, query_status, send_control, user_words

NAME_MATCH_M = 0.15  # a mocap frame names the person of a breach when it agrees with the telemetry this well
SETTLE_S = 5.0  # companion error is scored after this long in FOLLOW
MIN_DURATION_S = 15.0  # take-off, a few seconds of following, landing
LAND_BEFORE_END_S = 8.0  # the land request goes out this long before --duration ends
START_TIMEOUT_S = 45.0  # generous: a busy 2-core machine takes seconds to import and bind
CONFIRM_TIMEOUT_S = 5.0  # the demo's daemon must answer a status query within this before a command
READY_TIMEOUT_S = 60.0

EXAMPLES = """examples:
  asfm demo                                   60 s on the promenade with a simulated PX4
  asfm demo --scenario plaza --duration 30    shorter, another scene
  asfm demo --autopilot ardupilot --report r.json
  asfm demo --drones 3 --scenario plaza       three daemons, three drones, three people
  asfm watch --zenoh-endpoint EP              (another terminal) the live telemetry; the demo prints EP
"""


def _duration(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not v >= MIN_DURATION_S or v == float("inf"):
        raise argparse.ArgumentTypeError(
            f"must be at least {MIN_DURATION_S:g} s (take-off and landing alone take about 10 s), got {text}")
    return v


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"must be 0 (pick a free one) or 1-65535, got {v}")
    return v


def _drones(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number of drones: {text!r}") from None
    if not 1 <= v <= 8:
        raise argparse.ArgumentTypeError(f"must be 1 to 8 drones, got {v}")
    return v


def _scenario_names() -> str:
    try:
        from asfm.sim.scenario import shipped_scenarios

        # the demo flies one drone: the several-drone layouts (asfm sweep --drones) are not offered
        return "|".join(n for n in shipped_scenarios(one_drone=True) if n != "sweep")
    except Exception:  # help must never fail
        return "promenade|plaza|crowd|empty"


def register(sub) -> None:
    p = sub.add_parser(
        "demo", help="closed-loop simulated demo: take off, accompany the human, land",
        description="Start the daemon and a simulated world (crowd, mocap feed, simulated autopilot) on "
        "free loopback ports, take off, accompany the walking human, land, and print a verdict. "
        "Exit status 0 when the drone took off, followed for the time asked and landed, with nobody "
        "inside the separation floor and no landing or failsafe the demo did not ask for.",
        epilog=EXAMPLES,
    )
    p.add_argument("--scenario", default="promenade", metavar="NAME|FILE",
                   help=f"shipped scenario ({_scenario_names()}) or a TOML file")
    p.add_argument("--duration", type=_duration, default=60.0, metavar="S",
                   help=f"seconds from the take-off request to the land request + {LAND_BEFORE_END_S:g} s "
                   f"(>= {MIN_DURATION_S:g})")
    p.add_argument("--autopilot", choices=["px4", "ardupilot"], default="px4",
                   help="which simulated autopilot the daemon flies")
    p.add_argument("--report", default=None, metavar="PATH", help="also write the JSON report here")
    p.add_argument("--zenoh-endpoint", default=None, metavar="EP",
                   help="loopback endpoint the demo's daemon listens on (default: a free port)")
    p.add_argument("--mavlink-port", type=_port, default=0, metavar="PORT",
                   help="loopback UDP port of the MAVLink link (default: 0 = a free port)")
    p.add_argument("--quiet", action="store_true", help="only the verdict line (and errors)")
    p.add_argument("--mocap", choices=["zenoh", "natnet"], default="zenoh",
                   help="natnet: the world streams NatNet and asfm mocap natnet bridges it to Zenoh")
    p.add_argument("--record", default=None, metavar="FILE.mcap",
                   help="record the flight (mocap, telemetry, vehicle, events) into this MCAP file")
    p.add_argument("--log-dir", default=None, metavar="DIR",
                   help="keep the daemon's and the world's logs here (default: a new temporary folder)")
    p.add_argument("--drones", type=_drones, default=1, metavar="N",
                   help="fly N drones on one site: N daemons (each its own config, MAVLink port and human), "
                   "the world with N vehicles; a verdict line per drone and one for the drones together "
                   "(asfm.cli.demo_drones)")
    p.add_argument("--secure", action="store_true",
                   help="a hardened site: generate one (asfm site init) in the log folder and run every "
                   "process with its role's config (mutual TLS, user/password, access control); with "
                   "--drones N an identity per daemon and the site router as the hub")
    p.set_defaults(func=_demo, zenoh_config=None, site=defaults.SITE, drone=defaults.DRONE)


# ============================================================================ what it starts
def daemon_argv(args, endpoint: str, port: int) -> list[str]:
    """``asfm run`` arguments of the demo's daemon (options that change the daemon add here)."""
    site = getattr(args, "secure_site", None)
    secure = ["--zenoh-config", str(site / "daemon.json5")] if site else []
    return ["run", "--zenoh-endpoint", endpoint, "--mavlink-url", f"udpin:127.0.0.1:{port}",
            "--vehicle-model", args.autopilot, *secure]


def world_argv(args, endpoint: str, port: int) -> list[str]:
    """``asfm sim world`` arguments of the demo's world (options that change the feed add here)."""
    return ["sim", "world", "--scenario", args.scenario, "--autopilot", args.autopilot,
            "--zenoh-endpoint", endpoint, "--mavlink-url", f"udpout:127.0.0.1:{port}",
            "--duration", str(args.duration + 60.0), "--wait-for-follow",
            *(["--zenoh-config", str(args.secure_site / "mocap.json5")] if getattr(args, "secure_site", None)
              else [])]


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A loopback port nobody holds right now (the kernel's pick for port 0)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_is_free(port: int, kind: int = socket.SOCK_STREAM) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


# ============================================================================ telemetry
class _Recorder:
    """Collects telemetry and transitions from Zenoh threads; keeps the newest mocap frame, to
    name the person nearest the drone when the telemetry reports someone inside the floor."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.telemetry: list[tuple[float, Telemetry]] = []
        self.transitions: list[tuple[float, Transition]] = []
        # telemetry index → (name, kind, who closed the gap) of the person nearest the drone in a breach
        self.who: dict[int, tuple[str, str, str | None]] = {}
        self.frame: bytes | None = None  # the newest mocap frame, undecoded (decoded only on a breach)
        self.prev_frame: bytes | None = None  # the one before it (the velocities of a breach's start)
        self.floor_m = separation_floor_m()
        self.in_breach = False  # the last telemetry was inside the floor (Zenoh calls on_tel in order)
        self.mocap_frames = 0  # received: without them no breach can be named
        self.bad = 0

    def _view(self, frame: MocapFrame) -> MocapFrame:
        """The frame as this drone's breaches are named from (one drone: as it is)."""
        return frame

    def on_mocap(self, s) -> None:
        # 120 Hz: keep the bytes, decode only when needed (one tuple assignment: a consistent pair)
        self.prev_frame, self.frame = self.frame, s.payload.to_bytes()
        self.mocap_frames += 1

    def _nearest(self, t: Telemetry, first: bool) -> tuple[str, str, str | None] | None:
        """The person the newest mocap frame puts nearest the drone, when its distance agrees
        with the telemetry's (so the name is that of the breach), else None; with who closed the
        gap (:func:`gap_closer`) from the two newest frames when ``first`` (a breach's start)."""
        prev, data = self.prev_frame, self.frame
        if data is None:
            return None
        try:
            frame = self._view(decode(MocapFrame, data))
            near = nearest_in_frame(frame.bodies)
            closer = None
            if first and near is not None and prev is not None:
                closer = gap_closer(self._view(decode(MocapFrame, prev)), frame, near[0])
        except SchemaError:
            return None
        if near is None or abs(near[2] - t.nearest_person_m) > NAME_MATCH_M:
            return None
        return near[0], near[1], closer

    def on_tel(self, s) -> None:
        try:
            t = decode(Telemetry, s.payload.to_bytes())
        except SchemaError:
            self.bad += 1
            return
        now = time.monotonic()
        breach = (t.state in FLYING_STATES and t.nearest_person_m is not None
                  and t.nearest_person_m < self.floor_m)
        first = breach and not self.in_breach
        self.in_breach = breach
        who = self._nearest(t, first) if breach else None
        with self.lock:
            if who is not None:
                self.who[len(self.telemetry)] = who
            self.telemetry.append((now, t))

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

    def transitions_since(self, i: int) -> list[Transition]:
        with self.lock:
            return [t for _, t in self.transitions[i:]]


def _percentile(xs: list[float], q: float) -> float | None:
    if not xs:
        return None
    xs = sorted(xs)
    i = min(len(xs) - 1, max(0, int(round(q / 100 * (len(xs) - 1)))))
    return xs[i]


def build_report(rec: _Recorder, started: float, ended: float, *, t0: float | None = None,
                 land_requested: float | None = None, follow_window_s: float | None = None) -> dict:
    """The demo's JSON report, from telemetry (what any subscriber could compute) and the names
    the mocap frames gave to breaches of the floor. Times (``t_s``, ``land_requested_s``) are
    seconds since ``t0`` (the demo's start, the clock of its phase lines; default ``started``);
    ``land_requested`` is when the demo's accepted ``land`` went out (monotonic, None: never);
    ``follow_window_s`` the time the demo asked to follow for (take-off request to land request)."""
    t0 = started if t0 is None else t0
    with rec.lock:
        tel = list(rec.telemetry)
        timed = list(rec.transitions)
        who = dict(rec.who)
    trans = [t for _, t in timed]
    states = [t.state for _, t in tel]
    took_off = any(t.to_state == "FOLLOW" for t in trans) or "FOLLOW" in states
    landed = any(t.to_state == "LANDED" for t in trans)
    follow_start = None
    followed_s = 0.0
    errs, seps, rates, lats = [], [], [], []
    prev = None
    for now, t in tel:
        if t.state == "FOLLOW":
            if prev is not None and prev[1].state == "FOLLOW":
                followed_s += now - prev[0]
            follow_start = follow_start or now
            if now - follow_start >= SETTLE_S and t.distance_companion_m is not None:
                errs.append(t.distance_companion_m)
            if now - follow_start >= 1.0:
                rates.append(t.setpoint_rate_hz)
        else:
            follow_start = None if t.state not in ("HOLD",) else follow_start
        if t.state in FLYING_STATES and t.nearest_person_m is not None:
            seps.append(t.nearest_person_m)
        if t.latency_ms is not None and t.setpoint is not None:
            lats.append(t.latency_ms)
        prev = (now, t)
    last = tel[-1][1] if tel else None
    c = last.counters if last else {}
    floor_m = separation_floor_m()
    samples = ((now - t0, t.state, t.nearest_person_m, *who.get(i, (None, None, None)))
               for i, (now, t) in enumerate(tel))
    breaches = separation_episodes(samples, floor_m, CONTACT_M)
    return {
        "took_off": took_off,
        "landed": landed,
        "duration_s": round(ended - started, 3),
        "followed_s": round(followed_s, 1),
        "median_companion_error_m": statistics.median(errs) if errs else None,
        "p90_companion_error_m": _percentile(errs, 90),
        "max_companion_error_m": max(errs) if errs else None,
        "min_separation_m": min(seps) if seps else None,
        "separation_floor_m": floor_m,
        "contact_m": CONTACT_M,
        "floor_breaches": breaches,
        "contacts": sum(1 for e in breaches if e["contact"]),
        "breaches_drone_closed": sum(1 for e in breaches if e["closed_by"] == "drone"),
        "setpoint_rate_hz_min": min(rates) if rates else None,
        "follow_window_s": follow_window_s,
        "land_requested_s": None if land_requested is None else round(land_requested - t0, 2),
        "state_transitions": [
            {"from": t.from_state, "to": t.to_state, "reason": t.reason, "t_s": round(now - t0, 2)}
            for now, t in timed
        ],
        "dropped_frames": dropped_frames(c),
        "faults": {k: n for k, n in fault_counters(c).items() if n},  # the non-zero ones, at a glance
        "counters": ordered(c),  # every counter the daemon keeps, by name (schemas/counters.py)
        "latency_ms_p50": _percentile(lats, 50),
        "latency_ms_p99": _percentile(lats, 99),
        "telemetry_messages": len(tel),
        "mocap_frames": rec.mocap_frames,
        "overruns": int(c.get("overruns", 0)),
    }


# ============================================================================ processes


def _cause(log_path: Path) -> str:
    """The most telling line of a dead child's log: its ``asfm: error:`` line, else the last
    error or traceback line, else the last line; without library source paths."""
    try:
        lines = [ln.strip() for ln in log_path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return "no log"
    if not lines:
        return "nothing in its log"
    pick = next((ln for ln in reversed(lines) if ln.startswith("asfm: error:")), None)
    if pick is None:
        pick = next((ln for ln in reversed(lines) if "Error" in ln or "ERROR" in ln), lines[-1])
    return user_words(pick.removeprefix("asfm: error: "))


class _Children:
    """The demo's child processes and their logs; fails fast when one dies."""

    def __init__(self, log_dir: Path, instance: str) -> None:
        self.log_dir = log_dir
        self.instance = instance
        self.procs: list[tuple[str, subprocess.Popen, Path]] = []

    def spawn(self, name: str, argv: list[str], log_name: str) -> subprocess.Popen:
        path = self.log_dir / log_name
        env = {**os.environ, "ASFM_INSTANCE": self.instance}
        with open(path, "w") as out:  # the child holds its own descriptor
            p = subprocess.Popen([sys.executable, "-m", "asfm.cli", *argv], stdout=out,
                                 stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True,
                                 env=env)
        self.procs.append((name, p, path))
        return p

    def check(self) -> None:
        for name, p, path in self.procs:
            if p.poll() is not None:
                raise CliError(f"the demo's {name} exited with status {p.returncode}: {_cause(path)} "
                               f"(logs in {self.log_dir})")

    def stop_all(self) -> dict[str, int]:
        rcs = {}
        for name, p, _ in reversed(self.procs):
            rcs[name] = _stop(p, name)
        return rcs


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


def _wait(pred, timeout_s: float, kids: _Children, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        kids.check()
        time.sleep(0.1)
    kids.check()
    raise CliError(f"timed out after {timeout_s:g} s waiting for {what} (logs in {kids.log_dir})")


class OwnDaemons:
    """The demo's own daemons told apart from another asfm daemon answering on the same keys (a
    second daemon on the machine, on the same endpoint): :meth:`status` is ours or None, a
    foreign instance's reply noted in ``foreign``; :meth:`answered` waits for ours at start,
    :meth:`confirmed` before each command. ``whose``: " for NAME" in a several-drone demo's lines."""

    def __init__(self, session, instance: str, kids: _Children, endpoint: str, log_dir) -> None:
        self.session, self.instance, self.kids = session, instance, kids
        self.endpoint, self.log_dir = endpoint, log_dir
        self.foreign: list[str] = []

    def status(self, keys: Keys):
        st = query_status(self.session, keys, 0.5)
        if st is not None and st.instance != self.instance:
            self.foreign.append(st.instance or "(none)")
            return None
        return st

    def answered(self, keys: Keys, what: str, whose: str = "") -> None:
        """Wait for our daemon's first answer; another's instead ends the demo, nothing sent."""
        try:
            _wait(lambda: self.status(keys) is not None, START_TIMEOUT_S, self.kids, what)
        except CliError:
            if self.foreign:
                raise CliError(f"another asfm daemon (instance {self.foreign[-1]}) answers{whose} at "
                               f"{self.endpoint}, not the demo's; nothing was sent to it. Logs in "
                               f"{self.log_dir}") from None
            raise

    def confirmed(self, keys: Keys, what: str, whose: str = ""):
        """Our daemon's status before a command; a busy machine may take a few tries, a foreign
        daemon's reply or none for CONFIRM_TIMEOUT_S ends the demo, nothing sent."""
        deadline = time.monotonic() + CONFIRM_TIMEOUT_S
        n_foreign = len(self.foreign)
        while ((st := self.status(keys)) is None and len(self.foreign) == n_foreign
               and time.monotonic() < deadline):
            self.kids.check()
            time.sleep(0.1)
        if st is None:
            self.kids.check()
            who = f"another asfm daemon (instance {self.foreign[-1]})" if self.foreign else "nobody"
            raise CliError(f"{who} answers{whose} at {self.endpoint} instead of the demo's daemon; nothing "
                           f"was sent ({what}). Logs in {self.log_dir}")
        return st


# ============================================================================ the demo
def _demo(args) -> int:
    import tempfile

    if args.drones > 1:
        from .demo_drones import demo_drones

        return demo_drones(args)
    t_start = time.monotonic()
    quiet = args.quiet

    def say(msg: str) -> None:
        if not quiet:
            print(f"[{time.monotonic() - t_start:5.1f}s] {msg}", flush=True)

    from .scenario_arg import scenario_from_arg

    scenario_from_arg(args.scenario)  # a bad scenario is reported here, before anything starts
    if args.zenoh_endpoint is None:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
    else:
        endpoint = args.zenoh_endpoint
        m = re.fullmatch(r"tcp/127\.0\.0\.1:(\d+)", endpoint)
        if m and not port_is_free(int(m.group(1))):
            raise CliError(f"--zenoh-endpoint {endpoint}: that port is already in use (another asfm "
                           "daemon?); leave the option out and the demo picks a free one")
    port = args.mavlink_port or free_port(socket.SOCK_DGRAM)
    if args.mavlink_port and not port_is_free(port, socket.SOCK_DGRAM):
        raise CliError(f"--mavlink-port {port}: that UDP port is already in use (another daemon or "
                       "vehicle?); leave the option out and the demo picks a free one")
    args.zenoh_endpoint = endpoint
    keys = Keys(args.site, args.drone)
    log_dir = Path(args.log_dir or tempfile.mkdtemp(prefix="asfm-demo-"))
    log_dir.mkdir(parents=True, exist_ok=True)
    if args.secure:
        from .site_cmd import demo_site

        endpoint = "tls/" + endpoint.split("/", 1)[1]
        args.zenoh_endpoint = endpoint
        args.secure_site, args.zenoh_config = demo_site(log_dir / "site", keys, endpoint, bool(args.record))
    instance = secrets.token_hex(6)
    kids = _Children(log_dir, instance)
    if not quiet:
        print(f"asfm demo: scenario {args.scenario}, simulated {args.autopilot}, {args.duration:g} s; "
              f"logs in {log_dir}", flush=True)
    say(f"starting the daemon on {endpoint} (MAVLink udp 127.0.0.1:{port})")
    kids.spawn("daemon", daemon_argv(args, endpoint, port), "daemon.log")
    rec = _Recorder()
    started = time.monotonic()
    report: dict | None = None
    try:
        try:
            # a client: routed by the daemon's peer, it sees the world's mocap too (names a breach)
            session = connect(args, wait_s=START_TIMEOUT_S, what="asfm demo", role="client")
        except CliError:
            kids.check()  # the daemon died: say why, not "nobody answers"
            raise
        with session:
            sub_t = session.declare_subscriber(keys.telemetry, rec.on_tel)
            sub_e = session.declare_subscriber(keys.events, rec.on_evt)
            sub_m = session.declare_subscriber(keys.mocap, rec.on_mocap)
            own = OwnDaemons(session, instance, kids, endpoint, log_dir)

            def ours():
                return own.status(keys)

            own.answered(keys, "the demo's daemon to answer")
            # The daemon binds its MAVLink port just after it starts answering: wait for that
            # before the simulated vehicle starts sending there.
            _wait(lambda: not port_is_free(port, socket.SOCK_DGRAM), START_TIMEOUT_S, kids,
                  f"the daemon to open MAVLink udp 127.0.0.1:{port}")
            watch = (f"--zenoh-config {args.secure_site / 'viewer.json5'}" if args.secure
                     else f"--zenoh-endpoint {endpoint}")
            say(f"daemon up (pid {kids.procs[0][1].pid}); watch it live: asfm watch {watch}")
            if args.record:
                from .record_cmd import start_recorder

                start_recorder(kids, args, endpoint, _wait)
                say(f"recording into {args.record}")
            say(f"starting the world: scenario {args.scenario}, simulated {args.autopilot}")
            world = world_argv(args, endpoint, port)
            if args.mocap == "natnet":
                from .mocap_cmd import demo_natnet

                world += demo_natnet(args, kids, endpoint, log_dir)
                say("mocap through NatNet: world -> NatNet UDP -> asfm mocap natnet -> Zenoh")
            kids.spawn("simulated world", world, "world.log")
            say("waiting for the vehicle's heartbeat and the mocap of human and drone")
            seen = {"vehicle": False, "mocap": False}

            def ready() -> bool:
                st = ours()
                if st is None:
                    return False
                if st.vehicle_connected and not seen["vehicle"]:
                    seen["vehicle"] = True
                    say(f"vehicle heartbeat received ({args.autopilot})")
                if st.human_seen and st.drone_seen and not seen["mocap"]:
                    seen["mocap"] = True
                    say("mocap: human and drone seen")
                return bool(st.vehicle_connected and st.human_seen and st.drone_seen)

            _wait(ready, READY_TIMEOUT_S, kids, "the vehicle link and the mocap of human and drone")
            t_request = time.monotonic()
            land_at = t_request + max(args.duration - LAND_BEFORE_END_S, 5.0)

            def command(verb: str):
                own.confirmed(keys, verb)
                return send_control(session, keys, verb, operator="operator" if args.secure else "cli")

            say("take-off requested")
            _wait(lambda: command("takeoff").ok, 10.0, kids, "take-off accepted")
            n_tr = 0
            last_show = time.monotonic()
            landing = False
            land_requested = None  # when the accepted land request went out
            landed_early = False  # LANDED before the demo asked: nothing left to fly
            landed_seen_at = None  # a LANDED event, or LANDED telemetry (events can be missed)
            tty = sys.stdout.isatty()
            live_open = False
            while True:
                now = time.monotonic()
                kids.check()
                for tr in rec.transitions_since(n_tr):
                    n_tr += 1
                    if live_open:
                        print(flush=True)
                        live_open = False
                    words = {"TAKEOFF": "taking off", "FOLLOW": "following the human",
                             "LANDING": "landing", "LANDED": "landed", "HOLD": "holding"}
                    say(f"{words.get(tr.to_state, tr.to_state)} ({tr.from_state} -> {tr.to_state}"
                        + (f": {tr.reason}" if tr.reason else "") + ")")
                    if tr.to_state == "LANDED" and landing:
                        landed_seen_at = landed_seen_at or now - 1.0
                    landed_early = landed_early or (tr.to_state == "LANDED" and not landing)
                if landed_early:
                    say("landed before the demo asked: nothing left to fly")
                    break
                t = rec.latest()
                state = t.state if t else "?"
                if not landing and now >= land_at:
                    say("land requested")
                    land_requested = time.monotonic()
                    landing = command("land").ok
                if state == "LANDED" and landing:
                    landed_seen_at = landed_seen_at or now
                    if now - landed_seen_at >= 1.0:  # the LANDED event has had a second to arrive
                        break
                if now > land_at + 30.0:
                    raise CliError(f"not landed 30 s after the land request (state {state}); "
                                   f"logs in {log_dir}")
                if not quiet and t is not None and now - last_show >= (0.5 if tty else 5.0):
                    last_show = now
                    from .watch_cmd import summary_line

                    line = f"[{now - t_start:5.1f}s]   " + summary_line(t)
                    print(("\r\033[K" + line) if tty else line, end="" if tty else "\n", flush=True)
                    live_open = tty
                time.sleep(0.05)
            if live_open:
                print(flush=True)
            report = build_report(rec, started, time.monotonic(), t0=t_start,
                                  land_requested=land_requested if landing else None,
                                  follow_window_s=round(land_at - t_request, 2))
            del sub_t, sub_e, sub_m
    finally:
        rcs = kids.stop_all()
    report["daemon_exit"] = rcs.get("daemon", 0)
    report["log_dir"] = str(log_dir)
    ok, reasons = verdict(report)
    report["verdict"] = "PASS" if ok else "FAIL"
    report["verdict_reasons"] = reasons
    line = verdict_line(report, (ok, reasons))
    if args.report:
        Path(args.report).write_text(json.dumps(report, indent=2) + "\n")
        if not quiet:
            print(f"report written to {args.report}")
    print(line, flush=True)
    return 0 if ok else 1
