"""The pymavlink connection, run in its own threads so that the asyncio loop never waits on it.

Threads (all daemon threads, stopped by :meth:`Link.close`):

- ``mavlink-conn``: opens the connection, and after it breaks (TCP closed or reset, serial
  device gone) opens it again with a back-off from ``reconnect_min_s`` doubling to
  ``reconnect_max_s``. A refused or failed attempt is logged once, then summarised every
  ``log_summary_s``; never a traceback.
- ``mavlink-rx``: waits on the link's file descriptor and hands every decoded message to
  ``on_message`` (called in this thread: keep it short, never block).
- ``mavlink-tx`` (TCP and serial only): writes the bounded send queue to the stream. UDP needs
  none: its socket is non-blocking and a datagram is written whole or not at all.
- ``mavlink-hb``: sends the GCS HEARTBEAT (MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID) at
  ``gcs_heartbeat_rate_hz`` while ``gcs_healthy`` is set.
- ``mavlink-wd``: the vehicle watchdog. No vehicle HEARTBEAT for ``heartbeat_timeout_s`` →
  ``on_link_state("lost")``; so does a vehicle that was streaming (between its last two
  heartbeats no gap in its messages longer than half ``stream_silence_s``) falling silent for
  ``stream_silence_s`` (0: off), since a link that goes quiet without closing (a radio out of
  range, a relay gone silent) is otherwise noticed only at the heartbeat timeout, after the
  autopilot's own link-loss failsafe has long acted; and the stream closing, at once; the next
  HEARTBEAT → ``"restored"``; the first ever → ``"connected"``. Nothing it does can wait on a send. Open but
  no autopilot HEARTBEAT yet (a UDP link binds with nobody there): one "waiting for the
  autopilot's first HEARTBEAT on URL" line after ``heartbeat_timeout_s``, then one every
  ``log_summary_s``.

``send`` never blocks its caller: it encodes under a lock held only for the encoding (pymavlink's
sequence counter is not thread-safe) and then writes one datagram on a non-blocking socket, or
appends to the ``tx_queue_len`` queue of the writer thread. A message that cannot go (link
down, queue full, lock busy for more than ``send_lock_wait_s``) is dropped and counted.

Connection strings are pymavlink's (``udpin:HOST:PORT``, ``udpout:HOST:PORT``, ``tcp:HOST:PORT``,
``tcpin:…``), plus ``DEVICE,BAUD`` for a serial port (``/dev/ttyUSB0,921600``).
"""

from __future__ import annotations

import collections
import errno
import logging
import os
import select
import threading
import time
from collections.abc import Callable
from typing import Any

# MAVLink 2 is needed for ODOMETRY (id 331) and message extensions; pymavlink picks the wire
# version from this variable when a dialect is loaded.
os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

log = logging.getLogger(__name__)

_M = mavutil.mavlink
MAV_TYPE_GCS = _M.MAV_TYPE_GCS
MAV_AUTOPILOT_INVALID = _M.MAV_AUTOPILOT_INVALID
MAV_STATE_ACTIVE = _M.MAV_STATE_ACTIVE
MAV_COMP_ID_MISSIONPLANNER = _M.MAV_COMP_ID_MISSIONPLANNER
# Heartbeats from these vehicle types are other ground stations, gimbals, cameras, … not the autopilot.
_NOT_AUTOPILOT_TYPES = {
    _M.MAV_TYPE_GCS,
    _M.MAV_TYPE_ONBOARD_CONTROLLER,
    _M.MAV_TYPE_GIMBAL,
    _M.MAV_TYPE_ADSB,
    _M.MAV_TYPE_CAMERA,
    _M.MAV_TYPE_CHARGING_STATION,
}

LinkStateCallback = Callable[[str], None]
MessageCallback = Callable[[Any], None]


def _fill_unknown_header(msg: Any) -> None:
    """pymavlink gives a message its dialect lacks (PX4's EVENT in 2.4.50) an empty header: fill
    in the sender from the MAVLink 2 frame it keeps in ``data``, so that the driver's filters by
    system and component apply to it as to any other message."""
    data = msg.data
    # MAVLink 2 header: magic, len, incompat and compat flags, seq, sysid, compid, msgid (3 bytes).
    if len(data) >= _M.HEADER_LEN_V2 and data[0] == _M.PROTOCOL_MARKER_V2:
        msg._header = _M.MAVLink_header(int.from_bytes(bytes(data[7:10]), "little"), data[2], data[3],
                                        data[1], data[4], data[5], data[6])


class _PeerClosed(ConnectionError):
    """The stream's other end went away (EOF, reset, broken pipe)."""


class _Tcp(mavutil.mavtcp):
    """pymavlink's TCP client with its own reconnect logic removed: a closed or reset connection
    raises :class:`_PeerClosed` in the thread that saw it (pymavlink would print and, with
    ``autoreconnect``, block retrying under the caller's lock); :class:`Link` reconnects."""

    def handle_disconnect(self) -> None:
        raise _PeerClosed("connection reset by the autopilot")

    def handle_eof(self) -> None:
        raise _PeerClosed("connection closed by the autopilot")

    def reconnect(self) -> None:
        return None


def _parse_url(url: str) -> tuple[str, int | None]:
    """(pymavlink device, serial baud or None); ValueError naming what is wrong."""
    if not url or not isinstance(url, str):
        raise ValueError(f"MAVLink url must be a non-empty string, got {url!r}")
    if "," in url and ":" not in url.split(",", 1)[0][:7]:
        device, baud_s = url.rsplit(",", 1)
        try:
            return device, int(baud_s)
        except ValueError:
            raise ValueError(f"MAVLink url {url!r}: baud after ',' must be an integer") from None
    if url.startswith("tcp:"):
        host, _, port = url[4:].rpartition(":")
        if not host or not port.isdigit():
            raise ValueError(f"MAVLink url {url!r}: expected tcp:HOST:PORT")
    return url, None


def is_stream_url(url: str) -> bool:
    """TCP and serial links are byte streams (writer thread, reconnect); UDP is datagrams."""
    device, baud = _parse_url(url)
    return baud is not None or device.startswith(("tcp:", "tcpin:")) or not device.startswith("udp")


def open_connection(url: str, *, source_system: int, source_component: int, baud: int = 57600) -> Any:
    """Open a pymavlink connection (MAVLink 2, ardupilotmega dialect, a superset of common): one
    attempt, no pymavlink auto-reconnect. ValueError for a malformed url, ConnectionError if the
    other end is not there (refused, no such device)."""
    device, serial_baud = _parse_url(url)
    os.environ["MAVLINK20"] = "1"
    try:
        if device.startswith("tcp:"):
            mavutil.set_dialect("ardupilotmega")
            # retries=0: one connect() and no sleep (pymavlink sleeps 1 s between retries).
            return _Tcp(device[4:], source_system=source_system, source_component=source_component, retries=0)
        return mavutil.mavlink_connection(
            device,
            baud=serial_baud or baud,
            source_system=source_system,
            source_component=source_component,
            dialect="ardupilotmega",
            autoreconnect=False,
        )
    except ValueError:
        raise
    except Exception as e:  # pymavlink raises many types (OSError, SerialException, …)
        reason = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
        raise ConnectionError(f"cannot open MAVLink link {url!r}: {reason}") from e


class _Summary:
    """One problem logged once, then at most once per ``period_s`` with how often it recurred."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self.count = 0
        self._since_log = 0
        self._last_log_s = -float("inf")

    def __call__(self, level: int, text: str) -> None:
        self.count += 1
        self._since_log += 1
        now = time.monotonic()
        if self.count == 1:
            log.log(level, "%s", text)
        elif now - self._last_log_s >= self.period_s:
            log.log(level, "%s (%d times in the last %.0f s)", text, self._since_log, self.period_s)
        else:
            return
        self._last_log_s = now
        self._since_log = 0

    def reset(self) -> int:
        n, self.count, self._since_log, self._last_log_s = self.count, 0, 0, -float("inf")
        return n


class _StreamWriter:
    """The pymavlink encoder's ``file`` for stream links: appends whole packets to a bounded queue."""

    def __init__(self, link: Link) -> None:
        self.link = link

    def write(self, buf: bytes) -> None:
        self.link._enqueue(bytes(buf))


class Link:
    """A MAVLink connection with reconnects, a writer, a GCS heartbeat and a vehicle-heartbeat watchdog."""

    def __init__(
        self,
        url: str,
        *,
        on_message: MessageCallback,
        on_link_state: LinkStateCallback,
        source_system: int = 255,
        source_component: int = MAV_COMP_ID_MISSIONPLANNER,
        heartbeat_timeout_s: float = 3.0,
        stream_silence_s: float = 0.0,
        gcs_heartbeat_rate_hz: float = 1.0,
        target_system: int | None = None,
        reconnect_min_s: float = 0.5,
        reconnect_max_s: float = 2.0,
        tx_queue_len: int = 256,
        write_stall_s: float = 1.0,
        send_lock_wait_s: float = 0.002,
        log_summary_s: float = 30.0,
    ) -> None:
        _parse_url(url)
        if not 1 <= source_system <= 255:
            raise ValueError(f"source_system must be 1..255, got {source_system}")
        if heartbeat_timeout_s <= 0:
            raise ValueError(f"heartbeat_timeout_s must be > 0, got {heartbeat_timeout_s}")
        if not stream_silence_s >= 0:
            raise ValueError(f"stream_silence_s must be >= 0, got {stream_silence_s}")
        if gcs_heartbeat_rate_hz <= 0:
            raise ValueError(f"gcs_heartbeat_rate_hz must be > 0, got {gcs_heartbeat_rate_hz}")
        if not 0 < reconnect_min_s <= reconnect_max_s:
            raise ValueError(
                f"need 0 < reconnect_min_s <= reconnect_max_s, got {reconnect_min_s}, {reconnect_max_s}"
            )
        if tx_queue_len < 1:
            raise ValueError(f"tx_queue_len must be >= 1, got {tx_queue_len}")
        self.url = url
        self.stream = is_stream_url(url)
        self.source_system = source_system
        self.source_component = source_component
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self.stream_silence_s = float(stream_silence_s)
        self.gcs_heartbeat_period_s = 1.0 / float(gcs_heartbeat_rate_hz)
        self.reconnect_min_s = float(reconnect_min_s)
        self.reconnect_max_s = float(reconnect_max_s)
        self.write_stall_s = float(write_stall_s)
        self.send_lock_wait_s = float(send_lock_wait_s)
        self._on_message = on_message
        self._on_link_state = on_link_state
        # Encoding only (no file, no sequence numbers): usable whether or not the link is open.
        self._encoder = _M.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self._conn: Any = None
        self._conn_gen = 0  # incremented on every (re)open: the reader notices a new connection
        self._send_lock = threading.Lock()
        self._state_lock = threading.Lock()  # lost/restored decided by several threads
        self._stop = threading.Event()
        self._wake_conn = threading.Event()
        self._tx: collections.deque[tuple[int, bytes]] = collections.deque()
        self._tx_len = int(tx_queue_len)
        self._tx_ready = threading.Condition(threading.Lock())
        self._threads: list[threading.Thread] = []
        self._log_connect = _Summary(log_summary_s)
        self._log_rx = _Summary(log_summary_s)
        self._log_tx = _Summary(log_summary_s)
        self._log_dropped = _Summary(log_summary_s)
        self.log_summary_s = float(log_summary_s)
        self._waiting_logged_s: float | None = None  # monotonic time of the last "waiting" line
        self.gcs_healthy = True
        self.target_system: int | None = target_system
        self.target_component: int = 1
        self.autopilot_id: int | None = None
        self.vehicle_type: int | None = None
        self.last_heartbeat_s: float | None = None  # monotonic time of the last vehicle HEARTBEAT
        self.last_vehicle_rx_s: float | None = None  # … of the last message of any kind from it
        self._rx_gap_max_s = 0.0  # the longest gap between its messages since its last HEARTBEAT
        self.streaming = False  # no gap over half stream_silence_s between its last two heartbeats
        self.lost = False
        self.open_since_s: float | None = None  # monotonic time the current connection opened
        self._ever_open = False
        self.counters: dict[str, int] = {
            "rx_messages": 0,
            "rx_bad_data": 0,
            "rx_errors": 0,
            "rx_vehicle_heartbeats": 0,
            "tx_messages": 0,
            "tx_errors": 0,
            "tx_dropped_link_down": 0,
            "tx_dropped_queue_full": 0,
            "tx_dropped_lock_busy": 0,
            "gcs_heartbeats_sent": 0,
            "link_lost": 0,
            "connect_attempts": 0,
            "connect_failures": 0,
            "reconnects": 0,
            "transport_closed": 0,
        }

    # ------------------------------------------------------------------ lifecycle

    @property
    def mav(self) -> Any:
        """pymavlink's MAVLink encoder (use its ``*_encode`` methods, then :meth:`send`); always
        available, open link or not."""
        return self._encoder

    @property
    def connected(self) -> bool:
        return self.last_heartbeat_s is not None and not self.lost

    @property
    def is_open(self) -> bool:
        return self._conn is not None

    def open(self) -> None:
        """One attempt to open the connection (may block briefly for TCP/serial: call from a worker
        thread). ValueError for a bad url, ConnectionError if nothing answers."""
        self.counters["connect_attempts"] += 1
        conn = open_connection(
            self.url, source_system=self.source_system, source_component=self.source_component
        )
        self._install(conn)

    def _install(self, conn: Any) -> None:
        if self.stream:
            conn.mav.file = _StreamWriter(self)  # packets to the writer thread, never a blocking write
        with self._tx_ready:
            self._tx.clear()
        self._conn_gen += 1
        self.open_since_s = time.monotonic()
        self._conn = conn
        with self._tx_ready:
            self._tx_ready.notify_all()

    def start(self) -> None:
        """Start the threads. If the connection is not open yet, the connection thread opens it
        (and keeps trying): a ground station may start before its vehicle."""
        self._stop.clear()
        threads = [("mavlink-conn", self._conn_loop), ("mavlink-rx", self._reader),
                   ("mavlink-hb", self._heartbeat_loop), ("mavlink-wd", self._watchdog_loop)]
        if self.stream:
            threads.append(("mavlink-tx", self._writer))
        for name, fn in threads:
            t = threading.Thread(target=fn, name=f"{name}:{self.url}", daemon=True)
            t.start()
            self._threads.append(t)

    def close(self) -> None:
        self._stop.set()
        self._wake_conn.set()
        with self._tx_ready:
            self._tx_ready.notify_all()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=2.0)
        self._threads.clear()
        conn, self._conn = self._conn, None
        if conn is not None:
            try:
                conn.close()
            except Exception:  # closing a dead serial port/socket must not mask the caller's error
                log.debug("error closing %s", self.url, exc_info=True)

    # ------------------------------------------------------------------ sending

    def send(self, msg: Any) -> float | None:
        """Send an encoded message without blocking; the monotonic time it was handed to the OS
        (UDP) or queued for the writer (TCP, serial), or None if it was dropped."""
        conn = self._conn
        if conn is None:
            self.counters["tx_dropped_link_down"] += 1
            return None
        if not self._send_lock.acquire(timeout=self.send_lock_wait_s):
            self.counters["tx_dropped_lock_busy"] += 1
            return None
        try:
            conn.mav.send(msg)  # UDP: one sendto on a non-blocking socket; stream: _StreamWriter
            t = time.monotonic()
        except Exception as e:  # UDP errors are swallowed by pymavlink itself; anything else: count
            self.counters["tx_errors"] += 1
            self._log_tx(logging.WARNING, f"MAVLink send failed on {self.url}: {e}")
            return None
        finally:
            self._send_lock.release()
        self.counters["tx_messages"] += 1
        return t

    def _enqueue(self, buf: bytes) -> None:
        with self._tx_ready:
            if len(self._tx) >= self._tx_len:
                self.counters["tx_dropped_queue_full"] += 1
                self._log_dropped(logging.WARNING, f"MAVLink send queue full on {self.url}: dropping")
                return
            self._tx.append((self._conn_gen, buf))
            self._tx_ready.notify()

    def send_gcs_heartbeat(self) -> float | None:
        msg = self._encoder.heartbeat_encode(MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE)
        t = self.send(msg)
        if t is not None:
            self.counters["gcs_heartbeats_sent"] += 1
        return t

    # ------------------------------------------------------------------ connection

    def try_open(self) -> bool:
        """One attempt to open the link; a failure is logged (once, then summarised), not raised.
        ValueError (a malformed url) is raised: retrying cannot fix it."""
        try:
            self.open()
        except ValueError:
            raise
        except (ConnectionError, OSError) as e:
            self.counters["connect_failures"] += 1
            self._log_connect(
                logging.WARNING,
                f"MAVLink: {e}; waiting for the autopilot, retrying every "
                f"{self.reconnect_min_s:g}–{self.reconnect_max_s:g} s",
            )
            return False
        except Exception as e:  # anything else pymavlink may raise: keep trying, say what it was
            self.counters["connect_failures"] += 1
            self._log_connect(logging.ERROR, f"MAVLink: opening {self.url} failed: {e!r}; retrying")
            return False
        n = self._log_connect.reset()
        if self._ever_open:
            self.counters["reconnects"] += 1
        if n or self._ever_open:
            log.info("MAVLink link %s open%s", self.url, f" after {n} failed attempt(s)" if n else " again")
        self._ever_open = True
        return True

    def _conn_loop(self) -> None:
        backoff = self.reconnect_min_s
        while not self._stop.is_set():
            if self._conn is not None:
                self._wake_conn.wait(0.2)
                self._wake_conn.clear()
                backoff = self.reconnect_min_s
                continue
            if not self.try_open():
                self._stop.wait(backoff)
                backoff = min(backoff * 2.0, self.reconnect_max_s)

    def _drop(self, conn: Any, reason: str) -> None:
        """The stream broke: close it, declare the vehicle lost at once, let the connection thread reopen."""
        if self._conn is not conn:
            return
        self._conn = None
        self.counters["transport_closed"] += 1
        log.warning("MAVLink link %s down: %s; reconnecting in the background", self.url, reason)
        try:
            conn.close()
        except Exception:
            log.debug("error closing %s", self.url, exc_info=True)
        with self._tx_ready:
            self.counters["tx_dropped_link_down"] += len(self._tx)
            self._tx.clear()
        self._declare_lost()
        self._wake_conn.set()

    # ------------------------------------------------------------------ threads

    def _writer(self) -> None:
        while not self._stop.is_set():
            with self._tx_ready:
                while not self._tx and not self._stop.is_set():
                    self._tx_ready.wait(0.2)
                if self._stop.is_set():
                    return
                gen, buf = self._tx.popleft()
            conn = self._conn
            if conn is None or gen != self._conn_gen:
                self.counters["tx_dropped_link_down"] += 1
                continue
            try:
                self._write_all(conn, buf)
            except (OSError, _PeerClosed) as e:
                self.counters["tx_errors"] += 1
                self._drop(conn, f"write failed: {getattr(e, 'strerror', None) or e}")
            except Exception as e:
                self.counters["tx_errors"] += 1
                self._log_tx(logging.WARNING, f"MAVLink write failed on {self.url}: {e!r}")

    def _write_all(self, conn: Any, buf: bytes) -> None:
        if not isinstance(conn, _Tcp):  # serial (pyserial writes whole buffers), tcpin: pymavlink's
            conn.write(buf)
            return
        port = conn.port
        view = memoryview(buf)
        deadline = time.monotonic() + self.write_stall_s
        while view:
            try:
                n = port.send(view)
            except (BlockingIOError, InterruptedError):
                n = 0
            except OSError as e:
                if e.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
                    n = 0
                else:
                    raise
            view = view[n:]
            if view:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise _PeerClosed(f"the autopilot has not read for {self.write_stall_s:g} s")
                select.select([], [port], [], min(left, 0.05))

    def _is_vehicle_heartbeat(self, msg: Any) -> bool:
        if msg.autopilot == MAV_AUTOPILOT_INVALID or msg.type in _NOT_AUTOPILOT_TYPES:
            return False
        src = msg.get_srcSystem()
        if self.target_system is None:
            self.target_system = src
            self.target_component = msg.get_srcComponent()
        elif self.autopilot_id is None and src == self.target_system:
            self.target_component = msg.get_srcComponent()
        return src == self.target_system and msg.get_srcComponent() == self.target_component

    def _reader(self) -> None:
        while not self._stop.is_set():
            conn = self._conn
            if conn is None:
                self._stop.wait(0.02)
                continue
            try:
                if not conn.select(0.05):
                    continue
                while conn is self._conn:
                    msg = conn.recv_msg()
                    if msg is None:
                        break
                    self._handle(msg)
            except _PeerClosed as e:
                self._drop(conn, str(e))
            except (OSError, ValueError) as e:  # ValueError: select on a socket closed under us
                if self._stop.is_set() or conn is not self._conn:
                    continue
                self.counters["rx_errors"] += 1
                if self.stream:
                    self._drop(conn, f"read failed: {getattr(e, 'strerror', None) or e}")
                else:  # a UDP socket stays bound: ICMP errors and the like are reported, not fatal
                    self._log_rx(logging.WARNING, f"MAVLink read error on {self.url}: {e}")
                    self._stop.wait(0.05)
            except Exception as e:
                # A malformed packet must not kill the reader for good, nor flood the log.
                if self._stop.is_set():
                    return
                self.counters["rx_errors"] += 1
                self._log_rx(logging.WARNING, f"MAVLink reader error on {self.url}: {e!r}")
                log.debug("reader error", exc_info=True)
                self._stop.wait(0.05)

    def _handle(self, msg: Any) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.counters["rx_bad_data"] += 1
            return
        self.counters["rx_messages"] += 1
        if isinstance(msg, _M.MAVLink_unknown):
            _fill_unknown_header(msg)
        if mtype == "HEARTBEAT" and self._is_vehicle_heartbeat(msg):
            self.counters["rx_vehicle_heartbeats"] += 1
            with self._state_lock:
                first = self.last_heartbeat_s is None
                restored = self.lost
                self.autopilot_id = msg.autopilot
                self.vehicle_type = msg.type
                now = time.monotonic()
                gap = self._rx_gap(now)
                self.streaming = not first and gap <= 0.5 * self.stream_silence_s
                self.last_heartbeat_s = self.last_vehicle_rx_s = now
                self._rx_gap_max_s = 0.0
                self.lost = False
            # Hand the message on first so that the state the callback reads includes it.
            self._on_message(msg)
            if first:
                if self._waiting_logged_s is not None and self.open_since_s is not None:
                    log.info("MAVLink: autopilot heard on %s after %.0f s", self.url,
                             time.monotonic() - self.open_since_s)
                self._notify("connected")
            elif restored:
                log.info("MAVLink: vehicle heartbeat back on %s", self.url)
                self._notify("restored")
            return
        if msg.get_srcSystem() == self.target_system and msg.get_srcComponent() == self.target_component:
            now = time.monotonic()
            self._rx_gap_max_s = self._rx_gap(now)
            self.last_vehicle_rx_s = now
        self._on_message(msg)

    def _rx_gap(self, now: float) -> float:
        """The longest gap between the vehicle's messages since its last HEARTBEAT, up to now."""
        last = self.last_vehicle_rx_s
        return self._rx_gap_max_s if last is None else max(self._rx_gap_max_s, now - last)

    def _notify(self, state: str) -> None:
        try:
            self._on_link_state(state)
        except Exception:
            log.exception("link state callback failed (%s)", state)

    def _declare_lost(self, why: str = "") -> None:
        with self._state_lock:
            lost = self.last_heartbeat_s is not None and not self.lost
            if lost:
                self.lost = True
                self.counters["link_lost"] += 1
        if lost:
            log.warning("MAVLink: vehicle lost on %s%s", self.url, f" ({why})" if why else "")
            self._notify("lost")

    def _heartbeat_loop(self) -> None:
        next_hb = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                if self.gcs_healthy and self._conn is not None:
                    self.send_gcs_heartbeat()
                # Fixed grid, no drift; after a stall skip missed beats instead of bursting.
                next_hb += self.gcs_heartbeat_period_s
                if next_hb < now:
                    next_hb = now + self.gcs_heartbeat_period_s
            self._stop.wait(min(max(next_hb - time.monotonic(), 0.0), 0.05))

    def _say_waiting(self, now: float) -> None:
        """Open but no autopilot HEARTBEAT yet: say so once ``heartbeat_timeout_s`` after opening,
        then every ``log_summary_s``. A UDP link binds whether or not anyone is there (``asfm run``
        before PX4 over udpin), so nothing else would tell the operator what the daemon waits for."""
        since = self.open_since_s
        if self.last_heartbeat_s is not None or since is None or self._conn is None:
            return
        waited = now - since
        last = self._waiting_logged_s
        if waited < self.heartbeat_timeout_s or (last is not None and now - last < self.log_summary_s):
            return
        self._waiting_logged_s = now
        heard = self.counters["rx_messages"]
        other = f"; {heard} other MAVLink message(s) heard, none an autopilot's HEARTBEAT" if heard else ""
        log.warning("MAVLink: waiting for the autopilot's first HEARTBEAT on %s (%s%s)", self.url,
                    "nothing heard yet" if last is None else f"still nothing after {waited:.0f} s", other)

    def _watchdog_loop(self) -> None:
        period = min(0.02, self.heartbeat_timeout_s / 10.0)
        while not self._stop.wait(period):
            self._say_waiting(time.monotonic())
            last, now = self.last_heartbeat_s, time.monotonic()
            if last is None or self.lost:
                continue
            if now - last > self.heartbeat_timeout_s:
                self._declare_lost(f"no heartbeat for {now - last:.1f} s")
            elif (self.stream_silence_s > 0 and self.streaming and self.last_vehicle_rx_s is not None
                  and now - self.last_vehicle_rx_s > self.stream_silence_s):
                self._declare_lost(f"its streams silent for {now - self.last_vehicle_rx_s:.1f} s")


__all__ = ["Link", "open_connection", "is_stream_url", "MAV_TYPE_GCS", "MAV_AUTOPILOT_INVALID"]
