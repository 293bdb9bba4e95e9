"""What every part of the driver shares: the link, the asyncio loop it hands data to, the counters.

The link's reader thread runs the parts' message handlers; anything for the loop goes through
:meth:`Core.call_soon` (``call_soon_threadsafe``), which does nothing once the loop is closed.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import time
from collections.abc import Callable, Iterable
from typing import Any

from .link import Link


class Core:
    """The link, the loop (set by :meth:`bind`), the shared counters and the driver's clock."""

    def __init__(self, link: Link, url: str) -> None:
        self.link = link
        self.url = url
        self.loop: asyncio.AbstractEventLoop | None = None
        self.counters: dict[str, int] = collections.defaultdict(int)
        self._t0 = time.monotonic()

    def declare(self, names: Iterable[str]) -> None:
        """Counters that exist (as 0) before anything counted them, so telemetry always shows them."""
        for k in names:
            self.counters[k] += 0

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop

    def call_soon(self, fn: Callable[..., Any], *args: Any) -> None:
        """Run ``fn(*args)`` on the loop, from any thread; nothing once the loop is closed."""
        loop = self.loop
        if loop is None or loop.is_closed():
            return
        with contextlib.suppress(RuntimeError):  # closed between the check and the call
            loop.call_soon_threadsafe(fn, *args)

    @property
    def can_send(self) -> bool:
        """A vehicle was heard and the transport is open."""
        return self.link.target_system is not None and self.link.is_open

    def time_boot_ms(self) -> int:
        """This driver's own ms clock for the time_boot_ms fields it sends (wraps at 2³²)."""
        return int((time.monotonic() - self._t0) * 1000.0) & 0xFFFFFFFF
