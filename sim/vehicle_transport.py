"""The simulated vehicle's links: where its MAVLink bytes go and come from.

- :class:`UdpTransport`: pymavlink's own UDP connection (``udpout:HOST:PORT`` / ``udpin:…``).
- :class:`TcpServerTransport`: a TCP server as ArduPilot SITL serves it (``tcpin:HOST:PORT``;
  port 0 picks a free one): one GCS at a time, a new connection replaces the old, and the port
  stops listening while the vehicle is down.

Both give the vehicle ``mav`` (the encoder it sends with), ``recv()`` (the messages received
since the last call), ``url_for_gcs``, ``listen()`` / ``stop_listening()`` / ``drop_peer()``
(no-ops for UDP) and ``close()``.
"""

from __future__ import annotations

import errno
import select
import socket
from typing import Any

from asfm.drivers.mavlink.link import mavutil, open_connection

_M = mavutil.mavlink


class UdpTransport:
    """pymavlink's own UDP connection."""

    def __init__(self, url: str, system_id: int, component_id: int) -> None:
        self.conn = open_connection(url, source_system=system_id, source_component=component_id)
        self.mav = self.conn.mav
        self.url_for_gcs = url

    def recv(self) -> list[Any]:
        out = []
        for _ in range(1000):
            msg = self.conn.recv_msg()
            if msg is None:
                break
            out.append(msg)
        return out

    def close(self) -> None:
        self.conn.close()

    def drop_peer(self) -> None:
        pass

    def listen(self) -> None:
        pass

    def stop_listening(self) -> None:
        pass


class TcpServerTransport:
    """A TCP server as ArduPilot SITL's serial0 (``tcpin:HOST:PORT``): one GCS at a time.

    Writes go to the connected GCS (blocking up to 0.5 s, then it is dropped as ArduPilot's
    TCP port does with a client that does not read); with none connected they are discarded.
    """

    def __init__(self, url: str, system_id: int, component_id: int) -> None:
        host, _, port_s = url.removeprefix("tcpin:").rpartition(":")
        try:
            self.addr = (host or "127.0.0.1", int(port_s))
        except ValueError:
            raise ValueError(f"TCP server url must be tcpin:HOST:PORT, got {url!r}") from None
        self.mav = _M.MAVLink(self, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        self._parser = _M.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._parser.robust_parsing = True
        self._listener: socket.socket | None = None
        self._client: socket.socket | None = None
        self.connections = 0
        self.listen()
        self.port = self.addr[1]
        self.url_for_gcs = f"tcp:{self.addr[0]}:{self.port}"

    def listen(self) -> None:
        if self._listener is not None:
            return
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(self.addr)
        s.listen(4)
        s.setblocking(False)
        self.addr = s.getsockname()[:2]  # port 0 → the one picked, kept across reboots
        self._listener = s

    def stop_listening(self) -> None:
        """The process is gone: nobody listens, the connected GCS sees the connection closed."""
        self.drop_peer()
        if self._listener is not None:
            self._listener.close()
            self._listener = None

    def drop_peer(self) -> None:
        if self._client is not None:
            try:
                self._client.close()
            except OSError:
                pass
            self._client = None
            self._parser = _M.MAVLink(None, srcSystem=self.mav.srcSystem, srcComponent=self.mav.srcComponent)
            self._parser.robust_parsing = True

    def write(self, buf: bytes) -> None:  # the MAVLink encoder's file
        c = self._client
        if c is None:
            return
        try:
            c.settimeout(0.5)
            c.sendall(buf)
        except OSError:
            self.drop_peer()

    def recv(self) -> list[Any]:
        if self._listener is not None:
            try:
                conn, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                conn = None
            except OSError:
                conn = None
            if conn is not None:
                self.drop_peer()  # a new GCS replaces the old one
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self._client = conn
                self.connections += 1
        c = self._client
        out: list[Any] = []
        if c is None:
            return out
        for _ in range(64):
            try:
                r, _, _ = select.select([c], [], [], 0)
                if not r:
                    break
                data = c.recv(65536)
            except OSError as e:
                if e.errno in (errno.EAGAIN, errno.EWOULDBLOCK):
                    break
                self.drop_peer()
                break
            if not data:
                self.drop_peer()
                break
            msgs = self._parser.parse_buffer(data)
            if msgs:
                out.extend(msgs)
        return out

    def close(self) -> None:
        self.stop_listening()
