"""Zenoh sessions and the hand-off of Zenoh callbacks into an asyncio loop.

The embedded default is peer mode on loopback with multicast scouting off, no router:
the daemon (or the demo's daemon) *listens* on a fixed loopback endpoint and every other
``asfm`` command on the machine *connects* to it, so they find each other with no options.
``ASFM_ZENOH_ENDPOINT`` or ``--zenoh-endpoint`` moves the endpoint; ``--zenoh-config FILE``
replaces the embedded default with a full Zenoh JSON5 config (router, TLS, access control).
"""

from __future__ import annotations

import asyncio
import os
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from asfm.schemas import defaults


class ZenohConfigError(ValueError):
    """A Zenoh config that cannot be built or a session that cannot be opened."""


def default_endpoint() -> str:
    """``ASFM_ZENOH_ENDPOINT``, else the loopback default (``asfm.schemas.defaults``)."""
    return os.environ.get("ASFM_ZENOH_ENDPOINT", defaults.ZENOH_ENDPOINT)


def make_config(
    role: str = "connect",
    *,
    endpoint: str | None = None,
    config_file: str | Path | None = None,
    connect_timeout_ms: int = 2000,
) -> zenoh.Config:
    """Build a Zenoh config.

    role "listen": peer listening on ``endpoint`` (the daemon). role "connect": peer that
    listens nowhere and connects to ``endpoint``, failing fast after ``connect_timeout_ms``
    (tools, the simulated world). role "client": client session connected to ``endpoint``,
    routed by that peer, so it sees every peer's traffic there (recorders, viewers; a peer
    does not forward between two other peers). A ``config_file`` is used as it is.
    """
    if config_file is not None:
        try:
            return zenoh.Config.from_file(str(config_file))
        except Exception as exc:  # zenoh raises its own ZError with the parser message
            raise ZenohConfigError(f"zenoh config {config_file}: {exc}") from None
    ep = endpoint or default_endpoint()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    if role == "listen":
        conf.insert_json5("listen/endpoints", f'["{ep}"]')
    elif role in ("connect", "client"):
        if role == "client":
            conf.insert_json5("mode", '"client"')
        conf.insert_json5("listen/endpoints", "[]")
        conf.insert_json5("connect/endpoints", f'["{ep}"]')
        conf.insert_json5("connect/timeout_ms", str(int(connect_timeout_ms)))
        conf.insert_json5("connect/exit_on_failure", "true")
    else:
        raise ZenohConfigError(f"zenoh role must be 'listen', 'connect' or 'client', not {role!r}")
    return conf


_log_inited = False


def open_session(conf: zenoh.Config, *, what: str = "") -> zenoh.Session:
    """zenoh.open with a clear error (e.g. nothing listening at the endpoint).

    With ``RUST_LOG`` set, Zenoh's own log goes to stderr, e.g.
    ``RUST_LOG=warn,zenoh::net::routing::interceptor::access_control=trace`` names the
    certificate and user of every message an access-control rule refuses (what the shipped
    systemd unit sets).
    """
    global _log_inited
    if not _log_inited and os.environ.get("RUST_LOG"):
        _log_inited = True
        zenoh.try_init_log_from_env()
    try:
        return zenoh.open(conf)
    except Exception as exc:
        hint = f" ({what})" if what else ""
        raise ZenohConfigError(f"cannot open zenoh session{hint}: {exc}") from None


class BatchHandoff:
    """Collect items on Zenoh's threads; wake the asyncio loop once per batch.

    The Zenoh callback only appends under a lock; the first item of a batch schedules
    ``drain`` on the loop with ``call_soon_threadsafe``. Measured on this machine (NOTES.md)
    this keeps p99 latency low and keeps up under floods, where one wake-up per message drops.

    :meth:`hold` (from the loop) makes items wait without waking it, up to ``max_held`` of them
    (then the batch is handed over as usual); :meth:`release` hands over what waited, at once,
    and wakes the loop per batch again. The daemon holds its mocap between a tick and the next
    deadline: the frames of a tick period are then decoded and ingested back to back, warm,
    instead of each on a cold wake-up of an idle core.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop, drain: Callable[[list[Any]], None], *,
                 max_held: int = 64) -> None:
        self._loop = loop
        self._drain = drain
        self._lock = threading.Lock()
        self._items: list[Any] = []
        self._scheduled = False
        self._held = False
        self._max_held = max_held

    def push(self, item: Any) -> None:
        with self._lock:
            self._items.append(item)
            if self._scheduled or (self._held and len(self._items) < self._max_held):
                return
            self._scheduled = True
        try:
            self._loop.call_soon_threadsafe(self._run)
        except RuntimeError:  # loop closed during shutdown
            pass

    def hold(self) -> None:
        """On the loop: from now on items wait for :meth:`release` (at most ``max_held``)."""
        with self._lock:
            self._held = True

    def release(self) -> None:
        """On the loop: hand over what waited now, and wake the loop per batch again."""
        with self._lock:
            self._held = False
            items, self._items = self._items, []
        if items:
            self._drain(items)

    def _run(self) -> None:
        with self._lock:
            items, self._items = self._items, []
            self._scheduled = False
        if items:
            self._drain(items)


class MocapPublisher:
    """One mocap source's publisher: frames on ``asfm/<site>/mocap/<source>/frame`` carrying
    Zenoh source info (this publisher's entity id and a sample number).

    The source info is how the daemon tells two publishers that claim one source apart (a
    second bridge started with the same name, a forged stream): Zenoh does not fill it in by
    itself, so every publisher of ours sets it. It is what the publisher says, not proof (an
    unauthenticated process can copy it): on a hardened site the access control binds the key,
    hence the source, to one identity; the daemon's sequence rules catch an interleaved copy.
    Not thread-safe: one thread puts (or the caller holds a lock).
    """

    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.key = key
        self._pub = session.declare_publisher(key)
        self._id = self._pub.id
        self._sn = 0

    def put(self, data: bytes) -> None:
        self._sn += 1
        self._pub.put(data, source_info=zenoh.SourceInfo(self._id, self._sn))

    def undeclare(self) -> None:
        self._pub.undeclare()


def publisher_of(sample: zenoh.Sample) -> str:
    """``"<zid>/<eid>"`` of the publisher a sample's source info names, ``""`` when it has none."""
    si = sample.source_info
    if si is None:
        return ""
    sid = si.source_id
    return f"{sid.zid}/{sid.eid}"


def config_identity(conf: zenoh.Config) -> str | None:
    """The identity a session with ``conf`` authenticates as: the common name of its TLS
    certificate (``transport/link/tls/connect_certificate``), else its ``usrpwd`` user, else
    None (an unauthenticated session). A hardened site's access control binds each identity to
    its own control key, so this is the operator name a tool must use there."""
    import json

    from .site_pki import common_name, load_cert

    def get(key: str):
        try:
            return json.loads(conf.get_json(key))
        except Exception:  # key absent from this config
            return None

    cert = get("transport/link/tls/connect_certificate")
    if cert:
        try:
            return common_name(load_cert(cert))
        except (OSError, ValueError) as exc:
            raise ZenohConfigError(f"zenoh config: certificate {cert}: {exc}") from None
    user = get("transport/auth/usrpwd/user")
    return str(user) if user else None
