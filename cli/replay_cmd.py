"""``asfm replay IN.mcap``: republish a recording on Zenoh with its original timing.

Message i goes out at t0 + (log_time_i − log_time_0) / speed on the monotonic clock (absolute
deadlines, so the error never accumulates). Each JSON payload is decoded as its asfm Struct
and re-encoded as msgpack, the wire format, on its original key, with ``stamp_s`` set to this
host's ``time.monotonic()`` when it is sent (the recorded stamps are another boot's clock;
``--keep-stamps`` sends them as recorded) and ``seq`` as recorded. The replayer connects as a
peer to the endpoint (``--zenoh-endpoint``), e.g. a fresh daemon that then receives the
recorded mocap: ``asfm replay flight.mcap --keys 'asfm/lab/mocap/**'``.
"""

from __future__ import annotations

import sys
import time

import msgspec

from asfm.drivers.mcap_io import McapReadError, key_filter, read_messages
from asfm.schemas import encode

from .common import CliError, add_zenoh_args, connect


def register(sub) -> None:
    p = sub.add_parser("replay", help="republish an MCAP recording on Zenoh with its original timing")
    p.epilog = "examples:\n" + "".join(f"  {x}\n" for x in (
        'asfm replay flight.mcap',
        "asfm replay flight.mcap --speed 2 --keys 'asfm/lab/mocap/**'",
    ))
    p.add_argument("inp", metavar="IN.mcap", help="recording to replay")
    p.add_argument("--speed", type=float, default=1.0, help="time scale (2 = twice as fast)")
    p.add_argument("--keys", default=None, metavar="EXPR", help="replay only keys matching this expression")
    p.add_argument("--keep-stamps", action="store_true",
                   help="send the recorded stamp_s (default: this host's monotonic clock at sending, "
                   "which a live daemon needs: it drops frames whose stamps are not this host's now)")
    p.add_argument("--wait-s", type=float, default=10.0,
                   help="keep trying to reach the endpoint this long [s]")
    add_zenoh_args(p)
    p.set_defaults(func=_replay)


def wire_payload(r, *, restamp_s: float | None = None) -> bytes:
    """msgpack bytes of a recorded message (its Struct when known, else its builtins)."""
    msg = r.typed()
    if msg is None:
        return msgspec.msgpack.encode(r.data)
    if restamp_s is not None and hasattr(msg, "stamp_s"):
        msg = msgspec.structs.replace(msg, stamp_s=restamp_s)
    return encode(msg)


def _replay(args) -> int:
    if not args.speed > 0:
        raise CliError(f"--speed must be > 0, got {args.speed}")
    try:
        match = key_filter(args.keys)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    try:
        it = read_messages(args.inp, topics=match)
        first = next(it, None)
    except McapReadError as exc:
        raise CliError(str(exc)) from None
    if first is None:
        print(f"asfm replay: nothing to replay in {args.inp}", file=sys.stderr)
        return 0
    n = bad = 0
    pubs: dict[str, object] = {}
    with connect(args, wait_s=args.wait_s, what="asfm replay") as session:
        time.sleep(0.3)  # let the subscribers' interest reach us before the first message
        t0 = time.monotonic()
        log0 = first.log_time_ns

        def send(r) -> None:
            nonlocal n, bad
            due = t0 + (r.log_time_ns - log0) * 1e-9 / args.speed
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            try:
                data = wire_payload(r, restamp_s=None if args.keep_stamps else time.monotonic())
            except (msgspec.ValidationError, msgspec.DecodeError) as exc:
                bad += 1
                if bad == 1:
                    print(f"asfm replay: skipped a bad message on {r.topic}: {exc}", file=sys.stderr)
                return
            pub = pubs.get(r.topic)
            if pub is None:
                pub = pubs[r.topic] = session.declare_publisher(r.topic)
            pub.put(data)
            n += 1

        try:
            send(first)
            for r in it:
                send(r)
        except KeyboardInterrupt:
            pass
        time.sleep(0.2)  # let the last messages leave before the session closes
        for p in pubs.values():
            p.undeclare()
    print(f"asfm replay: sent {n} messages on {len(pubs)} keys" + (f"; skipped {bad} bad" if bad else ""),
          file=sys.stderr)
    return 0
