"""``asfm watch``: live one-screen view of a daemon's telemetry."""

from __future__ import annotations

import time

from asfm.schemas import Keys, SchemaError, Telemetry, decode

from .common import add_zenoh_args, connect


def register(sub) -> None:
    p = sub.add_parser("watch", help="show live telemetry of a running daemon or demo")
    add_zenoh_args(p)
    p.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0 = never)")
    p.set_defaults(func=_watch)


def summary_line(t: Telemetry) -> str:
    def f(x, unit="m"):
        return "  -  " if x is None else f"{x:5.2f}{unit}"

    sp = t.setpoint.velocity if t.setpoint else None
    spd = "   -   " if sp is None else f"{(sp[0]**2 + sp[1]**2) ** 0.5:4.2f}m/s"
    g = ",".join(t.guards) or "-"
    return (f"{t.state:<8} human {f(t.distance_human_m)} companion-err {f(t.distance_companion_m)} "
            f"nearest {f(t.nearest_person_m)} cmd {spd} setpoints {t.setpoint_rate_hz:4.0f}/s "
            f"lat {f(t.latency_ms, 'ms')} guards {g}")


def _watch(args) -> int:
    import sys
    import threading

    keys = Keys(args.site, args.drone)
    latest: list[Telemetry] = []
    bad = [0]
    lock = threading.Lock()

    def on_sample(s) -> None:
        try:
            t = decode(Telemetry, s.payload.to_bytes())
        except SchemaError:
            bad[0] += 1
            return
        with lock:
            latest[:] = [t]

    tty = sys.stdout.isatty()
    with connect(args, what="asfm watch") as s:
        _sub = s.declare_subscriber(keys.telemetry, on_sample)
        t0 = time.monotonic()
        try:
            while args.duration <= 0 or time.monotonic() - t0 < args.duration:
                time.sleep(0.5)
                with lock:
                    t = latest[0] if latest else None
                line = "waiting for telemetry on " + keys.telemetry if t is None else summary_line(t)
                print(("\r\033[K" + line) if tty else line, end="" if tty else "\n", flush=True)
        except KeyboardInterrupt:
            pass
        if tty:
            print()
    return 0
