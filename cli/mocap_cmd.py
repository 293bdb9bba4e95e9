"""``asfm mocap natnet|motioncapture|ros2``: a motion-capture system's rigid bodies → MocapFrames on Zenoh.

All publish on ``asfm/<site>/mocap/<source>/frame`` (what the daemon reads; the source is
``--source``, on a hardened site the session's identity), connecting to the
daemon's Zenoh endpoint like the other tools. ``--print`` shows the converted ENU poses
twice a second (with ``--no-zenoh``, without a daemon: the axis check of axes.py).
"""

from __future__ import annotations

import math
import signal
import threading
import time
from dataclasses import replace

from asfm.schemas import defaults

from .common import CliError


def _common(p) -> None:
    from .common import add_zenoh_args

    p.add_argument("--body-map", required=True, metavar="FILE",
                   help="TOML body map: rigid body → name, kind, shape (deploy/bodies.example.toml)")
    p.add_argument("--source", default=None, help="MocapFrame.source (default: the command's name)")
    p.add_argument("--print", dest="print_frames", action="store_true",
                   help="print the bodies' ENU poses twice a second (to check the axes)")
    p.add_argument("--no-zenoh", action="store_true", help="publish nothing (with --print: check the axes)")
    p.add_argument("--duration", type=float, default=0.0, help="seconds to run (0 = until stopped)")
    p.add_argument("--report-every", type=float, default=10.0, metavar="S",
                   help="log input rate and counters every S seconds (0 = never; default 10)")
    p.add_argument("--max-age", type=float, default=defaults.MAX_STAMP_OFFSET_S, metavar="S",
                   help="drop (and say so) frames older than S seconds (default "
                   f"{defaults.MAX_STAMP_OFFSET_S:g}: the daemon's tracker.max_stamp_offset_s; "
                   "keep both equal)")
    p.add_argument("--log-level", default="INFO")
    add_zenoh_args(p)


def register(sub) -> None:
    p = sub.add_parser("mocap", help="motion capture in: OptiTrack NatNet, libmotioncapture, a ROS 2 graph")
    s = p.add_subparsers(dest="mocap_command", metavar="SYSTEM", required=True)
    n = s.add_parser("natnet", help="OptiTrack Motive's NatNet stream (bitstream 3.0 to 4.x)",
                     description="Receive Motive's NatNet stream (own decoder, bitstream 3.0 to 4.x), "
                     "convert to ENU, name the bodies from the body map, publish one MocapFrame per frame.",
                     epilog="""examples:
  asfm mocap natnet --server 10.0.0.5 --local 10.0.0.2 --body-map /etc/asfm/bodies.toml
  asfm mocap natnet --unicast --server 10.0.0.5 --local 10.0.0.2 --body-map bodies.toml
  asfm mocap natnet --server 10.0.0.5 --local 10.0.0.2 --body-map bodies.toml --no-zenoh --print
""")
    n.add_argument("--server", default="127.0.0.1", help="Motive's address (default 127.0.0.1)")
    n.add_argument("--local", default="127.0.0.1", help="this machine's address on the mocap network")
    n.add_argument("--unicast", action="store_true", help="unicast stream (default multicast)")
    n.add_argument("--multicast-group", default="239.255.42.99",
                   help="multicast group (default 239.255.42.99)")
    n.add_argument("--command-port", type=int, default=1510, help="Motive's command port (default 1510)")
    n.add_argument("--data-port", type=int, default=1511, help="multicast data port (default 1511)")
    n.add_argument("--frame", choices=["y-up", "z-up"], default="y-up",
                   help="Motive's up axis (Streaming settings; default y-up, Motive's default)")
    n.add_argument("--natnet-version", default=None, metavar="M.N",
                   help="decode as this bitstream version instead of the server's (e.g. 4.1)")
    n.add_argument("--timeout", type=float, default=1.0, metavar="S",
                   help="silence before connecting again [s] (default 1)")
    _common(n)
    n.set_defaults(func=_natnet)
    m = s.add_parser("motioncapture",
                     help="libmotioncapture: vicon, qualisys, optitrack, vrpn, mock, …",
                     description="Receive a mocap system through libmotioncapture (backend options passed "
                     "through), convert to ENU, name the bodies from the body map, publish MocapFrames.",
                     epilog="""examples:
  asfm mocap motioncapture --backend vicon --option hostname=10.0.0.7 --body-map bodies.toml
  asfm mocap motioncapture --backend qualisys --option hostname=10.0.0.8 --body-map bodies.toml
  asfm mocap motioncapture --backend mock --option "rigid_bodies=Helmet(1,2,1.7,1,0,0,0)" --body-map b.toml
""")
    m.add_argument("--backend", required=True, help="libmotioncapture type, e.g. vicon, qualisys, vrpn, mock")
    m.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="backend option, passed through (repeat), e.g. hostname=10.0.0.5")
    m.add_argument("--frame", choices=["y-up", "z-up"], default="z-up",
                   help="the system's up axis (default z-up: Vicon, Qualisys)")
    m.add_argument("--timeout", type=float, default=2.0, metavar="S",
                   help="no frame this long → connect again [s] (default 2)")
    _common(m)
    m.set_defaults(func=_motioncapture)
    r = s.add_parser("ros2", help="a ROS 2 graph's mocap topics over rmw_zenoh_cpp (Crazyswarm2, …)",
                     description="Subscribe to mocap topics of a ROS 2 graph on rmw_zenoh_cpp (through its "
                     "Zenoh router), name the bodies from the body map, publish one MocapFrame per message. "
                     "Inputs: NamedPoseArray (motion_capture_tracking), mocap4r2_msgs/RigidBodies, or one "
                     "PoseStamped topic per body; any mix.",
                     epilog="""examples:
  asfm mocap ros2 --named-poses /poses --body-map bodies.toml                 # Crazyswarm2
  asfm mocap ros2 --rigid-bodies /rigid_bodies --body-map bodies.toml         # mocap4ros2
  asfm mocap ros2 --pose Helmet=/vrpn_mocap/Helmet/pose --pose cf1=/cf1/pose --body-map bodies.toml
""")
    r.add_argument("--named-poses", action="append", default=[], metavar="TOPIC",
                   help="a motion_capture_tracking_interfaces/msg/NamedPoseArray topic (repeat; default "
                   "none)")
    r.add_argument("--rigid-bodies", action="append", default=[], metavar="TOPIC",
                   help="a mocap4r2_msgs/msg/RigidBodies topic (repeat; default none)")
    r.add_argument("--pose", action="append", default=[], metavar="BODY=TOPIC",
                   help="a geometry_msgs/msg/PoseStamped topic carrying rigid body BODY (repeat); TOPIC "
                   "alone: BODY is the topic's last name before /pose (/vrpn_mocap/Helmet/pose → Helmet); "
                   "default none")
    r.add_argument("--frame", choices=["z-up", "y-up"], default="z-up",
                   help="the poses' up axis (default z-up: ROS's ENU, REP-103)")
    r.add_argument("--stamp", choices=["header", "receipt"], default="header",
                   help="stamp frames from the messages' header stamps (this host's wall clock) or at "
                   "receipt")
    from .ros2_cmd import add_ros2_args

    add_ros2_args(r)
    _common(r)
    r.set_defaults(func=_ros2)


class _Printer:
    """Every 0.5 s, one line per body: name, kind, valid, ENU position, yaw."""

    def __init__(self) -> None:
        self.next = 0.0

    def __call__(self, frame) -> None:
        now = time.monotonic()
        if now < self.next:
            return
        self.next = now + 0.5
        parts = []
        for b in frame.bodies:
            x, y, z, w = b.orientation
            yaw = math.degrees(math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
            x_, y_, z_ = b.position
            parts.append(f"{b.name}({b.kind}{'' if b.valid else ', untracked'}) "
                         f"x={x_:+.3f} y={y_:+.3f} z={z_:+.3f} yaw={yaw:+.0f}°")
        print(f"seq {frame.seq}: " + ("; ".join(parts) or "no mapped bodies"), flush=True)


def _run(args, make_bridge) -> int:
    """The bridges' common run: body map, Zenoh session and sink, then ``make_bridge(body_map,
    sink, stats, source)``; ``source`` is the one the frames are published under (on a hardened
    site the session's identity, :func:`~asfm.cli.common.mocap_source_name`), for their own
    ``MocapFrame.source`` too, so key and payload agree (the daemon drops a frame where they do not)."""
    from asfm.drivers.mocap.bodymap import BodyMapError, load_body_map
    from asfm.drivers.mocap.common import BridgeStats, ZenohSink
    from asfm.schemas import Keys

    from .common import connect, mocap_source_name, setup_logging

    setup_logging(args.log_level)
    if args.no_zenoh and not args.print_frames:
        raise CliError("--no-zenoh publishes nothing: add --print")
    try:
        body_map = load_body_map(args.body_map)
    except BodyMapError as exc:
        raise CliError(str(exc)) from None
    try:
        keys = Keys(args.site, args.drone)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    stats = BridgeStats()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    if args.duration > 0:
        timer = threading.Timer(args.duration, stop.set)
        timer.daemon = True
        timer.start()
    printer = _Printer() if args.print_frames else None
    args.source = mocap_source_name(args, args.mocap_command)  # natnet / motioncapture by default
    session = None if args.no_zenoh else connect(args, wait_s=10.0, what=f"asfm mocap {args.mocap_command}")
    try:
        zsink = ZenohSink(session, keys.mocap_for(args.source), stats) if session is not None else None

        def sink(frame) -> None:
            if zsink is not None:
                zsink(frame)
            if printer is not None:
                printer(frame)

        try:
            bridge = make_bridge(body_map, sink, stats, args.source)
        except (ValueError, OSError) as exc:
            raise CliError(str(exc)) from None
        try:
            bridge.run(stop)
        except ValueError as exc:  # a backend that does not exist: retrying cannot help
            raise CliError(str(exc)) from None
    finally:
        stop.set()
        if session is not None:
            session.close()
    return 0


def _natnet(args) -> int:
    from asfm.drivers.mocap.natnet import NatNetBridge, NatNetOptions

    version = None
    if args.natnet_version:
        try:
            major, minor = (int(v) for v in args.natnet_version.split("."))
        except ValueError:
            raise CliError(f"--natnet-version must be MAJOR.MINOR, e.g. 4.1, not "
                           f"{args.natnet_version!r}") from None
        version = (major, minor)
    opts = NatNetOptions(server=args.server, local=args.local, multicast=not args.unicast,
                         multicast_group=args.multicast_group, command_port=args.command_port,
                         data_port=args.data_port, frame=args.frame,
                         timeout_s=args.timeout, report_s=args.report_every, max_age_s=args.max_age,
                         version=version)

    def make(body_map, sink, stats, source):
        return NatNetBridge(replace(opts, source=source), body_map, sink, stats).open()

    return _run(args, make)


def _motioncapture(args) -> int:
    from asfm.drivers.mocap.motioncapture_bridge import (
        MotionCaptureBridge,
        MotionCaptureMissing,
        MotionCaptureOptions,
        require_motioncapture,
    )

    try:  # before anything starts (Zenoh, the backend's process): one line, the install command
        require_motioncapture()
    except MotionCaptureMissing as exc:
        raise CliError(str(exc)) from None
    options = {}
    for kv in args.option:
        key, sep, value = kv.partition("=")
        if not sep or not key:
            raise CliError(f"--option must be KEY=VALUE, not {kv!r}")
        options[key] = value
    opts = MotionCaptureOptions(backend=args.backend, options=options, frame=args.frame,
                                timeout_s=args.timeout,
                                report_s=args.report_every, max_age_s=args.max_age)

    def make(body_map, sink, stats, source):
        return MotionCaptureBridge(replace(opts, source=source), body_map, sink, stats)

    return _run(args, make)


def ros2_inputs(args) -> list:
    """The bridge's inputs from ``--named-poses``, ``--rigid-bodies`` and ``--pose``."""
    from asfm.drivers.mocap.ros2_bridge import Input

    inputs = [Input("named", t) for t in args.named_poses] + [Input("rigid", t) for t in args.rigid_bodies]
    for spec in args.pose:
        body, sep, topic = spec.partition("=")
        if not sep:
            topic = spec
            parts = [t for t in spec.split("/") if t]
            body = parts[-2] if len(parts) >= 2 and parts[-1] == "pose" else (parts[-1] if parts else "")
        if not body or not topic:
            raise CliError(f"--pose must be BODY=TOPIC or a topic ending in /<body>/pose, not {spec!r}")
        inputs.append(Input("pose", topic, body))
    return inputs


def _ros2(args) -> int:
    from asfm.drivers.mocap.ros2_bridge import Ros2MocapBridge, Ros2MocapOptions

    from .ros2_cmd import open_ros_session

    opts = Ros2MocapOptions(inputs=ros2_inputs(args), domain_id=args.domain_id, frame=args.frame,
                            stamp=args.stamp, report_s=args.report_every,
                            max_age_s=args.max_age, endpoint=args.ros_zenoh_config or args.ros_endpoint)
    try:
        opts.check()
    except ValueError as exc:
        raise CliError(str(exc)) from None
    sessions = []

    def make(body_map, sink, stats, source):
        ros = open_ros_session(args, "asfm mocap ros2")
        sessions.append(ros)
        return Ros2MocapBridge(replace(opts, source=source), body_map, sink, ros, stats).open()

    try:
        return _run(args, make)
    finally:
        for ros in sessions:
            ros.close()


def demo_natnet(args, kids, endpoint: str, log_dir, *, humans=("human",), drones=None,
                 zenoh_config=None) -> list[str]:
    """``asfm demo --mocap natnet``: start the bridge; return the world's extra arguments.

    The world serves NatNet (unicast, Y-up) on a free loopback port instead of publishing on
    Zenoh; ``asfm mocap natnet`` with the scenario's body map turns it back into MocapFrames.
    Several drones: ``humans`` and ``drones`` name the world's people and drones for the body
    map, and ``zenoh_config`` is the session the bridge publishes with (default: the secure
    site's mocap identity, else a peer of ``endpoint``).
    """
    import socket

    from asfm.sim.natnet_feed import body_map_toml

    from .scenario_arg import scenario_from_arg

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    body_map = log_dir / "natnet-bodies.toml"
    drones = [args.drone] if drones is None else list(drones)
    body_map.write_text(body_map_toml(scenario_from_arg(args.scenario), human=humans, drone=drones))
    site = getattr(args, "secure_site", None)
    if zenoh_config is None and site:
        zenoh_config = site / "mocap.json5"
    argv = ["mocap", "natnet", "--unicast", "--server", "127.0.0.1", "--local", "127.0.0.1",
            "--command-port", str(port), "--body-map", str(body_map), "--zenoh-endpoint", endpoint,
            "--site", args.site, "--drone", drones[0],
            *(["--zenoh-config", str(zenoh_config)] if zenoh_config else [])]
    kids.spawn("NatNet bridge", argv, "natnet-bridge.log")
    return ["--mocap", "natnet", "--natnet-port", str(port)]
