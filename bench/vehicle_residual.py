"""How far a vehicle's velocity leaves the response model, and the disturbance that makes up
the difference.

    python bench/vehicle_residual.py --autopilot px4 TRACE.npz [TRACE.npz ...]
    python bench/vehicle_residual.py --autopilot px4 --shifts TRACE.npz
    python bench/vehicle_residual.py --autopilot px4 --fit-target 0.18 TRACE.npz

A trace is the daemon's FOLLOW ticks (``bench/sitl_flights.py --trace``, ``bench/
sim_vehicle_calibration.py --trace``): the setpoint velocity it sent and the drone velocity it
measured, at 50 Hz. Its setpoints (with the acceleration feed-forward the controller sends, from
the replay's own integral: the controller's model is the same preset) are replayed through the
autopilot's response preset (``asfm.daemon.model.response``), and the horizontal residual
r = v_measured − v_model is summarised after 3 s: rms |r| [m/s], per-axis σ, and the lag at
which its autocorrelation falls below 1/e [s]. The residual of a simulated autopilot's trace is
what the measurement path (mocap, tracker, timing) leaves; a real autopilot's, that plus what
the model does not know. ``--shifts``: the same with the preset's dead time moved by −0.15 …
+0.15 s; the shift of the least residual is how much later (or earlier) the vehicle answers, as
measured, than the preset says.

``--fit-target R``: on the first trace's setpoints, the residual the preset's random acceleration
(``asfm.sim.vehicle_flight.Disturbance``, σ_w over a grid, ``--tau`` its correlation time) adds
to the undisturbed response; pick σ_w so that √(sim² + added²) matches the real residual R.
"""

from __future__ import annotations

import argparse
import dataclasses
import math

import numpy as np

from asfm.daemon.model.params import AnticipationParams
from asfm.daemon.model.response import RESPONSES, ResponseModel, VehicleResponse, model_step
from asfm.sim.vehicle_flight import Disturbance

DT_S = 0.02  # the daemon's tick
SKIP_S = 3.0


def _setpoints(trace) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t, sp, dv = trace["t"], trace["setpoint"], trace["drone_velocity"]
    ok = np.isfinite(sp).all(axis=1) & np.isfinite(dv).all(axis=1)
    return t[ok], sp[ok], dv[ok]


def _fly(sp: np.ndarray, r: VehicleResponse, v0: np.ndarray, disturb=None) -> np.ndarray:
    """The preset's velocity for each setpoint, the feed-forward as the controller sends it;
    ``disturb(k)`` (3,) [m/s²] pushes it each step."""
    ant = AnticipationParams(response=r) if r.drag_h_per_s > 0 else None
    m = ResponseModel.at_rest_with(v0, r, DT_S)
    out = np.empty_like(sp)
    for k in range(len(sp)):
        m = model_step(m, sp[k], DT_S, r, None if ant is None else ant.accel_ff(sp[k], m.integral))
        if disturb is not None:
            m = dataclasses.replace(m, vel=m.vel + disturb(k) * DT_S)
        out[k] = m.vel
    return out


def summary(res: np.ndarray) -> dict:
    """rms |r|, σ per axis and the 1/e correlation time of a (n, 2) residual."""
    x = res - res.mean(axis=0)
    corr_s = math.nan
    for lag in range(1, len(x) // 4 if (x.std(axis=0) > 1e-12).all() else 0):  # none in no residual
        c = np.mean([np.corrcoef(x[:-lag, j], x[lag:, j])[0, 1] for j in range(2)])
        if c < math.exp(-1.0):
            corr_s = lag * DT_S
            break
    rms = float(np.sqrt((res ** 2).sum(axis=1).mean()))
    return {"rms_mps": rms, "sd_mps": x.std(axis=0).round(3).tolist(), "corr_s": corr_s}


def residual(trace, r: VehicleResponse) -> dict:
    t, sp, dv = _setpoints(trace)
    k = t - t[0] >= SKIP_S
    return summary((dv - _fly(sp, r, dv[0]))[k, :2])


def added_residual(trace, r: VehicleResponse, sd_mps2: float, tau_s: float, seed: int = 0) -> dict:
    """What the disturbance (σ_w, τ_w) adds to the preset's own response on the trace's setpoints."""
    _, sp, _ = _setpoints(trace)
    rng = np.random.default_rng(seed)
    dist = Disturbance(accel_sd_mps2=sd_mps2, tau_s=tau_s)
    w = np.zeros(3)

    def push(_k: int) -> np.ndarray:
        w[:2] = dist.step(w[:2], DT_S, rng)
        return w

    zero = np.zeros(3)
    d = _fly(sp, r, zero, push) - _fly(sp, r, zero)
    return summary(d[int(SKIP_S / DT_S):, :2])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("traces", nargs="+", metavar="TRACE.npz")
    ap.add_argument("--autopilot", choices=sorted(RESPONSES), required=True)
    ap.add_argument("--fit-target", type=float, default=0.0, metavar="R",
                    help="the real residual [m/s] to reach: grid σ_w on the first trace")
    ap.add_argument("--shifts", action="store_true", help="the residual with the dead time moved by ±0.15 s")
    ap.add_argument("--tau", type=float, default=0.4, help="the disturbance's correlation time [s]")
    ap.add_argument("--sim-residual", type=float, default=0.0, metavar="S",
                    help="the simulated autopilot's own residual [m/s] (the measurement path's)")
    args = ap.parse_args()
    r = RESPONSES[args.autopilot]
    for path in args.traces:
        s = residual(dict(np.load(path)), r)
        print(f"{path}: rms {s['rms_mps']:.3f} m/s, σ x/y {s['sd_mps']}, 1/e after {s['corr_s']:.2f} s")
        if args.shifts:
            tr = dict(np.load(path))
            rows = [(x, residual(tr, dataclasses.replace(r, delay_s=max(r.delay_s + x, 0.0)))["rms_mps"])
                    for x in np.arange(-0.15, 0.151, 0.05)]
            best = min(rows, key=lambda row: row[1])[0]
            print("  dead time shifted: " + "  ".join(f"{x:+.2f} s {v:.3f}" for x, v in rows)
                  + f"  (least at {best:+.2f} s)")
    if args.fit_target > 0:
        want = math.sqrt(max(args.fit_target ** 2 - args.sim_residual ** 2, 0.0))
        print(f"added residual wanted: {want:.3f} m/s")
        tr = dict(np.load(args.traces[0]))
        for sd in np.arange(0.05, 1.01, 0.05):
            s = added_residual(tr, r, float(sd), args.tau)
            print(f"  σ_w {sd:.2f} m/s², τ_w {args.tau:.2f} s: adds {s['rms_mps']:.3f} m/s "
                  f"(1/e after {s['corr_s']:.2f} s)")
            if s["rms_mps"] >= want:
                break


if __name__ == "__main__":
    main()
