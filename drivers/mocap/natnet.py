"""OptiTrack NatNet → MocapFrame bridge (our own decoder: :mod:`.natnet_protocol`).

Connection (as the NatNet SDK's clients do it):

- a *command* socket bound to ``local:0`` sends NAT_CONNECT to ``server:command_port``
  (1510) until a NAT_SERVERINFO answers (bitstream version, clock frequency), then
  NAT_REQUEST_MODELDEF until a NAT_MODELDEF answers (rigid body id → name);
- multicast: frames arrive on a *data* socket bound to ``group:data_port`` (239.255.42.99,
  1511) that joined the group on the ``local`` interface;
- unicast: the server sends frames from its data port to the address the connect request
  came from, i.e. to the command socket, as long as keep-alives (NAT_KEEPALIVE every
  ``keepalive_s``) arrive.

One MocapFrame per NAT_FRAMEOFDATA, ``seq`` = the frame number, ``source`` = the option,
``stamp_s`` = ``time.monotonic()`` at reception minus the server's own latency
(transmit − mid-exposure stamps over the clock frequency), so the stamp is the moment the
cameras exposed, give or take the network transit. A model definition is requested again
when the server flags its tracked models as changed or a frame names an unknown id.

Robustness: nothing received can raise out of :meth:`NatNetBridge.handle`: an undecodable
packet is counted (``malformed``) and skipped; after ``timeout_s`` of silence the bridge
starts over (connect, model definitions) and accepts the server's restarted frame counter
(``restarts``); gaps in the frame counter are counted as ``dropped``.
"""

from __future__ import annotations

import logging
import select
import socket
import threading
import time
from dataclasses import dataclass

from . import natnet_protocol as nn
from .bodymap import BodyMap
from .common import BridgeStats, FrameBuilder, Sink

log = logging.getLogger("asfm.mocap.natnet")

REORDER_WINDOW = 16  # a frame number this far behind the last is late or repeated; further is a restart
MAX_LATENCY_S = 1.0  # server latency beyond this is not believed (clock or stamp error)


class NatNetSetupError(OSError):
    """Sockets that cannot be set up (address in use, no such interface, multicast refused)."""


@dataclass
class NatNetOptions:
    """Every tunable of the NatNet bridge (unit, default; ranges checked in ``check``)."""

    server: str = "127.0.0.1"  # Motive's address
    local: str = "127.0.0.1"  # this machine's address on the mocap network
    multicast: bool = True  # False: unicast
    multicast_group: str = nn.DEFAULT_MULTICAST_GROUP
    command_port: int = nn.DEFAULT_COMMAND_PORT
    data_port: int = nn.DEFAULT_DATA_PORT
    frame: str = "y-up"  # the stream's axis convention (Motive's default); see axes.py
    source: str = "natnet"  # MocapFrame.source
    timeout_s: float = 1.0  # silence this long → connect again (0.1 .. 60)
    retry_s: float = 0.5  # period of connect / model-definition requests (0.05 .. 10)
    keepalive_s: float = 1.0  # unicast keep-alive period (0.1 .. 10)
    report_s: float = 10.0  # period of the statistics log line (0 = never)
    version: tuple[int, int] | None = None  # force a bitstream version (None: the server's)
    rcvbuf_bytes: int = 4 << 20

    def check(self) -> None:
        for name, lo, hi in (("timeout_s", 0.1, 60.0), ("retry_s", 0.05, 10.0), ("keepalive_s", 0.1, 10.0)):
            v = getattr(self, name)
            if not lo <= v <= hi:
                raise ValueError(f"{name} must be in [{lo:g}, {hi:g}], got {v:g}")
        for name in ("command_port", "data_port"):
            if not 0 <= getattr(self, name) <= 65535:
                raise ValueError(f"{name} must be a UDP port, got {getattr(self, name)}")
        if self.version is not None:
            nn.check_version(self.version)
        if self.multicast:
            try:
                first = int(self.multicast_group.split(".")[0])
                socket.inet_aton(self.multicast_group)
            except (ValueError, OSError):
                first = 0
            if not 224 <= first <= 239:
                raise ValueError(f"multicast group {self.multicast_group!r} is not an IPv4 multicast address")


class NatNetBridge:
    """Receives one NatNet server and hands a MocapFrame per frame of data to ``sink``."""

    def __init__(self, opts: NatNetOptions, body_map: BodyMap, sink: Sink,
                 stats: BridgeStats | None = None) -> None:
        opts.check()
        self.opts = opts
        self.sink = sink
        self.stats = stats or BridgeStats()
        self.builder = FrameBuilder(body_map, opts.frame, opts.source)
        self.body_map = body_map
        self.server_info: nn.ServerInfo | None = None
        self.version: tuple[int, int] | None = opts.version
        self.model: dict[int, str] | None = None
        self.last_frame: int | None = None
        self._cmd: socket.socket | None = None
        self._data: socket.socket | None = None
        self._server_ip: str | None = None
        self._last_rx = 0.0
        self._heard = False
        self._next_connect = 0.0
        self._next_modeldef = 0.0
        self._next_keepalive = 0.0
        self._next_report = 0.0
        self._next_bad_log = 0.0
        self._bad_since_log = 0
        self._version_error_logged = False
        self._waiting_since: float | None = None  # frames arriving, no server info yet
        self._waiting_warned = False

    # ------------------------------------------------------------------ sockets
    def open(self) -> NatNetBridge:
        o = self.opts
        try:
            self._server_ip = socket.gethostbyname(o.server)
        except OSError as exc:
            raise NatNetSetupError(f"NatNet server address {o.server!r}: {exc}") from None
        try:
            cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            cmd.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, o.rcvbuf_bytes)
            cmd.bind((o.local, 0))
            cmd.setblocking(False)
        except OSError as exc:
            raise NatNetSetupError(f"NatNet command socket on {o.local}: {exc}") from None
        self._cmd = cmd
        if o.multicast:
            try:
                d = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                d.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                d.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, o.rcvbuf_bytes)
                # Bound to the group (not to the interface address): on Linux a socket bound to
                # a unicast address receives no multicast.
                d.bind((o.multicast_group, o.data_port))
                d.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                             socket.inet_aton(o.multicast_group) + socket.inet_aton(o.local))
                d.setblocking(False)
            except OSError as exc:
                cmd.close()
                self._cmd = None
                raise NatNetSetupError(f"NatNet multicast {o.multicast_group}:{o.data_port} on {o.local}: "
                                       f"{exc}") from None
            self._data = d
        return self

    def close(self) -> None:
        for s in (self._cmd, self._data):
            if s is not None:
                s.close()
        self._cmd = self._data = None

    def __enter__(self) -> NatNetBridge:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def command_address(self) -> tuple[str, int]:
        assert self._cmd is not None
        return self._cmd.getsockname()

    def _send(self, data: bytes) -> None:
        if self._cmd is None:  # not opened (decoding only)
            return
        try:
            self._cmd.sendto(data, (self._server_ip, self.opts.command_port))  # type: ignore[union-attr]
        except OSError as exc:  # network down, no route: try again at the next period
            log.debug("NatNet request not sent: %s", exc)

    # ------------------------------------------------------------------ loop
    def run(self, stop: threading.Event) -> None:
        """Receive and publish until ``stop`` is set (opens the sockets if needed)."""
        if self._cmd is None:
            self.open()
        socks = [s for s in (self._cmd, self._data) if s is not None]
        self._next_report = time.monotonic() + self.opts.report_s
        while not stop.is_set():
            now = time.monotonic()
            self.housekeeping(now)
            try:
                ready, _, _ = select.select(socks, [], [], 0.05)
            except (OSError, ValueError):  # sockets closed under us: shutting down
                break
            for s in ready:
                while True:
                    try:
                        data, addr = s.recvfrom(65535)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError as exc:  # e.g. ICMP port unreachable surfacing on the socket
                        log.debug("NatNet receive: %s", exc)
                        break
                    self.handle(data, addr, time.monotonic())
        log.info("NatNet bridge stopped: %s", self.stats.line())

    def housekeeping(self, now: float) -> None:
        """Requests, keep-alives, silence detection and the statistics line (called every loop)."""
        o = self.opts
        if self._heard and now - self._last_rx > o.timeout_s:
            self.stats.reconnects += 1
            log.warning("no NatNet packets from %s for %.1f s: connecting again", o.server,
                        now - self._last_rx)
            self._forget()
        if self.server_info is None and now >= self._next_connect:
            self._send(nn.connect_request())
            self._next_connect = now + o.retry_s
        elif self.version is not None and self.model is None and now >= self._next_modeldef:
            self._request_model(now)
        if not o.multicast and self.server_info is not None and now >= self._next_keepalive:
            self._send(nn.keepalive_request())
            self._next_keepalive = now + o.keepalive_s
        if (self.version is None and self._waiting_since is not None and not self._waiting_warned
                and now - self._waiting_since > 5.0):
            self._waiting_warned = True
            log.warning("NatNet frames arrive but no NAT_SERVERINFO answers from %s:%d for %.0f s: check "
                        "--server / --command-port and the firewall, or give --natnet-version", o.server,
                        o.command_port, now - self._waiting_since)
        if o.report_s > 0 and now >= self._next_report:
            self.stats.tick_rate(now)
            log.info("NatNet %s", self.stats.line())
            self._next_report = now + o.report_s

    def _forget(self) -> None:
        self.server_info = None
        self.version = self.opts.version
        self.model = None
        self.last_frame = None
        self._heard = False
        self._next_connect = 0.0

    def _request_model(self, now: float) -> None:
        if now >= self._next_modeldef:
            self._send(nn.model_def_request())
            self._next_modeldef = now + self.opts.retry_s

    # ------------------------------------------------------------------ packets
    def handle(self, data: bytes, addr: tuple[str, int], t_rx: float) -> None:
        """One datagram; never raises (bad input is counted and logged, rate-limited)."""
        if addr[0] != self._server_ip:
            return  # someone else on the group or port
        self._last_rx = t_rx
        self._heard = True
        try:
            self._handle(data, t_rx)
        except nn.NatNetError as exc:
            self._bad(str(exc), t_rx)
        except Exception as exc:  # a decoder bug must not stop the stream either
            self._bad(f"{type(exc).__name__}: {exc}", t_rx)

    def _bad(self, why: str, now: float) -> None:
        self.stats.malformed += 1
        self._bad_since_log += 1
        if now >= self._next_bad_log:
            n = self._bad_since_log - 1
            more = f" ({n} more since the last report)" if n else ""
            log.warning("NatNet packet skipped: %s%s", why, more)
            self._bad_since_log = 0
            self._next_bad_log = now + 5.0

    def _handle(self, data: bytes, t_rx: float) -> None:
        msg_id, payload = nn.split_packet(data)
        if msg_id == nn.NAT_FRAMEOFDATA:
            self.stats.packets += 1
            self._frame(payload, t_rx)
        elif msg_id == nn.NAT_MODELDEF:
            if self.version is None:
                return
            md = nn.decode_model_def(payload, self.version)
            first = self.model is None
            changed = self.model != md.rigid_bodies
            self.model = dict(md.rigid_bodies)
            if changed:
                names = sorted(self.model.values())
                shown = ", ".join(names[:12]) + (" …" if len(names) > 12 else "")
                log.info("NatNet model definitions: %d rigid bodies (%s)%s", len(names), shown,
                         "" if first else " (changed)")
                for name in names:
                    self.body_map.lookup(name)  # one warning now for each body the map does not list
        elif msg_id == nn.NAT_SERVERINFO:
            info = nn.decode_server_info(payload)
            if self.opts.version is None:
                try:
                    nn.check_version(info.version)
                except nn.NatNetError as exc:
                    if not self._version_error_logged:
                        log.error("%s: %s %s", exc, info.app_name, ".".join(map(str, info.app_version)))
                        self._version_error_logged = True
                    return
            first = self.server_info is None
            self.server_info = info
            self.version = self.opts.version or info.version
            if first:
                log.info("connected to %s %s, NatNet %d.%d, clock %s Hz, %s", info.app_name,
                         ".".join(map(str, info.app_version)), *self.version, info.clock_hz,
                         f"multicast {info.multicast_group}:{info.data_port}" if info.multicast
                         else f"unicast from port {info.data_port}")
                self._next_modeldef = 0.0
                self._request_model(t_rx)
        elif msg_id in (nn.NAT_RESPONSE, nn.NAT_MESSAGESTRING, nn.NAT_UNRECOGNIZED_REQUEST, nn.NAT_KEEPALIVE,
                        nn.NAT_DISCONNECT):
            pass
        else:
            raise nn.NatNetError(f"unknown NatNet message id {msg_id}")

    def _frame(self, payload, t_rx: float) -> None:
        if self.version is None:
            self.stats.waiting += 1
            if self._waiting_since is None:
                self._waiting_since = t_rx
            return
        fr = nn.decode_frame(payload, self.version)
        model = self.model
        if model is None or fr.models_changed or any(rb.id not in model for rb in fr.rigid_bodies):
            self._request_model(t_rx)
            if model is None:
                self.stats.waiting += 1
                return
        fn = fr.frame_number
        if fn < 0:
            raise nn.NatNetError(f"negative frame number {fn}")
        last = self.last_frame
        if last is not None:
            if fn <= last:
                if last - fn <= REORDER_WINDOW:
                    self.stats.duplicates += 1
                    return
                self.stats.restarts += 1
                log.info("NatNet frame counter restarted: %d → %d", last, fn)
            elif fn > last + 1:
                self.stats.dropped += fn - last - 1
        self.last_frame = fn
        latency = fr.latency_s(self.server_info.clock_hz if self.server_info else None)
        stamp = t_rx - latency if latency is not None and latency <= MAX_LATENCY_S else t_rx
        poses = [(model[rb.id], rb.position, rb.orientation, rb.valid)
                 for rb in fr.rigid_bodies if rb.id in model]
        self.sink(self.builder.build(fn, stamp, poses))
        self.stats.frames += 1
