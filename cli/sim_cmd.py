"""``asfm sim world``: the simulated world on its own (crowd + mocap feed + MAVLink vehicle)."""

from __future__ import annotations

from .main import CliError


def register(sub) -> None:
    p = sub.add_parser("sim", help="the simulated world (what the demo starts)")
    s = p.add_subparsers(dest="sim_command", metavar="PART", required=True)
    w = s.add_parser("world", help="crowd and human publishing mocap over Zenoh + a simulated vehicle")
    w.add_argument("--scenario", default="promenade", help="scenario name or TOML file")
    w.add_argument("--autopilot", choices=["px4", "ardupilot"], default="px4")
    w.add_argument("--mavlink-url", default="udpout:127.0.0.1:14540", help="where the daemon listens")
    w.add_argument("--rate", type=float, default=120.0, help="mocap frame rate [Hz]")
    w.add_argument("--noise", type=float, default=0.002, help="mocap position noise σ [m]")
    w.add_argument("--duration", type=float, default=0.0, help="seconds to run (0 = until stopped)")
    w.add_argument("--start-height", type=float, default=0.0,
                   help="people wait until the drone is this high [m] (0 = walk from the start)")
    w.add_argument("--wait-for-follow", action="store_true",
                   help="people wait until the daemon's telemetry reports FOLLOW (what the demo uses)")
    w.add_argument("--zenoh-endpoint", default=None, metavar="EP")
    w.add_argument("--zenoh-config", default=None, metavar="FILE")
    w.add_argument("--site", default="lab")
    w.add_argument("--drone", default="drone1")
    w.add_argument("--log-level", default="INFO")
    w.set_defaults(func=_world)


def _world(args) -> int:
    import signal
    import threading

    from asfm.schemas import Keys

    from .common import connect, setup_logging

    setup_logging(args.log_level)
    from .scenario_arg import scenario_from_arg

    scenario = scenario_from_arg(args.scenario)
    from asfm.sim.feed import MocapFeed
    from asfm.sim.vehicle import SimVehicle

    if not args.rate > 0:
        raise CliError(f"--rate must be > 0, got {args.rate}")
    start = scenario.drone_start or (0.0, 0.0, 0.0)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with SimVehicle(args.mavlink_url, autopilot=args.autopilot, home_enu=(start[0], start[1], 0.0)) as veh:
        with connect(args, wait_s=10.0, what="asfm sim world") as session:
            feed = MocapFeed(scenario, session, Keys(args.site, args.drone), veh, rate_hz=args.rate,
                             noise_m=args.noise, drone_name=args.drone,
                             start_height_m=args.start_height,
                             wait_for_follow=args.wait_for_follow).start()
            stop.wait(args.duration if args.duration > 0 else None)
            feed.stop()
    return 0
