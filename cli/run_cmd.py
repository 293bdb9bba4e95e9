"""``asfm run --config FILE``: the control daemon (what the systemd unit starts)."""

from __future__ import annotations

from .main import CliError


def register(sub) -> None:
    p = sub.add_parser("run", help="run the control daemon")
    p.add_argument("--config", default=None, metavar="FILE", help="daemon TOML config (deploy/asfm.toml)")
    p.add_argument("--zenoh-endpoint", default=None, metavar="EP", help="override zenoh.endpoint")
    p.add_argument("--mavlink-url", default=None, metavar="URL", help="override mavlink.url")
    p.add_argument("--cpu-latency-us", type=int, default=None, metavar="US",
                   help="override control.cpu_latency_us (PM QoS request; -1 none)")
    p.add_argument("--log-level", default="INFO")
    p.set_defaults(func=_run)


def _run(args) -> int:
    import asyncio

    from asfm.daemon.config import ConfigError, load_config

    from .common import setup_logging

    setup_logging(args.log_level)
    over: dict = {}
    if args.zenoh_endpoint:
        over.setdefault("zenoh", {})["endpoint"] = args.zenoh_endpoint
    if args.mavlink_url:
        over.setdefault("mavlink", {})["url"] = args.mavlink_url
    if args.cpu_latency_us is not None:
        over.setdefault("control", {})["cpu_latency_us"] = args.cpu_latency_us
    try:
        cfg = load_config(args.config, over)
    except ConfigError as exc:
        raise CliError(f"config: {exc}") from None
    from asfm.daemon.runtime import Daemon
    from asfm.drivers.zenoh_io import ZenohConfigError

    try:
        return asyncio.run(Daemon(cfg).run())
    except ZenohConfigError as exc:
        raise CliError(str(exc)) from None
