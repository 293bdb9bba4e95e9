"""What one control tick costs inside the daemon process, piece by piece, hot and after idling.

    python bench/bench_tick.py [--calls 300]

The pieces of the latency path of ``bench/latency.py``, on the same payload (a 42-body frame:
the human, the drone, 30 pedestrians, 10 cylinders) and with the shipped predictor:
decode of the frame, tracker ingest, tracker scene, the controller step, and all of them in a
row. Each is timed back to back ("hot"), and with the thread sleeping 4 ms (one 240 Hz frame
period) or 20 ms (one 50 Hz tick period) before every call: what the daemon does between
frames and between ticks. The last two columns repeat the idle cases while a PM QoS request
for 0 µs of CPU wake-up latency is held (``control.cpu_latency_us = 0``), if this user may.
Medians of ``--calls`` calls, µs.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import msgspec
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from latency import Scene as Crowd  # noqa: E402
from latency import make_frame  # noqa: E402

from asfm.daemon.controller import ControllerState, step  # noqa: E402
from asfm.daemon.cpu_latency import CpuLatencyRequest  # noqa: E402
from asfm.daemon.model.params import ControllerParams  # noqa: E402
from asfm.daemon.model.predictor import load_predictor  # noqa: E402
from asfm.daemon.tracker import Tracker  # noqa: E402
from asfm.schemas import MocapFrame, decode, encode  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--calls", type=int, default=300)
    a = ap.parse_args()
    pred, params = load_predictor(), ControllerParams()
    crowd = Crowd()
    frames = []
    n_frames = 2000 + 10 * a.calls + 10  # every ingest below takes a new frame
    for i in range(1, n_frames):
        crowd.step(1 / 240)
        hx, hy = crowd.human()
        f = make_frame(crowd, i, (0.7 * hx, 0.7 * hy, 1.8), (0.0, 0.0, 0.0, 1.0))
        frames.append(encode(msgspec.structs.replace(f, stamp_s=1000.0 + i / 240)))
    tr = Tracker(history_dt_s=pred.dt_s, history_len=pred.n_history)
    for i, b in enumerate(frames[:2000]):
        tr.ingest(decode(MocapFrame, b), 1000.0 + i / 240)
    now = 1000.0 + 2000 / 240
    scene = tr.scene(now)
    state = ControllerState.initial(scene, params)
    _, state = step(scene, state, params, pred)
    it = iter(range(2000, n_frames - 1))

    def fresh_ingest():
        i = next(it)
        tr.ingest(decode(MocapFrame, frames[i]), 1000.0 + i / 240)

    def whole():
        fresh_ingest()
        sc = tr.scene(now)
        step(sc, state, params, pred)

    pieces = [
        ("decode (42 bodies)", lambda: decode(MocapFrame, frames[-1])),
        ("tracker ingest", fresh_ingest),
        ("tracker scene", lambda: tr.scene(now)),
        ("controller step", lambda: step(scene, state, params, pred)),
        ("frame -> step, in a row", whole),
    ]

    def median_us(fn, gap_s: float) -> float:
        ts = []
        for _ in range(a.calls):
            if gap_s:
                time.sleep(gap_s)
            t = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t)
        return float(np.median(ts) * 1e6)

    cols = [("hot", 0.0, False), ("4 ms idle", 0.004, False), ("20 ms idle", 0.02, False),
            ("4 ms, PM QoS", 0.004, True), ("20 ms, PM QoS", 0.02, True)]
    qos = CpuLatencyRequest(0)
    print(f"{'µs, median':26}" + "".join(f"{c[0]:>15}" for c in cols))
    for name, fn in pieces:
        row = []
        for _, gap, with_qos in cols:
            if with_qos and not qos.open():
                row.append(float("nan"))
                continue
            row.append(median_us(fn, gap))
            qos.close()
        print(f"{name:26}" + "".join(f"{v:15.0f}" for v in row))
    if qos.status.startswith("not held"):
        print(f"(PM QoS columns: {qos.status})")


if __name__ == "__main__":
    main()
