"""How sharply people turn: ETH/UCY's sharp turns against the simulated crowd's, and the
accompanied human's desired-velocity limit a_w (``CrowdParams.human_desired_accel_mps2``) chosen
from them.

    .venv/bin/python bench/human_turns.py                     # ≈ 1 min: the grid below
    .venv/bin/python bench/human_turns.py --grid 0,0.5 --experiments 96

A sharp turn (:func:`asfm.sim.crowd_stats.turn_peaks`): the heading changes by ≥ 60° within 3.2 s
while walking at ≥ 0.5 m/s; its peak acceleration on the 0.4 s grid. Real: the six ETH/UCY test
files. Simulated: the sweep's arena with no drone (``oblivious``, the drone 100 km away), the
accompanied human (agent 0) at 0 and 0.14 /m² and the pedestrians at 0.07 and 0.21 /m², seeds
from 6·10⁶ (neither the sweep's nor the crowd calibration's). For each a_w of the grid: the
human's turns (count, median size, peak quartiles and p90), its mean walking speed; the a_w whose
median peak is nearest the real median is printed last (the shipped default).

Per turn, not per frame: the arena's random waypoints make its walkers turn every few seconds,
people crossing a camera's view seldom, so a distribution over all frames mixes how sharply with
how often (bench/crowd_calibration.py --accel fits the per-frame one for every walker and loses
20–30 % of the pedestrians' speed at low density).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from asfm.sim import crowd_stats as cs
from asfm.sim.crowd import CrowdParams

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "ethucy"
SEED_BASE = 6_000_000


def _row(name: str, peaks: np.ndarray, extra: str = "") -> str:
    if not len(peaks):
        return f"{name:<34} no sharp turn"
    q = np.percentile(peaks[:, 0], [25, 50, 75, 90])
    return (f"{name:<34} {len(peaks):>5} {np.degrees(np.median(peaks[:, 1])):>5.0f}°  "
            + " / ".join(f"{x:.2f}" for x in q) + f"  {extra}")


def sim_turns(params: CrowdParams, densities, n: int, agents: str) -> tuple[np.ndarray, float]:
    """(turn peaks, mean speed [m/s]) of the human (``agents`` "human") or the pedestrians."""
    peaks, speeds = [], []
    for i, d in enumerate(densities):
        seeds = list(range(SEED_BASE + i * 1000, SEED_BASE + i * 1000 + n))
        for tr in cs.simulate_crowd(d, seeds, crowd_params=params):
            g = cs.resample(tr)
            cols = slice(0, 1) if agents == "human" else slice(1, None)
            g1 = cs.Grid(g.t, g.pos[:, cols], g.ids[cols], g.dt_s, g.name)
            peaks.append(cs.turn_peaks(g1))
            s = cs.speed(g1)
            speeds.append(s[np.isfinite(s)])
    return np.concatenate(peaks), float(np.concatenate(speeds).mean())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--grid", default="0,0.3,0.5,0.8,1.2", help="a_w values for the human [m/s²]")
    ap.add_argument("--experiments", type=int, default=48, help="per density")
    args = ap.parse_args(argv)
    if not args.data.is_dir():
        print(f"ETH/UCY data not found at {args.data}", file=sys.stderr)
        return 2
    real = []
    for name, rel in cs.ETHUCY_TEST.items():
        tr = cs.read_ethucy(args.data / rel)
        real.append(cs.turn_peaks(cs.resample(cs.Trajectories(tr.t, tr.ids, tr.x, tr.y, name=name))))
    real = np.concatenate(real)
    print(f"{'source':<34} {'turns':>5} {'size':>6}  peak acceleration p25 / p50 / p75 / p90 [m/s²]")
    print(_row("ETH/UCY (six test files)", real))
    base = CrowdParams.for_reaction("oblivious")
    ped, v = sim_turns(base, (0.07, 0.21), max(1, args.experiments // 6), "pedestrians")
    print(_row("pedestrians (a_w 0: classic)", ped, f"mean speed {v:.2f} m/s"))
    best = None
    for aw in (float(x) for x in args.grid.split(",")):
        p = CrowdParams.for_reaction("oblivious", human_desired_accel_mps2=aw)
        pk, v = sim_turns(p, (0.0, 0.14), args.experiments, "human")
        print(_row(f"accompanied human, a_w {aw:g}", pk, f"mean speed {v:.2f} m/s"), flush=True)
        if len(pk):
            gap = abs(np.median(pk[:, 0]) - np.median(real[:, 0]))
            best = min(best or (gap, aw), (gap, aw))
    if best is not None:
        print(f"\nnearest the real median peak: a_w {best[1]:g} m/s² "
              f"(shipped: {CrowdParams().human_desired_accel_mps2:g})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
