"""Where the frame → setpoint time goes inside the live daemon, piece by piece, wall and CPU.

    python bench/latency_breakdown.py [--seconds 15] [--pm-qos]

Runs the end-to-end measurement of ``bench/latency.py`` (same payload, same simulated PX4, same
UDP tap) with the daemon started through this file, which wraps four of its functions with
timers before handing over to ``asfm run``: the loop's hand-off of a frame batch
(``Daemon._on_frames``, which also brings the Zenoh callback's arrival stamp), the tick
(``Daemon._tick``), the controller step and ``Vehicle.send_velocity``. Each wrapper reads
``time.perf_counter()`` (wall) and ``time.thread_time()`` (this thread's CPU): a piece whose
wall time exceeds its CPU time waited (for the GIL, or for the kernel to run it). At exit the
daemon writes one record per tick; the first third (settling) is dropped. Prints p50/p90/p99
per piece.

The wrappers add a few µs per tick; the end-to-end figures printed first are therefore not the
benchmark's (that is ``bench/latency.py``), only the pieces are the point.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile

if __name__ == "__main__" and len(sys.argv) > 1 and sys.argv[1] == "--instrumented-daemon":
    # ----------------------------------------------------------------- the daemon side
    import atexit
    import time

    import asfm.daemon.runtime as rt
    from asfm.drivers.mavlink import vehicle as vmod

    out_path = sys.argv[2]
    records: list[dict] = []
    cur: dict = {}
    wall, cpu = time.perf_counter, time.thread_time

    def wrap(owner, name, before, after=None):
        orig = getattr(owner, name)

        def wrapper(*a, **k):
            cur[before + "_w"], cur[before + "_c"] = wall(), cpu()
            try:
                return orig(*a, **k)
            finally:
                if after:
                    cur[after + "_w"], cur[after + "_c"] = wall(), cpu()
        setattr(owner, name, wrapper)

    orig_frames = rt.Daemon._on_frames

    def on_frames(self, items):
        cur.clear()
        cur["cb_w"] = items[0][0]  # the callback's time.monotonic() = perf_counter's clock here
        cur["loop_w"], cur["loop_c"] = wall(), cpu()
        orig_frames(self, items)
    rt.Daemon._on_frames = on_frames

    orig_tick = rt.Daemon._tick

    def tick(self):
        cur["tick_w"], cur["tick_c"] = wall(), cpu()
        orig_tick(self)
        if "sent_w" in cur and "loop_w" in cur:
            records.append(dict(cur))
    rt.Daemon._tick = tick
    wrap(rt, "step", "step", "stepped")
    wrap(vmod.Vehicle, "send_velocity", "send", "sent")

    def dump():
        with open(out_path, "w") as f:
            json.dump(records, f)
    atexit.register(dump)

    from asfm.cli.main import main as cli_main

    sys.exit(cli_main(sys.argv[3:]))

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import latency  # noqa: E402

PIECES = [  # (label, from, to)
    ("Zenoh callback -> loop", "cb", "loop"),
    ("decode + tracker ingest", "loop", "tick"),
    ("facts, supervisor, scene", "tick", "step"),
    ("controller step", "step", "stepped"),
    ("step -> send", "stepped", "send"),
    ("send_velocity", "send", "sent"),
    ("callback -> sent, in all", "cb", "sent"),
]


def breakdown(records: list[dict]) -> list[dict]:
    rows = []
    for label, a, b in PIECES:
        w = np.array([r[b + "_w"] - r[a + "_w"] for r in records]) * 1e3
        row = {"piece": label, "wall_ms": [float(np.percentile(w, q)) for q in (50, 90, 99)]}
        if a + "_c" in records[0]:
            c = np.array([r[b + "_c"] - r[a + "_c"] for r in records]) * 1e3
            row["cpu_ms"] = [float(np.percentile(c, q)) for q in (50, 90, 99)]
        rows.append(row)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--pm-qos", action="store_true", help="hold a 0 µs PM QoS request (the deployed config)")
    a = ap.parse_args()
    from asfm.daemon.cpu_latency import CpuLatencyRequest

    with tempfile.TemporaryDirectory() as tmp, CpuLatencyRequest(0 if a.pm_qos else -1) as req:
        qos, us = req.status, (0 if req.status.startswith("held") else -1)
        trace = os.path.join(tmp, "ticks.json")
        e2e = latency.measure_daemon(a.seconds, us, [sys.executable, os.path.abspath(__file__),
                                                     "--instrumented-daemon", trace])
        with open(trace) as f:
            records = json.load(f)
    records = records[len(records) // 3:]
    print(f"PM QoS: {qos}; {len(records)} ticks; instrumented daemon end to end "
          f"p50 {e2e['p50_ms']:.3f} p99 {e2e['p99_ms']:.3f} ms")
    print(f"{'ms':28}{'wall p50':>10}{'p90':>8}{'p99':>8}{'cpu p50':>10}{'p90':>8}{'p99':>8}")
    def cols(vs):
        return "".join(f"{v:{10 if i == 0 else 8}.3f}" for i, v in enumerate(vs))

    for row in breakdown(records):
        print(f"{row['piece']:28}" + cols(row["wall_ms"]) + (cols(row["cpu_ms"]) if "cpu_ms" in row else ""))


if __name__ == "__main__":
    main()
