"""``asfm foxglove``: serve a site's live traffic to Foxglove (WebSocket, foxglove-sdk).

A Zenoh *client* of the daemon's endpoint (it sees the mocap feed and every daemon's
telemetry) feeding :class:`asfm.drivers.foxglove_view.FoxgloveView`. Zenoh callbacks only
queue; one thread builds the scene. Connect Foxglove to ``ws://HOST:PORT`` and import
``deploy/foxglove-layout.json`` (drone1's; ``--write-layout`` writes one for the drones named).

Every drone of the site is named up front (``--drones``, or a daemon's ``--config``: its
``[drones] names``) because foxglove-sdk advertises a channel created while a client is
connected too late for that client's subscribe (:class:`asfm.drivers.foxglove_view.FoxgloveView`):
a drone first heard later gets its plot channels all the same, and a line on stderr says a
connected client may need to reconnect to plot it. Clients offering ``foxglove.sdk.v1`` (Foxglove) and those
offering only ``foxglove.websocket.v1`` (Lichtblick, Foxglove Studio) are both served
(:class:`asfm.drivers.foxglove_view.SubprotocolFront`).
"""

from __future__ import annotations

import signal
import sys
import threading
from pathlib import Path

from asfm.drivers.mcap_io import message_type_for_key
from asfm.schemas import MocapFrame, Telemetry, decode, defaults

from .common import CliError, add_zenoh_args, connect
from .record_cmd import Collector


def register(sub) -> None:
    p = sub.add_parser("foxglove", help="serve the live 3D scene of forces and plot channels to Foxglove")
    p.epilog = "examples:\n" + "".join(f"  {x}\n" for x in (
        'asfm foxglove',
        f'asfm foxglove --port 8765 --zenoh-endpoint {defaults.ZENOH_ENDPOINT}',
        f'asfm foxglove --write-layout deploy/foxglove-layout.json --drone {defaults.DRONE}',
        'asfm foxglove --drones drone1,drone2,drone3              # a site with three drones',
        'asfm foxglove --config /etc/asfm/drone1.toml            # that daemon\'s site, drones and limits',
        'asfm foxglove --drones drone1,drone2 --write-layout site-layout.json   # a tab per drone',
    ))
    p.add_argument("--host", default="127.0.0.1", help="address the WebSocket server binds")
    p.add_argument("--port", type=int, default=8765, help="WebSocket port (0 = any free port)")
    p.add_argument("--scene-rate-hz", type=float, default=20.0,
                   help="3D scene updates per second, on fixed deadlines (late ones skipped) [Hz]")
    p.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0 = never)")
    p.add_argument("--wait-s", type=float, default=10.0,
                   help="keep trying to reach the endpoint this long [s]")
    p.add_argument("--write-layout", default=None, metavar="FILE.json",
                   help="write the Foxglove layout for the drones (--drone, --drones or --config) and exit: "
                   "the 3D scene and one drone's plots, or a tab of plots per drone "
                   "(deploy/foxglove-layout.json is drone1's)")
    p.add_argument("--drones", default=None, metavar="A,B,...",
                   help="every drone of the site, comma-separated: their plot channels exist before a client "
                   "connects (default: --drone alone)")
    p.add_argument("--config", default=None, metavar="FILE.toml",
                   help="a daemon's config: its site, its [drones] names (its drone alone if empty) and its "
                   "separation floor and speed limits for the plots; its [zenoh] is not used (connect with "
                   "--zenoh-endpoint/--zenoh-config as a viewer)")
    add_zenoh_args(p)
    p.set_defaults(func=_foxglove)


def site_drones(args):
    """(site, the site's drones in the order given, the controller parameters the plots show)
    from ``--config``, ``--drones`` or ``--drone``; a name that is no key chunk, a drone named
    twice or flags that disagree: CliError."""
    from asfm.daemon.model.params import ControllerParams
    from asfm.schemas import Keys

    site, params = args.site, ControllerParams()
    if args.config is not None:
        from asfm.daemon.config import ConfigError, load_config

        if args.drones is not None:
            raise CliError("--drones or --config, not both: the config's [drones] names are the site's "
                           "drones")
        try:
            cfg = load_config(args.config)
        except ConfigError as exc:
            raise CliError(f"config: {exc}") from None
        if args.site not in (defaults.SITE, cfg.site):
            raise CliError(f"--site {args.site} but {args.config} flies on site {cfg.site!r}")
        site, params = cfg.site, cfg.model
        drones = list(cfg.drones.names) or [cfg.drone]
    elif args.drones is not None:
        drones = [d.strip() for d in args.drones.split(",")]
    else:
        drones = [args.drone]
    try:
        Keys(site)
    except ValueError as exc:
        raise CliError(f"--site: {exc}") from None
    where = args.config or ("--drones" if args.drones is not None else "--drone")
    for d in drones:
        try:
            Keys(site, d)
        except ValueError as exc:
            raise CliError(f"{where}: {exc}") from None
    twice = next((d for k, d in enumerate(drones) if d in drones[:k]), None)
    if twice is not None:
        raise CliError(f"drone {twice!r} is named twice")
    if args.drone != defaults.DRONE and args.drone not in drones:
        raise CliError(f"--drone {args.drone} is not one of the site's drones ({', '.join(drones)})")
    return site, drones, params


def _foxglove(args) -> int:
    from asfm.drivers.foxglove_view import FoxgloveView
    from asfm.schemas import Keys

    site, drones, m = site_drones(args)
    if args.write_layout:
        from asfm.drivers.foxglove_view import layout_json

        try:
            Path(args.write_layout).write_text(layout_json(drones))
        except OSError as exc:
            raise CliError(f"cannot write {args.write_layout}: {exc.strerror or exc}") from None
        print(args.write_layout)
        return 0
    if not 0 <= args.port <= 65535:
        raise CliError(f"--port must be 0–65535, got {args.port}")
    keys = Keys(site, drones[0])
    view = FoxgloveView(scene_rate_hz=args.scene_rate_hz, personal_space_m=m.guards.separation_floor_m,
                        person_height_m=m.person_height_m, max_speed_h_mps=m.shaping.max_speed_h_mps,
                        max_speed_v_mps=m.shaping.max_speed_v_mps, drones=tuple(drones))
    named = set(drones)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    col = Collector()
    with connect(args, wait_s=args.wait_s, what="asfm foxglove", role="client") as session:
        subs = [session.declare_subscriber(keys.mocap, col.on_sample),
                session.declare_subscriber(keys.all_drones_telemetry, col.on_sample)]
        try:
            view.serve(args.host, args.port)
        except Exception as exc:
            raise CliError(f"cannot serve Foxglove on {args.host}:{args.port}: {exc}") from None
        print(f"asfm foxglove: ws://{args.host}:{view.port} (site {keys.site}, drones {', '.join(drones)}); "
              "Ctrl-C stops", file=sys.stderr, flush=True)

        def handle(key: str, data: bytes) -> None:
            cls = message_type_for_key(key)
            if cls is MocapFrame:
                view.on_frame(decode(MocapFrame, data))
            elif cls is Telemetry:
                drone = keys.telemetry_drone(key)
                if drone is None:
                    return
                tel = decode(Telemetry, data)
                if drone not in named:
                    named.add(drone)
                    print(f"asfm foxglove: telemetry of drone {drone!r}, not named up front "
                          "(--drones/--config): its plot channels are new; a client already connected may "
                          "need to reconnect to plot them", file=sys.stderr, flush=True)
                view.on_telemetry(drone, tel)

        try:
            col.drain(stop, args.duration, handle, "asfm foxglove")
        finally:
            for s in subs:
                s.undeclare()
            view.close()
    return 0
