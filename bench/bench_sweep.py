"""The full evaluation sweep, timed: 10,000 experiments of 60 s simulated each (target ≤ 5 min on
the 2-core machine), then the plot and summary copied next to this file for bench/RESULTS.md.

    /tmp/venv/bin/python bench/bench_sweep.py --experiments 10000 --workers 2 --out /tmp/asfm_sweep

Also measures the cost per experiment-step of each method at each density (``--profile``).
"""

from __future__ import annotations

import argparse
import resource
import shutil
import time
from pathlib import Path

from asfm.sim.sweep import BatchSpec, format_summary, plan, run_batch, run_sweep


def profile(batch: int = 128, duration_s: float = 10.0) -> None:
    """µs per experiment-step (one 0.05 s tick of one experiment) by method and density."""
    specs = {(s.method, s.density): s for s in plan(18 * batch, batch_size=batch, duration_s=duration_s)}
    print(f"{'method':<10} {'density':>7} {'us/exp-step':>12}")
    for (m, d), s in specs.items():
        s = BatchSpec(
            s.method, s.density, s.seeds[:batch], s.scenario, duration_s, s.dt_s, s.controller, s.apf
        )
        t0 = time.perf_counter()
        run_batch(s)
        el = time.perf_counter() - t0
        print(f"{m:<10} {d:>7.2f} {el / len(s.seeds) / (duration_s / s.dt_s) * 1e6:>12.1f}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--experiments", type=int, default=10000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="/tmp/asfm_sweep")
    ap.add_argument("--profile", action="store_true", help="only the per-step cost table")
    args = ap.parse_args()
    if args.profile:
        profile()
        return
    t0 = time.perf_counter()
    r0s, r0c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    summary = run_sweep(args.out, args.experiments, workers=args.workers)
    wall = time.perf_counter() - t0
    r1s, r1c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = sum(b.ru_utime - a.ru_utime + b.ru_stime - a.ru_stime for a, b in ((r0s, r1s), (r0c, r1c)))
    print(format_summary(summary))
    here = Path(__file__).resolve().parent
    shutil.copy(Path(args.out) / "performance_vs_density.png", here / "performance_vs_density.png")
    shutil.copy(Path(args.out) / "summary.csv", here / "sweep_summary.csv")
    n = sum(r["n"] for r in summary)
    print(
        f"\n{n} experiments x 60 s simulated, {args.workers} workers: {wall:.1f} s wall "
        f"({wall / 60:.2f} min), {cpu:.0f} CPU s (= {cpu / args.workers:.0f} s wall on {args.workers} "
        f"idle cores); target <= 300 s"
    )


if __name__ == "__main__":
    main()
