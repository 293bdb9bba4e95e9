"""systemd notify protocol: one datagram per message to ``$NOTIFY_SOCKET``.

``READY=1`` once the daemon is up, ``STATUS=…`` on every state change, ``WATCHDOG=1`` at half
of ``$WATCHDOG_USEC`` from the event loop itself (so a stuck loop gets the service restarted),
``STOPPING=1`` on shutdown. Without ``$NOTIFY_SOCKET`` (not under systemd) every call is a no-op.
Unlike the old ``sdnotify`` package, send errors are counted, not swallowed silently.
"""

from __future__ import annotations

import os
import socket


class Notifier:
    def __init__(self, env: dict[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        addr = env.get("NOTIFY_SOCKET", "")
        if addr.startswith("@"):  # abstract namespace
            addr = "\0" + addr[1:]
        self.address = addr or None
        usec = env.get("WATCHDOG_USEC", "")
        self.watchdog_period_s = int(usec) / 2e6 if usec.isdigit() and int(usec) > 0 else None
        self.errors = 0
        self._last_ping = -1e18
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) if self.address else None
        if self._sock is not None:
            # Called from the control loop: a receiver that falls behind (its datagram queue holds
            # only ~10) must cost a counted error, never a blocked loop.
            self._sock.setblocking(False)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def send(self, message: str) -> bool:
        if self._sock is None:
            return False
        try:
            self._sock.sendto(message.encode(), self.address)
            return True
        except OSError:
            self.errors += 1
            return False

    def ready(self, status: str = "") -> None:
        self.send("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def status(self, text: str) -> None:
        self.send(f"STATUS={text}")

    def stopping(self) -> None:
        self.send("STOPPING=1")

    def watchdog(self, now_s: float) -> None:
        """Ping if half the watchdog period has passed since the last ping."""
        if self.watchdog_period_s is not None and now_s - self._last_ping >= self.watchdog_period_s:
            self._last_ping = now_s
            self.send("WATCHDOG=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
