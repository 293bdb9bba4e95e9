"""The pymavlink connection, run in its own threads so that the asyncio loop never blocks.

- A reader thread waits on the link's file descriptor and hands every decoded message to
  ``on_message`` (called in the reader thread: keep it short, never block).
- A heartbeat thread sends the GCS HEARTBEAT (MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID) at
  ``gcs_heartbeat_rate_hz`` while ``gcs_healthy`` is set, and watches the vehicle's heartbeat:
  no vehicle HEARTBEAT for ``heartbeat_timeout_s`` → ``on_link_state("lost")``; the next one →
  ``"restored"``. The first ever → ``"connected"``.
- ``send`` serialises writes with a lock (pymavlink's sequence counter and buffers are not
  thread-safe) and returns the monotonic time at which the datagram was handed to the OS.

Connection strings are pymavlink's (``udpin:HOST:PORT``, ``udpout:HOST:PORT``, ``tcp:HOST:PORT``,
``tcpin:…``), plus ``DEVICE,BAUD`` for a serial port (``/dev/ttyUSB0,921600``).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from typing import Any

# MAVLink 2 is needed for ODOMETRY (id 331) and message extensions; pymavlink picks the wire
# version from this variable when a dialect is loaded.
os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

log = logging.getLogger(__name__)

MAV_TYPE_GCS = 6
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
MAV_COMP_ID_MISSIONPLANNER = 190
# Heartbeats from these vehicle types are other ground stations, gimbals, cameras, … not the autopilot.
_NOT_AUTOPILOT_TYPES = {6, 18, 26, 27, 30, 31}

LinkStateCallback = Callable[[str], None]
MessageCallback = Callable[[Any], None]


def open_connection(url: str, *, source_system: int, source_component: int, baud: int = 57600) -> Any:
    """Open a pymavlink connection (MAVLink 2, ardupilotmega dialect, a superset of common)."""
    if not url or not isinstance(url, str):
        raise ValueError(f"MAVLink url must be a non-empty string, got {url!r}")
    os.environ["MAVLINK20"] = "1"
    device = url
    if "," in url and ":" not in url.split(",", 1)[0][:7]:
        device, baud_s = url.rsplit(",", 1)
        try:
            baud = int(baud_s)
        except ValueError:
            raise ValueError(f"MAVLink url {url!r}: baud after ',' must be an integer") from None
    try:
        return mavutil.mavlink_connection(
            device,
            baud=baud,
            source_system=source_system,
            source_component=source_component,
            dialect="ardupilotmega",
            autoreconnect=True,
        )
    except Exception as e:  # pymavlink raises many types (OSError, SerialException, ValueError)
        raise ConnectionError(f"cannot open MAVLink link {url!r}: {e}") from e


class Link:
    """A MAVLink connection with a reader thread, a GCS heartbeat and a vehicle-heartbeat watchdog."""

    def __init__(
        self,
        url: str,
        *,
        on_message: MessageCallback,
        on_link_state: LinkStateCallback,
        source_system: int = 255,
        source_component: int = MAV_COMP_ID_MISSIONPLANNER,
        heartbeat_timeout_s: float = 3.0,
        gcs_heartbeat_rate_hz: float = 1.0,
        target_system: int | None = None,
    ) -> None:
        if not 1 <= source_system <= 255:
            raise ValueError(f"source_system must be 1..255, got {source_system}")
        if heartbeat_timeout_s <= 0:
            raise ValueError(f"heartbeat_timeout_s must be > 0, got {heartbeat_timeout_s}")
        if gcs_heartbeat_rate_hz <= 0:
            raise ValueError(f"gcs_heartbeat_rate_hz must be > 0, got {gcs_heartbeat_rate_hz}")
        self.url = url
        self.source_system = source_system
        self.source_component = source_component
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self.gcs_heartbeat_period_s = 1.0 / float(gcs_heartbeat_rate_hz)
        self._on_message = on_message
        self._on_link_state = on_link_state
        self._conn: Any = None
        self._send_lock = threading.Lock()
        self._state_lock = threading.Lock()  # lost/restored decided by two threads
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.gcs_healthy = True
        self.target_system: int | None = target_system
        self.target_component: int = 1
        self.autopilot_id: int | None = None
        self.vehicle_type: int | None = None
        self.last_heartbeat_s: float | None = None  # monotonic time of the last vehicle HEARTBEAT
        self.lost = False
        self.counters: dict[str, int] = {
            "rx_messages": 0,
            "rx_bad_data": 0,
            "rx_vehicle_heartbeats": 0,
            "tx_messages": 0,
            "tx_errors": 0,
            "gcs_heartbeats_sent": 0,
            "link_lost": 0,
        }

    # ------------------------------------------------------------------ lifecycle

    @property
    def mav(self) -> Any:
        """pymavlink's MAVLink encoder (use ``*_encode`` methods, then ``send``)."""
        if self._conn is None:
            raise RuntimeError("Link is not open")
        return self._conn.mav

    @property
    def connected(self) -> bool:
        return self.last_heartbeat_s is not None and not self.lost

    def open(self) -> None:
        """Open the connection (may block briefly for TCP/serial: call from a worker thread)."""
        self._conn = open_connection(
            self.url, source_system=self.source_system, source_component=self.source_component
        )

    def start(self) -> None:
        if self._conn is None:
            self.open()
        self._stop.clear()
        for name, fn in (("mavlink-rx", self._reader), ("mavlink-hb", self._heartbeat_loop)):
            t = threading.Thread(target=fn, name=f"{name}:{self.url}", daemon=True)
            t.start()
            self._threads.append(t)

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=2.0)
        self._threads.clear()
        if self._conn is not None:
            try:
                self._conn.close()
            except Exception:  # closing a dead serial port/socket must not mask the caller's error
                log.debug("error closing %s", self.url, exc_info=True)
            self._conn = None

    # ------------------------------------------------------------------ sending

    def send(self, msg: Any) -> float | None:
        """Send an encoded message; monotonic hand-off time, or None if the write failed."""
        conn = self._conn
        if conn is None:
            self.counters["tx_errors"] += 1
            return None
        try:
            with self._send_lock:
                conn.mav.send(msg)
                t = time.monotonic()
        except Exception:  # serial/TCP write errors; UDP errors are swallowed by pymavlink itself
            self.counters["tx_errors"] += 1
            log.debug("MAVLink send failed on %s", self.url, exc_info=True)
            return None
        self.counters["tx_messages"] += 1
        return t

    def send_gcs_heartbeat(self) -> float | None:
        msg = self.mav.heartbeat_encode(MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE)
        t = self.send(msg)
        if t is not None:
            self.counters["gcs_heartbeats_sent"] += 1
        return t

    # ------------------------------------------------------------------ threads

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
        conn = self._conn
        while not self._stop.is_set():
            try:
                if not conn.select(0.05):
                    continue
                while True:
                    msg = conn.recv_msg()
                    if msg is None:
                        break
                    self._handle(msg)
            except Exception:
                # A malformed packet or a closing socket must not kill the reader for good.
                if self._stop.is_set():
                    return
                log.warning("MAVLink reader error on %s", self.url, exc_info=True)
                self._stop.wait(0.05)

    def _handle(self, msg: Any) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.counters["rx_bad_data"] += 1
            return
        self.counters["rx_messages"] += 1
        if mtype == "HEARTBEAT" and self._is_vehicle_heartbeat(msg):
            self.counters["rx_vehicle_heartbeats"] += 1
            with self._state_lock:
                first = self.last_heartbeat_s is None
                restored = self.lost
                self.autopilot_id = msg.autopilot
                self.vehicle_type = msg.type
                self.last_heartbeat_s = time.monotonic()
                self.lost = False
            # Hand the message on first so that the state the callback reads includes it.
            self._on_message(msg)
            if first:
                self._notify("connected")
            elif restored:
                self._notify("restored")
            return
        self._on_message(msg)

    def _notify(self, state: str) -> None:
        try:
            self._on_link_state(state)
        except Exception:
            log.exception("link state callback failed (%s)", state)

    def _heartbeat_loop(self) -> None:
        next_hb = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                if self.gcs_healthy:
                    self.send_gcs_heartbeat()
                # Fixed grid, no drift; after a stall skip missed beats instead of bursting.
                next_hb += self.gcs_heartbeat_period_s
                if next_hb < now:
                    next_hb = now + self.gcs_heartbeat_period_s
            with self._state_lock:
                last = self.last_heartbeat_s
                lost = last is not None and not self.lost and now - last > self.heartbeat_timeout_s
                if lost:
                    self.lost = True
                    self.counters["link_lost"] += 1
            if lost:
                self._notify("lost")
            self._stop.wait(min(max(next_hb - time.monotonic(), 0.0), 0.02))


__all__ = ["Link", "open_connection", "MAV_TYPE_GCS", "MAV_AUTOPILOT_INVALID"]
