"""Cost of one prediction of one human, per predictor (target: well under 50 µs).

    python bench/bench_predictor.py [--repeat N]

Times ``predict(history, steps)`` for a single (H, 2) history — what the live daemon does
each control tick — and, for reference, per human in a batch of 1000. Reports the median of
several rounds (the machine is shared, so the median is the honest figure).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from asfm.daemon.model.predictor import ConstantVelocity, DifferentialRegression, load_predictor


def per_call_us(fn, n: int, rounds: int = 7) -> float:
    fn()
    res = []
    for _ in range(rounds):
        t = time.perf_counter()
        for _ in range(n):
            fn()
        res.append((time.perf_counter() - t) / n * 1e6)
    return statistics.median(res)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5000, help="calls per timing round")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    walk = np.cumsum(rng.normal(0, 0.3, (20, 2)), axis=0)
    default = load_predictor()
    dr = DifferentialRegression(solver="lstsq").fit(
        [walk + rng.normal(0, 0.05, walk.shape) for _ in range(5)]
    )
    batch = np.cumsum(rng.normal(0, 0.3, (1000, 20, 2)), axis=1)
    print(f"{'predictor':45s} {'one human [µs]':>15s} {'per human, batch 1000 [µs]':>27s}")
    for label, m, steps in (
        ("constant velocity", ConstantVelocity(), 12),
        ("thesis regression (5 lags)", dr, 10),
        (f"shipped default ({default.name})", default, 12),
    ):
        one = per_call_us(lambda m=m, steps=steps: m.predict(walk, steps), args.repeat)
        many = (
            per_call_us(lambda m=m, steps=steps: m.predict(batch, steps), max(3, args.repeat // 500)) / 1000
        )
        print(f"{label:45s} {one:15.1f} {many:27.2f}")


if __name__ == "__main__":
    main()
