"""``asfm sim world``: the simulated world on its own (crowd + mocap feed + MAVLink vehicle)."""

from __future__ import annotations

import logging

from asfm.schemas import defaults

from .common import CliError, add_key_args, mocap_source_name

log = logging.getLogger("asfm.sim")


def register(sub) -> None:
    p = sub.add_parser("sim", help="the simulated world (what the demo starts)",
                       epilog="examples:\n  asfm sim world --scenario plaza    (with asfm run)\n")
    s = p.add_subparsers(dest="sim_command", metavar="PART", required=True)
    w = s.add_parser("world", help="crowd and human publishing mocap over Zenoh + a simulated vehicle",
                     description="A social-force crowd and the accompanied human publish mocap frames to the "
                     "daemon's Zenoh endpoint; a simulated PX4 or ArduCopter speaks MAVLink to its port.",
                     epilog="""examples:
  asfm run &  asfm sim world                       the demo's two processes by hand (default ports)
  asfm sim world --scenario crowd --autopilot ardupilot --duration 120
  asfm sim world --scenario plaza --drones 3       drone1..3 on UDP 14550..14552, humans human1..3
""")
    w.add_argument("--scenario", default="promenade", metavar="NAME|FILE",
                   help="shipped scenario (promenade, plaza, crowd, empty) or a TOML file")
    w.add_argument("--autopilot", choices=["px4", "ardupilot"], default="px4", help="simulated autopilot")
    w.add_argument("--mavlink-url", action="append", default=None, metavar="URL",
                   help=f"where the daemon listens (default {defaults.SIM_MAVLINK_URL}); with --drones N: "
                   "once (drone k, counted from 0, on its port + k) or N times, one per drone in order")
    w.add_argument("--drones", type=int, default=None, metavar="N",
                   help="simulated vehicles, each with its accompanied human (default 1, or as many as "
                   "--drone-names); N > 1 needs a scenario with routes for N (random waypoints, crossing, "
                   "or one looped route the humans share, spaced evenly along it)")
    w.add_argument("--drone-names", default=None, metavar="A,B,...",
                   help="the drones' names (key chunks and mocap bodies) with --drones N > 1 (default "
                   "drone1..droneN); drone k's human is the body human<k> (human1, human2, ...)")
    w.add_argument("--vehicle", default="sim", metavar="sim|none|URL",
                   help="sim: the simulated vehicle on --mavlink-url; URL: a real vehicle (SITL) whose own "
                        "pose is read over MAVLink (e.g. tcp:127.0.0.1:5762) and published as the drone; "
                        "none: no vehicle, the drone is where the daemon's telemetry says (see "
                        "deploy/AUTOPILOT.md)")
    w.add_argument("--rate", type=float, default=120.0, help="mocap frame rate [Hz]")
    w.add_argument("--fault", action="append", default=[], metavar="KIND@START[+DURATION]",
                   help="inject a mocap fault, timed from when the world starts walking "
                        "(e.g. drone_missing@10+0.3, seq_reset@12; kinds: asfm.sim.faults); repeatable")
    w.add_argument("--noise", type=float, default=0.002, help="mocap position noise σ [m]")
    w.add_argument("--duration", type=float, default=0.0, help="seconds to run (0 = until stopped)")
    w.add_argument("--start-height", type=float, default=0.0,
                   help="people wait until the drone (every drone) is this high [m] (0 = walk from the "
                   "start)")
    w.add_argument("--wait-for-follow", action="store_true",
                   help="people wait until the daemon's (every drone's) telemetry reports FOLLOW (what the "
                   "demo uses)")
    w.add_argument("--zenoh-endpoint", default=None, metavar="EP",
                   help="the daemon's Zenoh endpoint "
                   f"(default: ASFM_ZENOH_ENDPOINT or {defaults.ZENOH_ENDPOINT})")
    w.add_argument("--zenoh-config", default=None, metavar="FILE", help="full Zenoh JSON5 config file")
    add_key_args(w, drone_help="drone key chunk and the drone's mocap body name")
    w.add_argument("--mocap", choices=["zenoh", "natnet"], default="zenoh",
                   help="zenoh: publish MocapFrames; natnet: act as OptiTrack Motive (NatNet unicast, "
                        "Y-up) for asfm mocap natnet")
    w.add_argument("--natnet-port", type=int, default=1510, help="NatNet command port on 127.0.0.1")
    w.add_argument("--natnet-version", default="4.1", choices=["3.0", "3.1", "4.0", "4.1", "4.2"],
                   help="NatNet bitstream version")
    w.add_argument("--natnet-body-map", default=None, metavar="FILE",
                   help="write the body map of this world (for asfm mocap natnet --body-map) here")
    w.add_argument("--log-level", default="INFO", type=str.upper,
                   choices=["DEBUG", "INFO", "WARNING", "ERROR"], help="log level")
    w.set_defaults(func=_world)
    c = s.add_parser("scenario", help="check a scenario file, or print every scenario key (--reference)",
                     epilog="examples:\n  asfm sim scenario my_scene.toml\n  asfm sim scenario --reference\n")
    c.add_argument("scenario", nargs="?", metavar="NAME|FILE", help="shipped scenario or TOML file to check")
    c.add_argument("--reference", action="store_true",
                   help="print the scenario keys (type, unit, default, range) as Markdown")
    c.set_defaults(func=_scenario)


def _scenario(args) -> int:
    from asfm.sim.scenario import reference_markdown

    from .scenario_arg import scenario_from_arg

    if args.reference:
        print(reference_markdown(), end="")
        return 0
    if args.scenario is None:
        raise CliError("asfm sim scenario: name a scenario to check, or pass --reference")
    s = scenario_from_arg(args.scenario)
    print(f"{s.name}: ok (area {s.area_m2:g} m², pedestrians {s.pedestrians}, cylinders {len(s.cylinders)}, "
          f"boxes {len(s.boxes)}, {s.duration_s:g} s)")
    return 0


def _world(args) -> int:
    import signal
    import threading

    from asfm.schemas import Keys

    from .common import connect, setup_logging, wait_until_stopped

    setup_logging(args.log_level)
    from .scenario_arg import scenario_from_arg

    scenario = scenario_from_arg(args.scenario)
    from asfm.sim.feed import MocapFeed

    if not args.rate > 0:
        raise CliError(f"--rate must be > 0, got {args.rate}")
    from asfm.sim.faults import Fault, FaultError

    try:
        faults = [Fault.parse(f) for f in args.fault]
    except FaultError as exc:
        raise CliError(str(exc)) from None
    drones = drone_plan(args)
    if drones is not None:
        return _world_drones(args, scenario, faults, *drones)
    start = scenario.drone_start or (0.0, 0.0, 0.0)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    natnet, sink = _natnet(args, scenario, "human", args.drone)
    home = (start[0], start[1], 0.0)
    try:
        with _drone_source(args, home) as veh:
            with connect(args, wait_s=10.0, what="asfm sim world") as session:
                if args.vehicle == "none":
                    from asfm.sim.external_vehicle import TelemetryDroneSource

                    veh = TelemetryDroneSource(session, Keys(args.site, args.drone))
                feed = MocapFeed(scenario, session, Keys(args.site, args.drone), veh, rate_hz=args.rate,
                                 noise_m=args.noise, drone_name=args.drone,
                                 start_height_m=args.start_height,
                                 wait_for_follow=args.wait_for_follow, faults=faults, sink=sink,
                                 source=mocap_source_name(args, "sim")).start()
                wait_until_stopped(stop, args.duration)
                feed.stop()
    finally:
        if natnet is not None:
            natnet.close()
    return 0


def drone_names(n: int) -> list[str]:
    """The default names of ``n`` simulated drones: drone1 … drone<n>."""
    return [f"drone{k + 1}" for k in range(n)]


def human_names(n: int) -> list[str]:
    """The mocap bodies of the ``n`` drones' accompanied humans, in the drones' order: human1 …"""
    return [f"human{k + 1}" for k in range(n)]


def mavlink_urls(urls: list[str] | None, n: int) -> list[str]:
    """One MAVLink URL per drone: ``urls`` given n times as they are, or once (default
    ``defaults.SIM_MAVLINK_URL``) with drone k on its port + k (port 0, a free one, stays 0)."""
    urls = list(urls or [defaults.SIM_MAVLINK_URL])
    if len(urls) == n:
        return urls
    if len(urls) != 1:
        raise CliError(f"--mavlink-url: given {len(urls)} times for {n} drone{'s' if n > 1 else ''}: give it "
                       f"once (drone k on its port + k) or {n} times")
    head, sep, port = urls[0].rpartition(":")
    if not sep or not port.isdigit():
        raise CliError(f"--mavlink-url {urls[0]}: with --drones {n} it needs a port (SCHEME:HOST:PORT) to "
                       "count from, or give it once per drone")
    base = int(port)
    if base and base + n - 1 > 65535:
        raise CliError(f"--mavlink-url {urls[0]}: ports {base}..{base + n - 1} pass 65535")
    return [f"{head}:{base + k if base else 0}" for k in range(n)]


def drone_plan(args) -> tuple[list[str], list[str], list[str]] | None:
    """(drone names, human names, MAVLink URLs) of a world of several drones, None for one drone
    (today's world: ``--drone``, ``human``, one ``--mavlink-url``); CliError on a bad combination."""
    from asfm.schemas import Keys

    names = None
    if args.drone_names is not None:
        names = [n.strip() for n in args.drone_names.split(",")]
        for n in names:
            try:
                Keys(drone=n)
            except ValueError as exc:
                raise CliError(f"--drone-names: {n!r}: {exc}") from None
        if len(set(names)) != len(names):
            raise CliError(f"--drone-names: a name is given twice ({args.drone_names})")
    n = args.drones if args.drones is not None else (len(names) if names else 1)
    if n < 1:
        raise CliError(f"--drones must be >= 1, got {n}")
    if names is not None and len(names) != n:
        raise CliError(f"--drone-names: {len(names)} names for --drones {n}")
    if n == 1 and names is None:
        if args.mavlink_url is not None and len(args.mavlink_url) > 1:
            raise CliError("--mavlink-url: given more than once for one drone")
        return None
    if args.drone != defaults.DRONE:
        raise CliError("--drone names one drone: with several, name them with --drone-names")
    if args.vehicle != "sim":
        raise CliError(f"--vehicle {args.vehicle}: several drones are simulated vehicles only "
                       "(--vehicle sim)")
    names = names or drone_names(n)
    return names, human_names(n), mavlink_urls(args.mavlink_url, n)


def _natnet(args, scenario, humans, drones):
    """``--mocap natnet``: the simulated Motive (NatNet server on 127.0.0.1:``--natnet-port``) and
    the feed's sink into it, and the body map written if asked; (None, None) with Zenoh."""
    if args.mocap != "natnet":
        return None, None
    from pathlib import Path

    from asfm.sim.natnet_feed import NatNetFeedSink, NatNetServer, body_map_toml

    if args.natnet_body_map:
        Path(args.natnet_body_map).write_text(body_map_toml(scenario, human=humans, drone=drones))
    try:
        natnet = NatNetServer("127.0.0.1", args.natnet_port,
                              version=tuple(int(v) for v in args.natnet_version.split("."))).start()
    except OSError as exc:
        raise CliError(f"NatNet command port 127.0.0.1:{args.natnet_port}: "
                       f"{exc.strerror or exc}") from None
    return natnet, NatNetFeedSink(natnet)


def _world_drones(args, scenario, faults, names: list[str], humans: list[str], urls: list[str]) -> int:
    """``asfm sim world --drones N``: N simulated vehicles on their own MAVLink URLs, each on its
    human's post (1.2 m beside them, on the floor), one mocap feed publishing all of them."""
    import contextlib
    import signal
    import threading

    from asfm.schemas import Keys
    from asfm.sim.feed import MocapFeed
    from asfm.sim.vehicle import SimVehicle
    from asfm.sim.world import World

    from .common import connect, wait_until_stopped

    try:
        world = World(scenario, experiments=1, drone="external", dt_s=1.0 / args.rate, drones=len(names),
                      shared_route=True)
    except ValueError as exc:
        raise CliError(f"--drones {len(names)}: {exc}") from None
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    homes = [(float(p[0]), float(p[1]), 0.0) for p in world.drone_pos]  # on the floor under their posts
    with contextlib.ExitStack() as stack:
        natnet, sink = _natnet(args, scenario, humans, names)
        if natnet is not None:
            stack.callback(natnet.close)
        vehicles = [stack.enter_context(SimVehicle(url, autopilot=args.autopilot, home_enu=home,
                                                   system_id=k + 1, seed=scenario.seed + k))
                    for k, (url, home) in enumerate(zip(urls, homes, strict=True))]
        session = stack.enter_context(connect(args, wait_s=10.0, what="asfm sim world"))
        feed = MocapFeed(scenario, session, Keys(args.site, names[0]), vehicles, rate_hz=args.rate,
                         noise_m=args.noise, drone_name=names, human_name=humans,
                         start_height_m=args.start_height, wait_for_follow=args.wait_for_follow,
                         faults=faults, sink=sink, source=mocap_source_name(args, "sim"), world=world).start()
        for d, u, h, (x, y, _) in zip(names, urls, humans, homes, strict=True):
            log.info("%s: MAVLink %s, accompanies %s, home (%.2f, %.2f)", d, u, h, x, y)
        wait_until_stopped(stop, args.duration)
        feed.stop()
    return 0


def _drone_source(args, home):
    """The world's drone: the simulated vehicle, a real one over MAVLink, or none (a null context)."""
    import contextlib

    if args.vehicle == "sim":
        from asfm.sim.vehicle import SimVehicle

        url = args.mavlink_url[0] if args.mavlink_url else defaults.SIM_MAVLINK_URL
        return SimVehicle(url, autopilot=args.autopilot, home_enu=home)
    if args.vehicle == "none":
        return contextlib.nullcontext()
    from asfm.drivers.mavlink.vehicle import LocalFrame
    from asfm.sim.external_vehicle import MavlinkDroneSource

    try:  # the vehicle's local origin (its home) is the scenario's drone start
        return MavlinkDroneSource(args.vehicle, frame=LocalFrame(origin_enu=home))
    except ValueError as exc:
        raise CliError(f"--vehicle {args.vehicle}: {exc}") from None
