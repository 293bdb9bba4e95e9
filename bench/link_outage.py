"""The event loop while the autopilot dies: longest stall, time to declare the link lost, log lines.

An asyncio loop sends the vision pose and a velocity setpoint at 50 Hz (the daemon's hot path)
to a simulated ArduCopter served over TCP as SITL serves it; the autopilot is killed for
``--down`` seconds, then revived (a new boot). Prints the loop's longest stall, the longest
single send, the time from the kill to ``link_lost``, the reconnection and reboot events, and
how many WARNING+ lines the link logged. Usage::

    /tmp/heavy python bench/link_outage.py [--down 10] [--timeout 3]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import time

from asfm.drivers.mavlink.vehicle import Vehicle
from asfm.sim.vehicle import SimVehicle


class _Count(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.n = 0
        self.tracebacks = 0

    def emit(self, record: logging.LogRecord) -> None:
        self.n += 1
        self.tracebacks += bool(record.exc_info)


async def main(down_s: float, timeout_s: float) -> dict:
    count = _Count()
    lg = logging.getLogger("asfm.drivers.mavlink")
    lg.addHandler(count)
    lg.setLevel(logging.WARNING)
    sim = SimVehicle("tcpin:127.0.0.1:0", autopilot="ardupilot", own_position_estimate=True).start()
    v = Vehicle(sim.url_for_gcs, heartbeat_timeout_s=timeout_s)
    events: list[tuple[float, str]] = []
    v.on_event(lambda e: events.append((time.monotonic(), e.kind)))
    await v.start()
    await v.wait_connected(10.0)
    await asyncio.sleep(1.0)
    gaps, calls = [], []
    t_kill = t_revive = None
    start = time.monotonic()
    last = start
    while time.monotonic() - start < down_s + 8.0:
        now = time.monotonic()
        if t_kill is None and now - start > 2.0:
            t_kill = now
            sim.kill()
        if t_kill is not None and t_revive is None and now - t_kill > down_s:
            t_revive = now
            sim.revive()
        t0 = time.monotonic()
        v.send_vision_pose((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), t0)
        v.send_velocity((0.0, 0.0, 0.0))
        calls.append(time.monotonic() - t0)
        await asyncio.sleep(0.02)
        now = time.monotonic()
        gaps.append(now - last - 0.02)
        last = now
    await v.close()
    sim.stop()
    lost = next((t for t, k in events if k == "link_lost" and t >= t_kill), None)
    return {
        "max_stall_ms": round(max(gaps) * 1e3, 2),
        "max_send_ms": round(max(calls) * 1e3, 3),
        "heartbeat_timeout_s": timeout_s,
        "loss_declared_after_s": None if lost is None else round(lost - t_kill, 3),
        "events_after_kill": [k for t, k in events if t >= t_kill],
        "link_warnings": count.n,
        "tracebacks": count.tracebacks,
        "counters": {k: v.counters.get(k) for k in ("setpoints_dropped_not_connected", "connect_failures",
                                                     "reconnects", "reboots_detected", "stream_requests")},
    }


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--down", type=float, default=10.0, help="seconds the autopilot stays dead")
    ap.add_argument("--timeout", type=float, default=3.0, help="heartbeat_timeout_s")
    a = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    print(json.dumps(asyncio.run(main(a.down, a.timeout)), indent=2))
