"""How much of the following error is the vehicle's lag: the promenade flown with the daemon's
defaults on the ArduCopter response and on variants of it with less lag.

    python bench/bench_vehicle_lag.py [--experiments 8] [--seconds 60] [--settle 8]

Each case replaces fields of ``ARDUCOPTER_RESPONSE`` (``asfm.daemon.model.response``) for the
simulated vehicle and the controller's model of it alike, and flies the same seeds at once
(:func:`bench_anticipation.fly`): companion error after ``--settle`` s, pooled (median, p90,
max), and the smallest drone-to-person distance.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_anticipation import fly  # noqa: E402

from asfm.daemon.model.params import ControllerParams  # noqa: E402
from asfm.daemon.model.response import ARDUCOPTER_RESPONSE as AC  # noqa: E402

FAST = {"max_jerk_h_mps3": 20.0, "max_jerk_z_mps3": 20.0, "max_accel_h_mps2": 5.0, "max_accel_z_mps2": 5.0}
CASES = {
    "ArduCopter preset (delay 0.15 s, tau 0.5 s, 2.5 m/s2, 5 m/s3)": {},
    "jerk 20 m/s3": {"max_jerk_h_mps3": 20.0, "max_jerk_z_mps3": 20.0},
    "jerk 20, accel 5": FAST,
    "jerk 20, accel 5, tau 0.25 s": {**FAST, "tau_s": 0.25, "tau_z_s": 0.25},
    "no dead time, tau 0.1 s, 10 m/s2, 1000 m/s3": {"delay_s": 0.0, "tau_s": 0.1, "tau_z_s": 0.1,
                                                    "max_jerk_h_mps3": 1e3, "max_jerk_z_mps3": 1e3,
                                                    "max_accel_h_mps2": 10.0, "max_accel_z_mps2": 10.0},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--experiments", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--settle", type=float, default=8.0)
    a = ap.parse_args()
    seeds = list(range(a.experiments))
    print(f"promenade, seeds 0–{seeds[-1]}, {a.seconds:g} s, scored after {a.settle:g} s")
    for label, change in CASES.items():
        resp = dataclasses.replace(AC, **change)
        p = ControllerParams()
        p = dataclasses.replace(p, anticipation=dataclasses.replace(p.anticipation, response=resp))
        r = fly(p, resp, seeds, a.seconds, a.settle, "promenade")
        print(f"{label:48s} median {r['median_m']:.3f} m  p90 {r['p90_m']:.2f} m  max {r['max_m']:.2f} m  "
              f"min sep {r['min_separation_m']:.2f} m", flush=True)


if __name__ == "__main__":
    main()
