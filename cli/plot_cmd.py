"""``asfm plot IN.mcap --out DIR``: PNG figures of a recorded flight (matplotlib, Agg).

Figures (each ``--width-px`` × ``--height-px``):
- ``topview.png``: the human's, the drone's and the pedestrians' paths (x–y, ENU), the
  companion point's path, obstacles;
- ``distances.png``: companion error |g − p_drone|, nearest-person distance with the
  separation floor line, drone speed |v| against time;
- ``forces.png``: |f| of each force component against time (colours of ``viz_style``);
every time plot marks the supervisor's state changes with labelled vertical lines.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

from asfm.drivers.mcap_io import McapReadError, message_type_for_key, read_messages
from asfm.drivers.viz_style import (
    COMPANION_RGBA,
    DRONE_RGBA,
    FORCE_STYLE,
    HUMAN_RGBA,
    OBSTACLE_RGBA,
    PEDESTRIAN_RGBA,
    hex_colour,
)
from asfm.schemas import MocapFrame, Telemetry, Transition

from .common import CliError

FIGURES = ("topview.png", "distances.png", "forces.png")


def register(sub) -> None:
    p = sub.add_parser("plot", help="PNG figures of a recorded flight (paths, distances, forces)")
    p.epilog = "examples:\n" + "".join(f"  {x}\n" for x in (
        'asfm plot flight.mcap --out flight/',
        'asfm plot flight.mcap --out flight/ --drone drone1',
    ))
    p.add_argument("inp", metavar="IN.mcap")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the PNG files (created)")
    p.add_argument("--drone", default=None, help="which drone's telemetry (default: the first in the file)")
    p.add_argument("--floor-m", type=float, default=None,
                   help="separation floor line [m] (default: the model's separation_floor_m)")
    p.add_argument("--width-px", type=int, default=1600)
    p.add_argument("--height-px", type=int, default=1000)
    p.set_defaults(func=_plot)


def _load(inp, drone: str | None):
    tel: list[tuple[float, Telemetry]] = []
    frames: list[tuple[float, MocapFrame]] = []
    trans: list[tuple[float, Transition]] = []
    tel_topic = None
    t0 = None
    for r in read_messages(inp):
        cls = message_type_for_key(r.topic)
        if cls is None or r.topic.endswith("/sim/truth"):
            continue
        t0 = r.log_time_ns if t0 is None else t0
        t = (r.log_time_ns - t0) * 1e-9
        if cls is Telemetry:
            if tel_topic is None and (drone is None or r.topic.split("/")[-2] == drone):
                tel_topic = r.topic
            if r.topic == tel_topic:
                tel.append((t, r.typed()))
        elif cls is MocapFrame:
            frames.append((t, r.typed()))
        elif cls is Transition and (drone is None or tel_topic is None or r.topic.rsplit("/", 1)[0]
                                    == tel_topic.rsplit("/", 1)[0]):
            trans.append((t, r.typed()))
    return tel, frames, trans, tel_topic


def _norm(v) -> float:
    return math.sqrt(sum(c * c for c in v)) if v is not None else math.nan


def plot_flight(inp, out_dir, *, drone: str | None = None, floor_m: float | None = None,
                width_px: int = 1600, height_px: int = 1000) -> list[Path]:
    """Write the figures; return their paths. Raises ValueError when the file has no telemetry."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if floor_m is None:
        from asfm.daemon.model.params import GuardParams

        floor_m = GuardParams().separation_floor_m
    tel, frames, trans, topic = _load(inp, drone)
    if not tel:
        raise ValueError(f"{inp}: no telemetry" + (f" of drone {drone!r}" if drone else ""))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    dpi = 100
    size = (width_px / dpi, height_px / dpi)
    # state changes: the transitions channel, else changes of Telemetry.state
    marks = [(t, m.to_state) for t, m in trans]
    if not marks:
        prev = None
        for t, m in tel:
            if m.state != prev:
                marks.append((t, m.state))
                prev = m.state
    written = []

    # ---------------------------------------------------------------- top view
    fig, ax = plt.subplots(figsize=size, dpi=dpi)
    peds: dict[str, list[tuple[float, float]]] = {}
    obstacles = {}
    human_name = None
    for _, f in frames:
        for b in f.bodies:
            if not b.valid:
                continue
            if b.kind == "pedestrian":
                peds.setdefault(b.name, []).append(b.position[:2])
            elif b.kind == "obstacle":
                obstacles[b.name] = b
            elif b.kind == "human":
                human_name = b.name
    for i, path in enumerate(peds.values()):
        xs, ys = zip(*path, strict=True)
        ax.plot(xs, ys, color=hex_colour(PEDESTRIAN_RGBA), lw=0.6, alpha=0.6,
                label="pedestrians" if i == 0 else None)
    for b in obstacles.values():
        x, y = b.position[:2]
        shape = b.shape
        if shape is not None and hasattr(shape, "radius_m"):
            ax.add_patch(plt.Circle((x, y), shape.radius_m, color=hex_colour(OBSTACLE_RGBA), alpha=0.7))
        elif shape is not None and hasattr(shape, "size_m"):
            sx, sy = shape.size_m[:2]
            ax.add_patch(plt.Rectangle((x - sx / 2, y - sy / 2), sx, sy, color=hex_colour(OBSTACLE_RGBA),
                                       alpha=0.7))

    def series(attr):
        pts = [getattr(m, attr) for _, m in tel if getattr(m, attr) is not None]
        return ([p[0] for p in pts], [p[1] for p in pts])

    hx, hy = series("human_position")
    dx, dy = series("drone_position")
    cx, cy = series("companion_point")
    ax.plot(hx, hy, color=hex_colour(HUMAN_RGBA), lw=2.0, label=f"human ({human_name or 'accompanied'})")
    ax.plot(cx, cy, color=hex_colour(COMPANION_RGBA), lw=1.0, ls="--", label="companion point")
    ax.plot(dx, dy, color=hex_colour(DRONE_RGBA), lw=1.5, label="drone")
    if dx:
        ax.plot(dx[0], dy[0], "o", color=hex_colour(DRONE_RGBA))
        ax.plot(dx[-1], dy[-1], "s", color=hex_colour(DRONE_RGBA))
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.set_title(f"top view — {topic}")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    written.append(_save(fig, out / "topview.png", plt))

    # ---------------------------------------------------------------- distances and speed
    ts = [t for t, _ in tel]

    def marks_on(axes):
        for t, state in marks:
            for a in axes:
                a.axvline(t, color="0.5", lw=0.8, ls=":")
            axes[0].annotate(state, (t, 1.0), xycoords=("data", "axes fraction"), rotation=90,
                             va="top", ha="right", fontsize=8, color="0.3")

    fig, axes = plt.subplots(3, 1, figsize=size, dpi=dpi, sharex=True)
    nan = math.nan
    axes[0].plot(ts, [m.distance_companion_m if m.distance_companion_m is not None else nan for _, m in tel],
                 color=hex_colour(COMPANION_RGBA))
    axes[0].set_ylabel("companion error [m]")
    axes[1].plot(ts, [m.nearest_person_m if m.nearest_person_m is not None else nan for _, m in tel],
                 color=hex_colour(FORCE_STYLE["people"][1]), label="nearest person")
    axes[1].axhline(floor_m, color="red", lw=1.0, ls="--", label=f"separation floor {floor_m:g} m")
    axes[1].set_ylabel("nearest person [m]")
    axes[1].legend(loc="upper right")
    axes[2].plot(ts, [_norm(m.drone_velocity) for _, m in tel], color=hex_colour(DRONE_RGBA),
                 label="drone |v|")
    axes[2].plot(ts, [_norm(m.setpoint.velocity) if m.setpoint else nan for _, m in tel],
                 color="0.6", lw=0.8, label="setpoint |v|")
    axes[2].set_ylabel("speed [m/s]")
    axes[2].set_xlabel("time [s]")
    axes[2].legend(loc="upper right")
    for a in axes:
        a.grid(True, alpha=0.3)
    marks_on(axes)
    written.append(_save(fig, out / "distances.png", plt))

    # ---------------------------------------------------------------- forces
    fig, ax = plt.subplots(figsize=size, dpi=dpi)
    for comp, (label, rgba) in FORCE_STYLE.items():
        ax.plot(ts, [_norm(getattr(m.forces, comp)) if m.forces else nan for _, m in tel],
                color=hex_colour(rgba), lw=1.0, label=label)
    ax.set_ylabel("|f| [m/s²]")
    ax.set_xlabel("time [s]")
    ax.set_title("ASFM force components (unweighted; total = weighted sum)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", ncol=2)
    marks_on([ax])
    written.append(_save(fig, out / "forces.png", plt))
    return written


def _save(fig, path: Path, plt) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=100)  # figsize × dpi = the requested pixels (no bbox cropping)
    plt.close(fig)
    return path


def _plot(args) -> int:
    if args.width_px < 200 or args.height_px < 200:
        raise CliError("--width-px and --height-px must be ≥ 200")
    try:
        paths = plot_flight(args.inp, args.out, drone=args.drone, floor_m=args.floor_m,
                            width_px=args.width_px, height_px=args.height_px)
    except (McapReadError, ValueError) as exc:
        raise CliError(str(exc)) from None
    for p in paths:
        print(p)
    print(f"asfm plot: {len(paths)} figures in {args.out}", file=sys.stderr)
    return 0
