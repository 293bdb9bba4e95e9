"""``asfm site init DIR``: a hardened site (CA, certificates, credentials, every role's Zenoh
config); ``asfm site router``: a Zenoh router for members on other machines."""

from __future__ import annotations

from asfm.schemas import defaults

from .common import CliError

# deploy/zenoh/secure/ is exactly `asfm site init deploy/zenoh/secure --template` with these
# (tests/test_security.py checks it): a ground station on the LAN and a router for other machines.
CLOSE_TIMEOUT_S = 5.0  # asfm site router: longest wait for its Zenoh session to close on SIGTERM
SHIPPED_TEMPLATE_ARGS = (
    "--install-dir", "/etc/asfm/site",
    "--daemon-endpoint", f"tls/groundstation.local:{defaults.ZENOH_PORT}",
    "--daemon-listen", f"tls/0.0.0.0:{defaults.ZENOH_PORT}",
    "--router-endpoint", "tls/router.local:7451", "--router-listen", "tls/0.0.0.0:7451",
)


def register(sub) -> None:
    p = sub.add_parser("site", help="hardened sites: certificates, credentials, access control, router")
    s = p.add_subparsers(dest="site_command", metavar="PART", required=True)
    i = s.add_parser(
        "init", help="generate a site: CA, per-member certificates and keys, credentials, Zenoh configs",
        description="Generate everything a hardened site needs into DIR: a CA, a certificate and key per "
        "member (daemon, operators, viewers, mocap bridges, optional router), the daemon's credentials "
        "file and every member's Zenoh config (mutual TLS + user/password, access control held by the "
        "daemon). Keys, credentials and configs with a password are created mode 0600, DIR 0700. "
        "DIR must be new, or empty and yours; no folder above it may be writable by others (unless "
        "sticky, like /tmp) or owned by anyone but you or root; no file is written through a link. "
        "Several --drone: one daemon identity per drone (daemon-NAME), each allowed to publish and "
        "serve only its own drone's keys; every session, daemons included, connects to the site "
        "router (router.json5), which holds the access control; no daemon listens.",
        epilog="""examples:
  asfm site init site/                                    # everything on this machine, loopback TLS
  asfm site init /etc/asfm/site --daemon-endpoint tls/gs.local:7450 --daemon-listen tls/0.0.0.0:7450 \\
      --host gs.local --host 192.168.1.10 --operator alice --operator bob --viewer wall --mocap optitrack
  asfm site init site/ --router-endpoint tls/router.local:7451 --router-host router.local
  asfm site init site/ --drone drone1 --drone drone2 --operator alice   # two drones, the router as hub

then:  asfm run --zenoh-config DIR/daemon.json5
       asfm ctl status --zenoh-config DIR/alice.json5     (operator alice: commands as alice)
       asfm watch --zenoh-config DIR/wall.json5           (viewer)
several drones:
       asfm site router --zenoh-config DIR/router.json5   (first: every session connects to it)
       asfm run --config drone1.toml --zenoh-config DIR/daemon-drone1.json5   (one per drone)
       asfm ctl status --drone drone2 --zenoh-config DIR/alice.json5
""")
    i.add_argument("dir", metavar="DIR", help="folder to create the site in (new, or empty and yours)")
    i.add_argument("--site", default=defaults.SITE, help="site key chunk")
    i.add_argument("--drone", action="append", default=[], metavar="NAME",
                   help=f"a drone of the site (repeatable, default {defaults.DRONE}); several: a daemon "
                   "identity per drone, daemon-NAME, and the router as the site's hub")
    i.add_argument("--daemon-endpoint", default=None, metavar="EP",
                   help=f"where sessions reach the daemon (default tls/127.0.0.1:{defaults.ZENOH_PORT}; "
                   "one drone only)")
    i.add_argument("--daemon-listen", default="", metavar="EP",
                   help="what the daemon listens on, if not --daemon-endpoint "
                   f"(e.g. tls/0.0.0.0:{defaults.ZENOH_PORT}; one drone only)")
    i.add_argument("--host", action="append", default=[], metavar="NAME",
                   help="a name or address the daemon (several drones: the router) is reached by, for its "
                   "certificate (repeatable; localhost and 127.0.0.1 are always included)")
    i.add_argument("--operator", action="append", default=[], metavar="NAME",
                   help="an operator (repeatable; default one named 'operator')")
    i.add_argument("--viewer", action="append", default=[], metavar="NAME",
                   help="a viewer (repeatable; default one named 'viewer')")
    i.add_argument("--mocap", action="append", default=[], metavar="NAME",
                   help="a mocap bridge (repeatable; default one named 'mocap')")
    i.add_argument("--router-endpoint", default="", metavar="EP",
                   help="also a router for members on other machines, reached here (tls/HOST:PORT); several "
                   f"drones: where every session reaches it (default tls/127.0.0.1:{defaults.ZENOH_PORT})")
    i.add_argument("--router-listen", default="", metavar="EP",
                   help="what the router listens on, if not that")
    i.add_argument("--router-host", action="append", default=[], metavar="NAME",
                   help="a name or address the router is reached by (repeatable)")
    i.add_argument("--install-dir", default="", metavar="PATH",
                   help="where DIR will be installed (the paths the configs use; default DIR itself)")
    i.add_argument("--template", action="store_true",
                   help="configs only, placeholder passwords, no keys (how deploy/zenoh/secure/ is made)")
    i.set_defaults(func=_init)

    r = s.add_parser("router", help="run a Zenoh router with a site's router.json5 (what zenohd -c would do)",
                     description="Open one Zenoh session in router mode with the given config and keep it "
                     "open until SIGINT/SIGTERM: the hub that members on other machines connect to (on a "
                     "site with several drones, every session, the daemons included; start it first). "
                     "What its access control refuses is logged with the peer's identity. "
                     "zenohd with the same file does the same job (it is not on PyPI). Under systemd: "
                     "deploy/asfm-router.service (it reports ready once it listens).")
    r.epilog = "examples:\n" + "".join(f"  {x}\n" for x in (
        'asfm site router site/router.json5',
    ))
    r.add_argument("--zenoh-config", required=True, metavar="FILE", help="the site's router.json5")
    r.add_argument("--duration", type=float, default=0.0, help="seconds to run (0 = until stopped)")
    r.set_defaults(func=_router)


def _write(args, write, header: str):
    """Run ``write()`` (a site writer) → its plan, or None after the template's one line; a refusal
    is one CliError line. ``header``: the first words of a real site's summary (printed with the
    CA's line)."""
    try:
        plan = write()
    except (ValueError, FileExistsError, OSError) as exc:
        raise CliError(f"site init: {exc}") from None
    d = plan.install_dir
    if args.template:
        print(f"site template in {args.dir} (configs refer to {d}; no keys, placeholder passwords)")
        return None
    print(f"{header} in {args.dir} (configs refer to {d})")
    print(f"  CA:          {d}/ca.crt  (ca.key signs new members: keep it offline once the site is set up)")
    return plan


def _init(args) -> int:
    from asfm.drivers.zenoh_site import write_site
    from asfm.schemas import Keys

    drones = args.drone or [defaults.DRONE]
    twice = next((d for k, d in enumerate(drones) if d in drones[:k]), None)
    if twice is not None:
        raise CliError(f"site init: drone {twice!r} is given twice (one daemon per drone)")
    if len(drones) > 1:
        return _init_drones(args, drones)
    try:
        keys = Keys(args.site, drones[0])
    except ValueError as exc:
        raise CliError(f"site init: {exc}") from None
    plan = _write(args, lambda: write_site(
        args.dir, keys, daemon_endpoint=args.daemon_endpoint or f"tls/127.0.0.1:{defaults.ZENOH_PORT}",
        daemon_listen=args.daemon_listen,
        operators=tuple(args.operator or ["operator"]), viewers=tuple(args.viewer or ["viewer"]),
        mocaps=tuple(args.mocap or ["mocap"]), daemon_hosts=("localhost", "127.0.0.1", *args.host),
        router_endpoint=args.router_endpoint, router_listen=args.router_listen,
        router_hosts=("localhost", "127.0.0.1", *args.router_host) if args.router_endpoint else (),
        install_dir=args.install_dir, template=args.template,
    ), f"site {keys.site} / drone {keys.drone}")
    if plan is None:
        return 0
    d = plan.install_dir
    print(f"  daemon:      asfm run --zenoh-config {d}/daemon.json5   (listens on "
          f"{plan.daemon_listen or plan.daemon_endpoint}; credentials.txt is its password list)")
    for m in plan.members:
        if m.role in ("daemon", "router"):
            continue
        via = f", via router: {d}/{m.name}-via-router.json5" if plan.router else ""
        print(f"  {m.role:<11}  {m.name}: {d}/{m.name}.json5{via}")
    if plan.router:
        print(f"  router:      asfm site router --zenoh-config {d}/router.json5   (listens on "
              f"{plan.router_listen or plan.router_endpoint}, connects to {plan.daemon_endpoint})")
    print("  private (0600): *.key, credentials.txt, *.json5; give each machine only its member's files")
    return 0


def _init_drones(args, drones: list[str]) -> int:
    """``asfm site init`` with several drones: a daemon identity each, the router as the hub."""
    from asfm.drivers.zenoh_site_drones import write_drone_site

    if args.daemon_endpoint or args.daemon_listen:
        raise CliError("site init: with several drones no daemon listens (each connects to the site router): "
                       "give --router-endpoint/--router-listen, not --daemon-endpoint/--daemon-listen")
    endpoint = args.router_endpoint or f"tls/127.0.0.1:{defaults.ZENOH_PORT}"
    plan = _write(args, lambda: write_drone_site(
        args.dir, args.site, tuple(drones), endpoint=endpoint, listen=args.router_listen,
        operators=tuple(args.operator or ["operator"]), viewers=tuple(args.viewer or ["viewer"]),
        mocaps=tuple(args.mocap or ["mocap"]),
        hosts=("localhost", "127.0.0.1", *args.host, *args.router_host),
        install_dir=args.install_dir, template=args.template,
    ), f"site {args.site} / drones {', '.join(drones)}")
    if plan is None:
        return 0
    d = plan.install_dir
    print(f"  router:      asfm site router --zenoh-config {d}/router.json5   (listens on "
          f"{plan.listen or plan.endpoint}; holds the access control; credentials.txt is its password list)")
    for m in plan.members:
        if m.role == "daemon":
            print(f"  daemon       {plan.drone_of(m)}: asfm run --zenoh-config {d}/{m.name}.json5 "
                  f"(its config's drone = \"{plan.drone_of(m)}\")")
        elif m.role != "router":
            print(f"  {m.role:<11}  {m.name}: {d}/{m.name}.json5")
    print("  private (0600): *.key, credentials.txt, *.json5; give each machine only its member's files")
    return 0


def _router(args) -> int:
    import os
    import signal
    import sys
    import threading

    from asfm.daemon.notify import Notifier
    from asfm.drivers.zenoh_io import ZenohConfigError, make_config, open_session
    from asfm.drivers.zenoh_log import start_refusal_log

    from .common import setup_logging, wait_until_stopped

    setup_logging("INFO")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        conf = make_config(config_file=args.zenoh_config)
        mode = conf.get_json("mode").strip('"')
        if mode != "router":
            raise CliError(f"{args.zenoh_config}: mode is {mode!r}; a router config has mode \"router\"")
        # what its access control and authentication refuse, with the peer's identity (as the daemon's)
        start_refusal_log(conf)
        session = open_session(conf, what="asfm site router")
    except ZenohConfigError as exc:
        raise CliError(str(exc)) from None
    print(f"asfm site router: up ({session.zid()})", flush=True)
    # Under systemd (deploy/asfm-router.service, Type=notify): ready once listening, so the drone
    # daemons ordered after it start only then (their configs fail fast when no router answers).
    notifier = Notifier()
    notifier.ready(f"routing for site members ({session.zid()})")
    try:
        wait_until_stopped(stop, args.duration)
    finally:
        notifier.stopping()
        # A router's close waits on its links; seen once here to hang past 10 s with the daemon
        # still connected. Bound it: a router holds no state worth a hung shutdown.
        closer = threading.Thread(target=session.close, daemon=True)
        closer.start()
        closer.join(CLOSE_TIMEOUT_S)
        if closer.is_alive():
            print(f"asfm site router: session close did not finish in {CLOSE_TIMEOUT_S:g} s; exiting",
                  file=sys.stderr, flush=True)
        # Zenoh's runtime threads can hold up the interpreter's own exit as well: leave directly.
        sys.stdout.flush()
        os._exit(0)


def _demo_folder(folder):
    """The demo's site folder: ``folder``, or a new folder beside it if that exists (a log folder
    used before: site init writes only into a new folder)."""
    import os
    import tempfile
    from pathlib import Path

    folder = Path(folder)
    if os.path.lexists(folder):
        folder = Path(tempfile.mkdtemp(prefix=f"{folder.name}-", dir=folder.parent))
    return folder


def refuse_record(record: bool) -> None:
    """``asfm demo --secure --record``: one line, before anything starts."""
    if record:
        raise CliError("--record with --secure: a hardened site lets a viewer subscribe to named keys "
                       "only, not to the asfm/<site>/** a recording takes; record without --secure")


def demo_site(folder, keys, endpoint: str, record: bool = False):
    """``asfm demo --secure``: a fresh site for the demo's daemon at ``endpoint`` (members
    ``operator``, ``viewer``, ``mocap``) in ``folder`` (:func:`_demo_folder`). Returns (site
    folder, the demo's own config: operator)."""
    from asfm.drivers.zenoh_site import write_site

    refuse_record(record)
    try:
        folder = _demo_folder(folder)
        write_site(folder, keys, daemon_endpoint=endpoint, daemon_hosts=("localhost", "127.0.0.1"))
    except (ValueError, FileExistsError, OSError) as exc:
        raise CliError(f"demo --secure: {exc}") from None
    return folder, str(folder / "operator.json5")


def drones_site(folder, site: str, drones, endpoint: str):
    """``asfm demo --secure --drones N``: a fresh several-drone site in ``folder``
    (:func:`_demo_folder`): a daemon identity per drone, ``operator``, ``viewer``, ``mocap``, and
    the router at ``endpoint`` as its hub (:mod:`asfm.drivers.zenoh_site_drones`). Returns the folder."""
    from asfm.drivers.zenoh_site_drones import write_drone_site

    try:
        folder = _demo_folder(folder)
        write_drone_site(folder, site, tuple(drones), endpoint=endpoint, hosts=("localhost", "127.0.0.1"))
    except (ValueError, FileExistsError, OSError) as exc:
        raise CliError(f"demo --secure: {exc}") from None
    return folder
