"""Ask the kernel to keep CPU wake-up latency low while the daemon runs (PM QoS).

Between two control ticks the ground station's CPUs idle; waking from a deep idle state, and
running on caches other work has filled meanwhile, is what makes the first microseconds of a
tick slow (measured in ``bench/RESULTS.md``). Linux's PM QoS interface takes a request for a
maximum wake-up latency from any process that holds ``/dev/cpu_dma_latency`` open with a
32-bit value written to it; the request lasts exactly as long as the file stays open, and is
what the ``latency-performance`` profile of tuned and ``cyclictest`` use.

The device is root-only by default: ``deploy/99-asfm-cpu-latency.rules`` gives the service's
group write access. If the request cannot be made the daemon says why and runs without it.
"""

from __future__ import annotations

import logging
import os
import struct

log = logging.getLogger("asfm.daemon")

DEVICE = "/dev/cpu_dma_latency"


class CpuLatencyRequest:
    """Hold a request for at most ``max_us`` µs of CPU wake-up latency until :meth:`close`.

    ``max_us`` < 0 makes no request. :attr:`status` says what happened, for logs and status
    queries: ``"off"``, ``"held: ≤ N µs"`` or ``"not held: <reason>"``.
    """

    def __init__(self, max_us: int, device: str = DEVICE) -> None:
        self.max_us = int(max_us)
        self.device = device
        self._fd: int | None = None
        self.status = "off"

    def open(self) -> bool:
        """Make the request; True if it is held. Never raises on a refused request."""
        if self.max_us < 0 or self._fd is not None:
            return self._fd is not None
        try:
            fd = os.open(self.device, os.O_WRONLY)
        except OSError as exc:
            self.status = f"not held: cannot open {self.device}: {exc.strerror or exc}"
            log.warning("CPU latency request (control.cpu_latency_us = %d) %s", self.max_us, self.status)
            return False
        try:
            os.write(fd, struct.pack("i", self.max_us))
        except OSError as exc:
            os.close(fd)
            self.status = f"not held: writing {self.device}: {exc.strerror or exc}"
            log.warning("CPU latency request %s", self.status)
            return False
        self._fd = fd
        self.status = f"held: ≤ {self.max_us} µs"
        log.info("CPU latency request %s (%s)", self.status, self.device)
        return True

    def close(self) -> None:
        """Drop the request (closing the file is what ends it)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
            self.status = "off"

    def __enter__(self) -> CpuLatencyRequest:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
