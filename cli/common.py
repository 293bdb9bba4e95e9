"""Shared CLI plumbing: Zenoh options, logging, operator queries."""

from __future__ import annotations

import logging
import sys
import time

from asfm.drivers.zenoh_io import ZenohConfigError, default_endpoint, make_config, open_session
from asfm.schemas import ControlReply, ControlRequest, DaemonStatus, SchemaError, decode, encode

from .main import CliError


def add_zenoh_args(p) -> None:
    p.add_argument("--zenoh-endpoint", default=None, metavar="EP",
                   help=f"daemon's Zenoh endpoint (default ASFM_ZENOH_ENDPOINT or {default_endpoint()})")
    p.add_argument("--zenoh-config", default=None, metavar="FILE", help="full Zenoh JSON5 config file")
    p.add_argument("--site", default="lab", help="site key chunk (default lab)")
    p.add_argument("--drone", default="drone1", help="drone key chunk (default drone1)")


def setup_logging(level: str = "INFO") -> None:
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


def connect(args, *, wait_s: float = 0.0, what: str = "asfm tool"):
    """Open a session that connects to the daemon's endpoint; retry for ``wait_s`` seconds."""
    deadline = time.monotonic() + wait_s
    ep = args.zenoh_endpoint or default_endpoint()
    while True:
        try:
            conf = make_config("connect", endpoint=args.zenoh_endpoint, config_file=args.zenoh_config,
                               connect_timeout_ms=1000)
            return open_session(conf, what=what)
        except ZenohConfigError as exc:
            if time.monotonic() >= deadline:
                raise CliError(f"no asfm daemon reachable at {ep}: {exc}") from None
            time.sleep(0.2)


def query_status(session, keys, timeout_s: float = 1.0) -> DaemonStatus | None:
    for reply in session.get(keys.status, timeout=timeout_s):
        if reply.ok is not None:
            try:
                return decode(DaemonStatus, reply.ok.payload.to_bytes())
            except SchemaError:
                return None
    return None


def send_control(session, keys, command: str, timeout_s: float = 2.0, operator: str = "cli") -> ControlReply:
    req = ControlRequest(command=command, operator=operator, stamp_s=time.monotonic())
    for reply in session.get(keys.control, payload=encode(req), timeout=timeout_s):
        if reply.ok is not None:
            return decode(ControlReply, reply.ok.payload.to_bytes())
    raise CliError(f"no reply from the daemon to {command!r} within {timeout_s:g} s")
