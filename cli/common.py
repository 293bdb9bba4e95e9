"""Shared CLI plumbing: Zenoh options, logging, operator queries."""

from __future__ import annotations

import logging
import re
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


_RUST_SOURCE = re.compile(r"\s+at\s+\S+\.rs:\d+\.?")


def user_words(exc) -> str:
    """A library's error message without its source locations (Zenoh appends Rust paths)."""
    return _RUST_SOURCE.sub("", str(exc)).strip()


def connect(args, *, wait_s: float = 0.0, what: str = "asfm tool", role: str = "connect"):
    """Open a session that connects to the daemon's endpoint; retry for ``wait_s`` seconds.

    ``role="client"`` for viewers and recorders: routed by that peer, they see everyone's traffic.
    """
    deadline = time.monotonic() + wait_s
    ep = args.zenoh_endpoint or default_endpoint()
    while True:
        try:
            conf = make_config(role, endpoint=args.zenoh_endpoint, config_file=args.zenoh_config,
                               connect_timeout_ms=1000)
            return open_session(conf, what=what)
        except ZenohConfigError as exc:
            if str(exc).startswith("zenoh config"):  # the --zenoh-config file itself is wrong
                raise CliError(user_words(exc), detail=str(exc)) from None
            if time.monotonic() >= deadline:
                raise CliError(
                    f"no asfm daemon answers at {ep}: start one (asfm run, or the asfm service), or point "
                    "--zenoh-endpoint at the one you mean (asfm demo prints its own)",
                    detail=str(exc),
                ) from None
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
    """Query ``control/<operator>``. On a hardened site ``operator`` must be the session's
    certificate name (``operator_name``): the access control drops any other control query."""
    req = ControlRequest(command=command, operator=operator, stamp_s=time.monotonic())
    try:
        key = keys.control_for(operator)
    except ValueError as exc:
        raise CliError(f"operator name: {exc}") from None
    for reply in session.get(key, payload=encode(req), timeout=timeout_s):
        if reply.ok is not None:
            return decode(ControlReply, reply.ok.payload.to_bytes())
    raise CliError(f"no reply from the daemon to {command!r} on {key} within {timeout_s:g} s "
                   "(on a hardened site: is this session's certificate an operator's?)")


def operator_name(args) -> str:
    """Who this tool commands as: the identity its ``--zenoh-config`` authenticates (the
    certificate's common name, else the user/password user), else ``--operator``, else the
    login name. An unsecured site takes the name on trust."""
    import getpass

    from asfm.drivers.zenoh_io import config_identity

    cfg = getattr(args, "zenoh_config", None)
    if cfg:
        try:
            ident = config_identity(make_config(config_file=cfg))
        except ZenohConfigError as exc:
            raise CliError(str(exc)) from None
        claimed = getattr(args, "operator", None)
        if ident and claimed and claimed != ident:
            raise CliError(f"--operator {claimed}: the session authenticates as {ident} ({cfg})")
        if ident:
            return ident
    name = getattr(args, "operator", None) or getpass.getuser()
    return re.sub(r"[^A-Za-z0-9_-]", "_", name) or "cli"
