"""How closely the daemon's defaults accompany the demo's person: the demo scenario flown
offline, many seeds at once, with and without giving way to head-on walkers, in one run.

    python bench/bench_companion.py [--scenario promenade] [--experiments 32] [--seed 0]
                                    [--seconds 60] [--json PATH]

The batched world of ``asfm.sim.world`` (the social-force crowd, the accompanied person walking
the scenario's route) with the drone flown by the daemon's controller step at the daemon's
50 Hz and default ``ControllerParams``, through the simulated vehicle's response (the
world's default, the ArduCopter preset of ``asfm.daemon.model.response``): the live demo's loop
without Zenoh or MAVLink, so the seeds are many and the result is deterministic. The same seeds are flown with
``guards.give_way_gain`` 0 (braking only) and at its default.

Per variant: the median over experiments of each experiment's median companion error (after
``--settle`` s), the worst experiment's median, the share of time farther than 1 m, the mean and
worst seconds per experiment farther than 2 m (a drone herded away from its person), and the
smallest drone-to-person distance seen.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from asfm.daemon.model.params import ControllerParams
from asfm.sim.world import World


def fly(params: ControllerParams, scenario: str, seeds: list[int], seconds: float,
        settle_s: float) -> dict:
    """Fly every seed at once; companion error against the true companion point."""
    w = World(scenario, len(seeds), seeds=seeds, dt_s=params.dt_s, controller_params=params)
    n = int(round(seconds / params.dt_s))
    errs = np.empty((n, len(seeds)))
    near = np.empty((n, len(seeds)))
    for i in range(n):
        out = w.step()
        errs[i] = np.linalg.norm(w.drone_pos - w.companion_point(), axis=-1)
        near[i] = out.nearest_person_m
    k = int(round(settle_s / params.dt_s))
    e = errs[k:]
    med = np.median(e, axis=0)
    far = (e > 2.0).sum(axis=0) * params.dt_s
    return {
        "median_error_m": float(np.median(med)),
        "worst_median_error_m": float(med.max()),
        "share_over_1m": float((e > 1.0).mean()),
        "seconds_over_2m_mean": float(far.mean()),
        "seconds_over_2m_worst": float(far.max()),
        "min_separation_m": float(near[k:].min()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="promenade")
    ap.add_argument("--experiments", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0, help="first seed (the seeds are consecutive)")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--settle", type=float, default=8.0, help="seconds before scoring (take-off, catch-up)")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    base = ControllerParams()
    seeds = list(range(a.seed, a.seed + a.experiments))
    variants = {
        "braking only (give_way_gain 0)": dataclasses.replace(
            base, guards=dataclasses.replace(base.guards, give_way_gain=0.0)),
        f"give way (default, gain {base.guards.give_way_gain:g})": base,
    }
    results = {}
    print(f"{a.scenario}: {a.experiments} seeds from {a.seed}, {a.seconds:g} s each, "
          f"scored after {a.settle:g} s")
    print(f"{'variant':34s} {'median':>7s} {'worst':>7s} {'>1 m':>6s} {'>2 m s':>7s} {'worst':>6s} "
          f"{'min sep':>8s}")
    for name, params in variants.items():
        t0 = time.perf_counter()
        r = fly(params, a.scenario, seeds, a.seconds, a.settle)
        r["wall_s"] = time.perf_counter() - t0
        results[name] = r
        print(f"{name:34s} {r['median_error_m']:6.3f}m {r['worst_median_error_m']:6.3f}m "
              f"{100 * r['share_over_1m']:5.1f}% {r['seconds_over_2m_mean']:6.2f}s "
              f"{r['seconds_over_2m_worst']:5.1f}s {r['min_separation_m']:7.3f}m")
    if a.json:
        a.json.write_text(json.dumps({"scenario": a.scenario, "seeds": seeds, "seconds": a.seconds,
                                      "settle_s": a.settle, "results": results}, indent=2))


if __name__ == "__main__":
    main()
