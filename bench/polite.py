"""As polite as a pedestrian? A sweep's drone against real people's close encounters, per density.

    .venv/bin/python bench/polite.py SWEEP_DIR [--vs BASE_DIR] [--names A B] [--out FIG.png]

SWEEP_DIR (and BASE_DIR) hold what ``asfm sweep`` writes (``results.csv``). Per method and
density it prints the drone's separation-floor breaches per minute of flight, the share of them
the drone closed, contacts (< 0.3 m) and ρ, beside the **ruler**: the close-encounter rate real
pedestrians have at the same crowding (ETH/UCY test files, read in place from
``../shared/data/ethucy``), and whether the drone is below it. With ``--vs`` the same for a base
sweep of the same seeds, with the paired Δρ (± 1.96·sd/√n).

The same crowding: a sweep level's nominal density (pedestrians / 144 m²) is not what people in
it experience (random-waypoint walkers gather in the middle of the arena), so each level is
mapped to the person-weighted mean *local* density of its own walkers, no drone, through the
analysis the real files go through (:mod:`asfm.sim.crowd_stats`: others within 3 m over the
walkable area within 3 m, 4 s mean; :func:`~asfm.sim.crowd_stats.simulated_levels` on the
sweep's seeds and today's crowd). The real rate at that local density is the real per-bin curve
(``summarize`` on the six files pooled) interpolated linearly between bin means. A drone breach
(body distance < 0.5 m, or over a head) and a pedestrian encounter (axis distance < 0.5 m) are
both episodes with a 0.1 m hysteresis, per minute of the drone's flight / of a person's time.

The figure is the sweep's Fig 6.4 (:func:`asfm.sim.sweep.plot`) with the real curve beside the
breaches per minute.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from asfm.sim import crowd_stats as cs
from asfm.sim import sweep as sw

HERE = Path(__file__).resolve().parent
DATA = HERE.parents[1] / "shared" / "data" / "ethucy"


def read(path: Path) -> list[dict]:
    with (path / "results.csv" if path.is_dir() else path).open(newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        for k in ("density", "performance", "min_separation_m", "personal_space_time_s", "duration_s"):
            if k in r and r[k] != "":
                r[k] = float(r[k])
        for k in ("pedestrians", "seed", "floor_breaches", "geofence_exits", "overflights", "contacts",
                  "breaches_drone_closed"):
            if k in r and r[k] != "":
                r[k] = int(r[k])
    return rows


def real_curve(data: Path) -> tuple[np.ndarray, np.ndarray]:
    """(local density bin means, encounters per person-minute) of the six ETH/UCY files pooled,
    bins with at least 10 episodes."""
    rows = cs.summarize(cs.pool(cs.ethucy_samples(data).values()))
    ok = [r for r in rows if r["episodes"] >= 10]
    return np.array([r["density_mean"] for r in ok]), np.array([r["rate_per_person_min"] for r in ok])


def level_local_density(densities: list[float], agent_experiments: int) -> dict[float, float]:
    """{nominal density: person-weighted mean local density of that sweep level's walkers}."""
    levels, _ = cs.simulated_levels(
        densities, lambda d: cs.balanced_experiments(d, agent_experiments))
    return {d: float(np.nanmean(s.density)) for d, s in levels.items()}


def table(rows: list[dict], ruler: dict[float, float], local: dict[float, float],
          base: list[dict] | None, names: tuple[str, str]) -> str:
    by = defaultdict(list)
    for r in rows:
        by[(r["method"], r["density"])].append(r)
    bb = defaultdict(dict)
    for r in base or []:
        bb[(r["method"], r["density"])][r["seed"]] = r
    head = ("| method | density [/m²] | local [/m²] | real encounters /min | breaches /min | ≤ real | "
            "drone closed | contacts | ρ |")
    sep = "|---|---|---|---|---|---|---|---|---|"
    if base is not None:
        head += f" {names[0]}: breaches /min, drone closed, contacts, ρ | Δρ ({names[1]} − {names[0]}) |"
        sep += "---|---|"
    out = [head, sep]
    for (m, d), rs in sorted(by.items(), key=lambda kv: (sw.METHODS.index(kv[0][0]), kv[0][1])):
        s = sw.summarize(rs)[0]
        real = ruler.get(d, float("nan"))
        ok = "yes" if s["breaches_per_min"] <= real else "**no**"
        if not math.isfinite(real):
            ok = "–"
        line = (f"| {m} | {d:.2f} | {local.get(d, float('nan')):.3f} | {real:.2f} | "
                f"{s['breaches_per_min']:.2f} | {ok} | {_pct(s['drone_closed_frac'])} | "
                f"{s['contacts_total']} | {s['performance_mean']:.3f} |")
        if base is not None:
            pairs = [(bb[(m, d)][r["seed"]], r) for r in rs if r["seed"] in bb[(m, d)]]
            if pairs:
                b = sw.summarize([p[0] for p in pairs])[0]
                diff = np.array([y["performance"] - x["performance"] for x, y in pairs])
                half = 1.96 * diff.std(ddof=1) / math.sqrt(diff.size) if diff.size > 1 else float("nan")
                line += (f" {b['breaches_per_min']:.2f}, {_pct(b['drone_closed_frac'])}, "
                         f"{b['contacts_total']}, {b['performance_mean']:.3f} | "
                         f"{diff.mean():+.4f} ± {half:.4f} |")
            else:
                line += " – | – |"
        out.append(line)
    return "\n".join(out)


def _pct(x: float) -> str:
    return "–" if not math.isfinite(x) else f"{100 * x:.1f} %"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("sweep", type=Path, help="a sweep's output folder (results.csv)")
    ap.add_argument("--vs", type=Path, default=None, help="a base sweep of the same seeds")
    ap.add_argument("--names", nargs=2, default=("base", "new"), metavar=("BASE", "NEW"))
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--agent-experiments", type=int, default=480,
                    help="simulated person-time per level for its local density (crowd_realism's unit)")
    ap.add_argument("--out", type=Path, default=None, help="Fig 6.4 with the real curve (PNG)")
    args = ap.parse_args(argv)
    if not args.data.is_dir():
        print(f"ETH/UCY data not found at {args.data}", file=sys.stderr)
        return 2
    t0 = time.process_time()
    rows = read(args.sweep)
    base = read(args.vs) if args.vs else None
    densities = sorted({r["density"] for r in rows})
    x, y = real_curve(args.data)
    local = level_local_density([d for d in densities if d > 0], args.agent_experiments)
    ruler = {d: float(np.interp(rho, x, y)) for d, rho in local.items()}
    ruler[0.0] = 0.0  # nobody to meet but the human: a drone as polite as a person meets nobody
    print(table(rows, ruler, local, base, tuple(args.names)))
    print("\nreal curve (local density → encounters per person-minute): "
          + ", ".join(f"{a:.3f} → {b:.2f}" for a, b in zip(x, y, strict=True)))
    if args.out:
        summary = sw.summarize(rows)
        sw.plot(summary, args.out, f"{len(rows)} experiments, {args.sweep.name}; the ruler: ETH/UCY",
                reference={d: v for d, v in ruler.items() if d > 0})
        print(f"figure: {args.out}")
    print(f"CPU {time.process_time() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
