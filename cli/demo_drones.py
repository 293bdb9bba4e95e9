"""``asfm demo --drones N``: the closed-loop simulated demo with N drones on one site.

What it starts (all on loopback, free ports, in a new log folder):

- N daemons (``asfm run --config <log_dir>/<drone>.toml``), drone k named ``drone<k>`` (k from 1),
  each config naming its drone, its MAVLink link (``udpin:127.0.0.1:<its free UDP port>``; the
  simulated vehicle's system id is k, learned from its heartbeat), its human's mocap body
  ``human<k>`` and ``[drones] names`` = all N. The first daemon listens on the demo's Zenoh
  endpoint (a Zenoh peer, as the one-drone demo's); every other process (the other daemons, the
  world, the demo itself) is its client (``<log_dir>/zenoh-client.json5``), so the first daemon
  routes everyone's traffic to everyone;
- the world (``asfm sim world --drones N``): N simulated vehicles, one per daemon's port, N
  accompanied humans on the scenario's routes (:class:`asfm.sim.world.World` with
  ``shared_route``), the crowd feeling every drone, one mocap feed with every body.

Then it takes every drone off, lets each accompany its human, lands them all, and prints a
verdict line per drone (the one-drone verdict, :mod:`asfm.sim.verdict`, of each drone's report,
:func:`asfm.cli.demo_cmd.build_report`) and one for the drones together: the closest two drones
came (centre to centre, 3D, over every mocap frame the demo received from the first take-off
request on) and the downwash incursions (a drone inside the cylinder below another:
``GuardParams.downwash_radius_m``, ``downwash_depth_m``), counted as episodes by the sweep's
metric (:class:`asfm.sim.metrics.DroneMetricAccumulator`). PASS only when every drone passes,
the drones never came closer than ``GuardParams.drone_separation_m`` and no drone entered
another's wash. Times are seconds since the demo started, as its phase lines print them.
"""

from __future__ import annotations

import json
import secrets
import socket
import tempfile
import threading
import time
from pathlib import Path

import msgspec
import numpy as np

from asfm.daemon.model.params import GuardParams
from asfm.drivers.zenoh_site_drones import daemon_name
from asfm.schemas import Keys, MocapFrame, SchemaError, decode
from asfm.sim.metrics import DroneMetricAccumulator, MetricParams
from asfm.sim.verdict import verdict, verdict_line

from . import demo_cmd as one
from .common import CliError, connect, send_control
from .site_cmd import drones_site, refuse_record


class DroneRecorder(one._Recorder):
    """One drone's telemetry and events (:class:`asfm.cli.demo_cmd._Recorder`), its breaches
    named from the frames seen as this drone sees them: the other drones left out, the other
    drones' humans people like the pedestrians."""

    def __init__(self, drone: str, human: str) -> None:
        super().__init__()
        self.drone, self.human = drone, human

    def _view(self, frame: MocapFrame) -> MocapFrame:
        bodies = []
        for b in frame.bodies:
            if b.kind == "drone" and b.name != self.drone:
                continue
            if b.kind == "human" and b.name != self.human:
                b = msgspec.structs.replace(b, kind="pedestrian")
            bodies.append(b)
        return msgspec.structs.replace(frame, bodies=bodies)


def pair_metric_params(guards: GuardParams | None = None) -> MetricParams:
    """The drone–drone figures' thresholds: the guards' separation and downwash cylinder."""
    g = guards or GuardParams()
    return MetricParams(drone_separation_m=g.drone_separation_m, downwash_radius_m=g.downwash_radius_m,
                        downwash_depth_m=g.downwash_depth_m)


class DronePairs:
    """Drone–drone figures from mocap frames: per frame with every drone's body, the pairwise 3D
    centre distances and the downwash cylinders (:class:`DroneMetricAccumulator`, episodes with
    the metric's hysteresis). Frames count only while ``scoring`` is set."""

    def __init__(self, drones: list[str], params: MetricParams | None = None) -> None:
        self.drones = list(drones)
        self.params = params or pair_metric_params()
        self.acc = DroneMetricAccumulator(1, len(self.drones), self.params)
        self.lock = threading.Lock()
        self.scoring = False
        self.frames = 0  # frames scored (every drone in them)
        self.incomplete = 0  # frames scored without every drone's body
        self._last_stamp: float | None = None

    def on_frame(self, frame: MocapFrame) -> None:
        if not self.scoring:
            return
        where = {b.name: b.position for b in frame.bodies if b.kind == "drone" and b.valid}
        with self.lock:
            if not all(d in where for d in self.drones):
                self.incomplete += 1
                return
            pos = np.array([[where[d] for d in self.drones]], dtype=float)  # (1, N, 3)
            if not np.isfinite(pos).all():
                self.incomplete += 1
                return
            dt = 0.0 if self._last_stamp is None else max(frame.stamp_s - self._last_stamp, 0.0)
            self._last_stamp = frame.stamp_s
            self.acc.update(dt, pos)
            self.frames += 1

    def results(self) -> dict:
        """min_separation_m (None before any frame), per drone nearest_m, separation_episodes,
        downwash_incursions (each drone's episodes inside another's cylinder, summed), frames."""
        with self.lock:
            r = self.acc.results()
            nearest = [float(x) for x in r["nearest_drone_m"]]
            frames, incomplete = self.frames, self.incomplete
        return {
            "min_separation_m": round(min(nearest), 3) if frames else None,
            "nearest_m": {d: (round(x, 3) if frames else None)
                          for d, x in zip(self.drones, nearest, strict=True)},
            "separation_episodes": int(r["drone_separations"].sum()),
            "downwash_incursions": int(r["downwash_incursions"].sum()),
            "downwash_time_s": round(float(r["downwash_time_s"].sum()), 3),
            "frames": frames,
            "incomplete_frames": incomplete,
        }


def drones_report(recs: dict[str, one._Recorder], pairs: DronePairs, started: float, ended: float, *,
                  t0: float | None = None, land_requested: dict[str, float | None] | None = None,
                  follow_window_s: float | None = None, daemon_exit: dict[str, int] | None = None,
                  guards: GuardParams | None = None) -> dict:
    """The several-drone demo's report: ``drones`` (each drone's :func:`build_report` with its
    ``daemon_exit``, ``verdict`` and ``verdict_reasons``), the drone–drone figures
    (``drone_drone_min_separation_m``, ``downwash_incursions``, …) and the overall ``verdict``:
    PASS only when every drone passes, the closest two drones were never nearer than
    ``drone_separation_m`` and no drone was in another's downwash cylinder."""
    g = guards or GuardParams()
    land_requested = land_requested or {}
    daemon_exit = daemon_exit or {}
    per: dict[str, dict] = {}
    for name, rec in recs.items():
        r = one.build_report(rec, started, ended, t0=t0, land_requested=land_requested.get(name),
                             follow_window_s=follow_window_s)
        r["daemon_exit"] = daemon_exit.get(name, 0)
        ok, reasons = verdict(r)
        r["verdict"], r["verdict_reasons"] = ("PASS" if ok else "FAIL"), reasons
        per[name] = r
    pr = pairs.results()
    together: list[str] = []  # what the drones did to each other
    sep = pr["min_separation_m"]
    if sep is None:
        together.append("no mocap frame with every drone in it: drone–drone separation unknown")
    elif sep < g.drone_separation_m:
        k = pr["separation_episodes"]
        together.append(f"two drones came {sep:.2f} m apart (separation {g.drone_separation_m:g} m; "
                        f"{k} time{'s' if k != 1 else ''} closer)")
    if pr["downwash_incursions"]:
        k = pr["downwash_incursions"]
        together.append(f"{k} downwash incursion{'s' if k > 1 else ''} (a drone within "
                        f"{g.downwash_radius_m:g} m under another, up to {g.downwash_depth_m:g} m below it)")
    reasons = [f"{name}: {'; '.join(r['verdict_reasons'])}" for name, r in per.items()
               if r["verdict"] != "PASS"]
    reasons += together
    return {
        "drones": per,
        "drone_names": list(recs),
        "drone_drone_min_separation_m": sep,
        "drone_separation_m": g.drone_separation_m,
        "drone_separation_episodes": pr["separation_episodes"],
        "nearest_drone_m": pr["nearest_m"],
        "downwash_incursions": pr["downwash_incursions"],
        "downwash_time_s": pr["downwash_time_s"],
        "downwash_radius_m": g.downwash_radius_m,
        "downwash_depth_m": g.downwash_depth_m,
        "drone_pair_frames": pr["frames"],
        "drone_pair_incomplete_frames": pr["incomplete_frames"],
        "follow_window_s": follow_window_s,
        "duration_s": round(ended - started, 3),
        "verdict": "FAIL" if reasons else "PASS",
        "verdict_reasons": reasons,
        "drone_pair_reasons": together,
    }


def drones_line(report: dict) -> str:
    """The drones together at a glance: ``PASS  3 drones: closest two 4.10 m apart (separation
    1 m), no downwash incursion`` or ``FAIL  <reasons> — ...``."""
    n = len(report["drones"])
    passed = sum(1 for r in report["drones"].values() if r["verdict"] == "PASS")
    sep = report["drone_drone_min_separation_m"]
    parts = [f"{n} drones, {passed} passed",
             "closest two: unknown" if sep is None else
             f"closest two {sep:.2f} m apart (separation {report['drone_separation_m']:g} m)"]
    w = report["downwash_incursions"]
    parts.append("no downwash incursion" if not w else f"{w} downwash incursion{'s' if w > 1 else ''}")
    if report["verdict"] == "PASS":
        return "PASS  " + ", ".join(parts)
    extra = report["drone_pair_reasons"]  # each drone's own reasons are on its line
    return "FAIL  " + ("; ".join(extra) + " — " if extra else "") + ", ".join(parts)


# ============================================================================ what it starts
def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return repr(float(v)) if isinstance(v, float) else str(v)


def daemon_config(site: str, drone: str, human: str, names: list[str], port: int, endpoint: str,
                  zenoh_file: Path | None) -> str:
    """The TOML config of drone ``drone``'s daemon: its name and body, its human's body, every
    drone of the site, its MAVLink port, its Zenoh session (the endpoint it listens on, or the
    Zenoh config file it connects with: the first daemon's clients', or its identity on a hardened
    site), the built-in fence (the one-drone demo's)."""
    g = GuardParams()
    zenoh = f"endpoint = {_toml(endpoint)}"
    if zenoh_file is not None:
        zenoh += f"\nconfig_file = {_toml(str(zenoh_file))}"
    return f"""# asfm demo --drones {len(names)}: the daemon of {drone}
site = {_toml(site)}
drone = {_toml(drone)}

[zenoh]
{zenoh}

[mavlink]
url = {_toml(f"udpin:127.0.0.1:{port}")}

[bodies]
human = {_toml(human)}
drone = {_toml(drone)}

[drones]
names = {_toml(names)}

[model.guards]
fence_min = {_toml(list(g.fence_min))}
fence_max = {_toml(list(g.fence_max))}
"""


def client_config(endpoint: str) -> str:
    """A Zenoh client of the first daemon (JSON5): routed by it, sees everyone's traffic."""
    return json.dumps({
        "mode": "client",
        "connect": {"endpoints": [endpoint], "timeout_ms": 10000, "exit_on_failure": True},
        "listen": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}},
    }, indent=2) + "\n"


def world_argv(args, endpoint: str, names: list[str], ports: list[int], client: Path) -> list[str]:
    urls = [a for p in ports for a in ("--mavlink-url", f"udpout:127.0.0.1:{p}")]
    return ["sim", "world", "--scenario", args.scenario, "--autopilot", args.autopilot,
            "--zenoh-endpoint", endpoint, "--zenoh-config", str(client), "--site", args.site,
            "--drones", str(len(names)), "--drone-names", ",".join(names), *urls,
            "--duration", str(args.duration + 60.0), "--wait-for-follow"]


def _free_udp_ports(n: int, base: int = 0) -> list[int]:
    """n distinct free loopback UDP ports: base … base + n − 1 (each checked), or the kernel's picks."""
    if base:
        ports = list(range(base, base + n))
        taken = [p for p in ports if p > 65535 or not one.port_is_free(p, socket.SOCK_DGRAM)]
        if taken:
            raise CliError(f"--mavlink-port {base}: UDP port {taken[0]} (of {base}..{base + n - 1}, one per "
                           "drone) is in use or out of range; leave the option out and the demo picks free "
                           "ones")
        return ports
    ports: list[int] = []
    while len(ports) < n:
        p = one.free_port(socket.SOCK_DGRAM)
        if p not in ports:
            ports.append(p)
    return ports


# ============================================================================ the demo
def demo_drones(args) -> int:
    """``asfm demo --drones N`` (N ≥ 2): exit 0 on PASS, 1 on FAIL, 2 (CliError) when it could not run."""
    t_start = time.monotonic()
    quiet = args.quiet
    n = args.drones

    def say(msg: str) -> None:
        if not quiet:
            print(f"[{time.monotonic() - t_start:5.1f}s] {msg}", flush=True)

    if args.secure:
        refuse_record(bool(args.record))
    from asfm.sim.world import check_drones

    from .scenario_arg import scenario_from_arg

    scenario = scenario_from_arg(args.scenario)
    try:
        check_drones(scenario, n, shared_route=True)
    except ValueError as exc:
        raise CliError(f"--drones {n}: {exc}") from None
    if args.zenoh_endpoint is None:
        endpoint = f"{'tls' if args.secure else 'tcp'}/127.0.0.1:{one.free_port()}"
    else:
        endpoint = args.zenoh_endpoint
        import re

        m = re.fullmatch(r"(?:tcp|tls)/127\.0\.0\.1:(\d+)", endpoint)
        if m and not one.port_is_free(int(m.group(1))):
            raise CliError(f"--zenoh-endpoint {endpoint}: that port is already in use (another asfm "
                           "daemon?); leave the option out and the demo picks a free one")
        if args.secure:  # the site router listens there, TLS only
            endpoint = "tls/" + endpoint.split("/", 1)[-1]
    args.zenoh_endpoint = endpoint
    from .sim_cmd import drone_names, human_names  # the sim world's default names

    names, humans = drone_names(n), human_names(n)
    ports = _free_udp_ports(n, args.mavlink_port)
    keys = {d: Keys(args.site, d) for d in names}
    log_dir = Path(args.log_dir or tempfile.mkdtemp(prefix="asfm-demo-"))
    log_dir.mkdir(parents=True, exist_ok=True)
    site = None
    if args.secure:  # every session a client of the site router, each with its own identity
        site = drones_site(log_dir / "site", args.site, names, endpoint)
        args.zenoh_config = str(site / "operator.json5")
        client = site / "mocap.json5"  # the world publishes the mocap as the site's bridge
        zenoh_files = {d: site / f"{daemon_name(d)}.json5" for d in names}
    else:  # the first daemon listens, everyone else is its client
        client = log_dir / "zenoh-client.json5"
        client.write_text(client_config(endpoint))
        zenoh_files = {d: client if k else None for k, d in enumerate(names)}
    configs = {}
    for d, h, p in zip(names, humans, ports, strict=True):
        configs[d] = log_dir / f"{d}.toml"
        configs[d].write_text(daemon_config(args.site, d, h, names, p, endpoint, zenoh_files[d]))
    instance = secrets.token_hex(6)
    kids = one._Children(log_dir, instance)
    if not quiet:
        print(f"asfm demo: {n} drones ({', '.join(names)}), scenario {args.scenario}, simulated "
              f"{args.autopilot}, {args.duration:g} s; logs in {log_dir}", flush=True)
    recs = {d: DroneRecorder(d, h) for d, h in zip(names, humans, strict=True)}
    pairs = DronePairs(names)
    started = time.monotonic()
    report: dict | None = None
    land_requested: dict[str, float | None] = dict.fromkeys(names)
    pids: dict[str, int] = {}

    def spawn_daemon(d: str) -> None:
        argv = ["run", "--config", str(configs[d]), "--vehicle-model", args.autopilot]
        p = kids.spawn(f"daemon of {d}", argv, f"daemon-{d}.log")
        pids[d] = p.pid

    if site is not None:
        say(f"starting the site router on {endpoint} (site {site}: mutual TLS, a password and an "
            "identity per member, access control)")
        kids.spawn("site router", ["site", "router", "--zenoh-config", str(site / "router.json5")],
                   "router.log")
        port = int(endpoint.rsplit(":", 1)[1])
        one._wait(lambda: not one.port_is_free(port), one.START_TIMEOUT_S, kids,
                  f"the site router to listen on {endpoint}")
        first = names
    else:
        first = names[:1]
    for d in first:
        say(f"starting the daemon of {d} " + (f"as {daemon_name(d)}" if site else f"on {endpoint}")
            + f" (MAVLink udp 127.0.0.1:{ports[names.index(d)]})")
        spawn_daemon(d)
    try:
        try:
            session = connect(args, wait_s=one.START_TIMEOUT_S, what="asfm demo", role="client")
        except CliError:
            kids.check()
            raise
        with session:
            subs = []
            for d in names:
                subs.append(session.declare_subscriber(keys[d].telemetry, recs[d].on_tel))
                subs.append(session.declare_subscriber(keys[d].events, recs[d].on_evt))

            def on_mocap(s) -> None:
                for r in recs.values():
                    r.on_mocap(s)
                if pairs.scoring:
                    try:
                        pairs.on_frame(decode(MocapFrame, s.payload.to_bytes()))
                    except SchemaError:
                        pass

            subs.append(session.declare_subscriber(keys[names[0]].mocap, on_mocap))
            own = one.OwnDaemons(session, instance, kids, endpoint, log_dir)

            def ours(d: str):
                return own.status(keys[d])

            def answered(d: str) -> None:
                own.answered(keys[d], f"the daemon of {d} to answer", f" for {d}")

            answered(names[0])
            for d, p in zip(names[len(first):], ports[len(first):], strict=True):
                say(f"starting the daemon of {d} (a client of the first; MAVLink udp 127.0.0.1:{p})")
                spawn_daemon(d)
            for d, p in zip(names, ports, strict=True):
                answered(d)
                one._wait(lambda p=p: not one.port_is_free(p, socket.SOCK_DGRAM), one.START_TIMEOUT_S, kids,
                          f"the daemon of {d} to open MAVLink udp 127.0.0.1:{p}")
            watch = f"--zenoh-config {site / 'viewer.json5'}" if site else f"--zenoh-endpoint {endpoint}"
            say(f"daemons up ({', '.join(f'{d} pid {pids[d]}' for d in names)}); watch them live: "
                f"asfm watch --all {watch}")
            if args.record:
                from .record_cmd import start_recorder

                start_recorder(kids, args, endpoint, one._wait)
                say(f"recording into {args.record}")
            say(f"starting the world: scenario {args.scenario}, {n} simulated {args.autopilot}")
            world = world_argv(args, endpoint, names, ports, client)
            if args.mocap == "natnet":
                from .mocap_cmd import demo_natnet

                world += demo_natnet(args, kids, endpoint, log_dir, humans=humans, drones=names,
                                     zenoh_config=client)
                say("mocap through NatNet: world -> NatNet UDP -> asfm mocap natnet -> Zenoh")
            kids.spawn("simulated world", world, "world.log")
            say("waiting for every vehicle's heartbeat and the mocap of every human and drone")
            seen: set[str] = set()

            def ready() -> bool:
                for d in names:
                    if d in seen:
                        continue
                    st = ours(d)
                    if st is None or not (st.vehicle_connected and st.human_seen and st.drone_seen):
                        return False
                    seen.add(d)
                    say(f"{d}: vehicle heartbeat, its human and itself seen")
                return True

            one._wait(ready, one.READY_TIMEOUT_S, kids,
                      "every vehicle link and the mocap of humans and drones")
            t_request = time.monotonic()
            land_at = t_request + max(args.duration - one.LAND_BEFORE_END_S, 5.0)

            def command(d: str, verb: str):
                own.confirmed(keys[d], verb, f" for {d}")
                return send_control(session, keys[d], verb, operator="operator" if site else "cli")

            pairs.scoring = True
            for d in names:
                say(f"{d}: take-off requested")
                one._wait(lambda d=d: command(d, "takeoff").ok, 10.0, kids, f"{d}'s take-off accepted")
            _fly(names, recs, kids, command, say, land_at, land_requested, log_dir, quiet, t_start)
            ended = time.monotonic()
            pairs.scoring = False
            del subs
    finally:
        rcs = kids.stop_all()
    report = drones_report(recs, pairs, started, ended, t0=t_start, land_requested=land_requested,
                           follow_window_s=round(land_at - t_request, 2),
                           daemon_exit={d: rcs.get(f"daemon of {d}", 0) for d in names})
    report["log_dir"] = str(log_dir)
    report["scenario"], report["autopilot"] = args.scenario, args.autopilot
    lines = [f"{d}  {verdict_line(r, (r['verdict'] == 'PASS', r['verdict_reasons']))}"
             for d, r in report["drones"].items()]
    lines.append(drones_line(report))
    if args.report:
        Path(args.report).write_text(json.dumps(report, indent=2) + "\n")
        if not quiet:
            print(f"report written to {args.report}")
    print("\n".join(lines), flush=True)
    return 0 if report["verdict"] == "PASS" else 1


def _fly(names, recs, kids, command, say, land_at: float, land_requested: dict, log_dir: Path,
         quiet: bool, t_start: float) -> None:
    """Every drone from take-off to LANDED: the phase lines, the land requests at ``land_at``
    (monotonic), a summary line per drone every 5 s; returns once every drone is LANDED (for a
    second, as the one-drone demo waits for its event) or landed before it was asked."""
    from .watch_cmd import summary_line

    words = {"TAKEOFF": "taking off", "FOLLOW": "following its human", "LANDING": "landing",
             "LANDED": "landed", "HOLD": "holding"}
    n_tr = dict.fromkeys(names, 0)
    landing = dict.fromkeys(names, False)
    done: dict[str, float | None] = dict.fromkeys(names)  # when it was seen LANDED (or landed early)
    early: set[str] = set()
    last_show = time.monotonic()
    while True:
        now = time.monotonic()
        kids.check()
        for d in names:
            for tr in recs[d].transitions_since(n_tr[d]):
                n_tr[d] += 1
                say(f"{d}: {words.get(tr.to_state, tr.to_state)} ({tr.from_state} -> {tr.to_state}"
                    + (f": {tr.reason}" if tr.reason else "") + ")")
                if tr.to_state == "LANDED" and not landing[d] and d not in early:
                    early.add(d)
                    say(f"{d}: landed before the demo asked: nothing left for it to fly")
                    done[d] = now - 1.0
            t = recs[d].latest()
            if not landing[d] and d not in early and now >= land_at:
                say(f"{d}: land requested")
                land_requested[d] = time.monotonic()
                landing[d] = command(d, "land").ok
            if t is not None and t.state == "LANDED" and (landing[d] or d in early):
                done[d] = done[d] or now
        if all(v is not None and now - v >= 1.0 for v in done.values()):
            return
        if now > land_at + 30.0:
            left = [d for d in names if done[d] is None]
            raise CliError(f"not landed 30 s after the land request: {', '.join(left)}; logs in {log_dir}")
        if not quiet and now - last_show >= 5.0:
            last_show = now
            for d in names:
                t = recs[d].latest()
                if t is not None:
                    print(f"[{now - t_start:5.1f}s]   {d}: " + summary_line(t), flush=True)
        time.sleep(0.05)
