"""``asfm ctl status|takeoff|follow|hold|land|resume``: operator commands to a running daemon."""

from __future__ import annotations

from asfm.schemas import Keys, to_builtins

from .common import add_zenoh_args, connect, query_status, send_control
from .main import CliError


def register(sub) -> None:
    p = sub.add_parser("ctl", help="query or command a running daemon")
    p.add_argument("command", choices=["status", "takeoff", "follow", "hold", "land", "resume"])
    add_zenoh_args(p)
    p.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for the reply")
    p.set_defaults(func=_ctl)


def _ctl(args) -> int:
    import json

    keys = Keys(args.site, args.drone)
    with connect(args, what="asfm ctl") as s:
        if args.command == "status":
            st = query_status(s, keys, args.timeout)
            if st is None:
                raise CliError(f"no status reply on {keys.status}")
            print(json.dumps(to_builtins(st), indent=2))
            return 0
        reply = send_control(s, keys, args.command, args.timeout)
        print(f"{'ok' if reply.ok else 'refused'}: {reply.message} (state {reply.state})")
        return 0 if reply.ok else 1
