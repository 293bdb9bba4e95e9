"""Walker parameters that match real pedestrians: the person–person set and the speed–density relation.

The result is the crowd's default (``asfm.sim.crowd``: ``PER_PER_ETHUCY``, the ``CrowdParams``
speed-relation fields, ``PEDESTRIAN_FREE_SPEED_MPS`` = the scenarios' pedestrian speed);
this script is how it was found.

    .venv/bin/python bench/crowd_calibration.py                  # all stages, ≈ 13 min on one core
    .venv/bin/python bench/crowd_calibration.py --stage2-only    # the grids from STAGE1_BEST, ≈ 2 min
    .venv/bin/python bench/crowd_calibration.py --stage3-only    # the exponent grid, ≈ 40 s
    .venv/bin/python bench/crowd_calibration.py --evaluate       # thesis, previous proposal, default

Target (the ETH/UCY test files through :mod:`asfm.sim.crowd_stats`, every scene pooled, per
local-density bin from 0.03 to 0.60 /m²): the close-encounter rate per person-minute (goal:
within ±30 % in every bin) and the median speed of the moving person-frames (≥ 0.3 m/s: the
real scenes' standing people have no counterpart among walkers that always have a destination;
goal: within ±15 % in every bin).

Fitness, lower is better, each bin's log-ratio in units of its tolerance, so both goals weigh
the same: mean over the bins of (ln(rate_sim / rate_real) / ln 1.3)² + mean of
(ln(speed_sim / speed_real) / ln 1.15)².

Searched jointly (faster walkers at low density meet more often, slower ones at high density
less; scipy differential evolution, common random numbers: every candidate walks the same seeds,
so the fitness is a deterministic function and differences are not noise):

- F₀.₅ = A·exp((d − 0.5)/B) [m/s²], the repulsion at the encounter distance 0.5 m, log-scaled in
  [0.5, 6]. In this force law d is not a separate parameter: A·exp((d − r)/B) =
  (A·e^(d/B))·e^(−r/B), and the cutoff d + B·ln(A/f_min) is unchanged by the same trade; so d
  stays the thesis's 0.16 m and A follows from F₀.₅ and B.
- B [m] the range, in [0.25, 1.2]; k [1/s] the goal relaxation, in [2, 6]; λ held at 0.986
  (the previous person-only search's value: people behind count almost as much as those ahead);
- ρ0 [1/m²], the speed relation's density scale, in [0.1, 0.45], and g_min, its floor, in
  [0.3, 0.75] (``CrowdParams.speed_factor``: g = g_min + (1 − g_min)·exp(−(ρ̄/ρ0)²), ρ̄ the perceived
  density within 2 m low-passed over 2 s; ``max_neighbours`` raised above 12 where needed so the
  list counts everyone within 2 m up to the density where g reaches its floor);
- v0 [m/s], the pedestrians' mean desired (free) speed, in [1.25, 1.6] (sd 0.15 kept; the
  accompanied human keeps the scenario's 1.1).

The person–person forces on a walker are scaled by its speed factor g^p (``CrowdParams.
repulsion_speed_exponent`` p, 1 here: without it the slowed walkers of the dense levels are pushed into a
lattice and their encounter rate falls to 3–13 % of the real one above 0.25 /m², whatever the
set; a probe of this search). The neighbour cutoff (``negligible_mps2``, 0.05 m/s²) is held.

Stage 2, a minimax grid: the objective is chaotic (one change in a force reshuffles every
trajectory), and the goals bound the worst bin, which the mean of squares does not aim at. So
the stage-1 best's k, λ, ρ0, g_min, v0 are kept and B × F₀.₅ is walked on a 3 × 3 grid around
it at twice the person-time (480 agent-experiments per level); the point with the smallest
worst-bin score max(|ln rate ratio| / ln 1.3, |ln speed ratio| / ln 1.15) (≤ 1: both goals met
in every bin) wins, the fitness breaking ties. The stage-1 best is scored the same way beside it.

Runs: the ``sweep`` arena (12 m × 12 m, two pillars), no drone (the ``oblivious`` reaction), at
the sweep's densities 0.07 … 0.35, 60 s each with the first 5 s dropped, experiments per level
⌈240 / (pedestrians + 1)⌉ (about 250 person-minutes per level), calibration seeds from
``7.9·10⁹`` (the sweep uses 0 … and the metric fit 7·10⁹ + small offsets). The result is then
checked on the sweep's own seeds (held out) by ``bench/crowd_realism.py``.

Stage 3, the repulsion's speed exponent: person–person forces × g^p (p = 1 in stages 1–2; see
:func:`stage3`), a grid of p × F₀.₅ at twice the person-time, the same minimax choice.

Result (this machine, one core, 2026-12-24): stage 1, 160 candidates in 690 s CPU (4.3 s each):
k 5.11, F₀.₅ 5.39 (A 8.36), B 0.776, ρ0 0.358, g_min 0.515, v0 1.45, fitness 1.47 (thesis set:
8.4), worst bin 1.69 tolerances (speed within ±15 % everywhere, encounters 0.68–1.56×); stage 2,
9 points, 54 s: the stage-1 best kept; stage 3 (p 2, F₀.₅ × 1.1 … 1.25), 4 points, 36 s: p 2,
F₀.₅ 6.47 (A 10.03), the only point with both goals met in every bin (encounters 0.72–1.11×,
speed 0.94–1.13×). That is the default (``asfm.sim.crowd.PER_PER_ETHUCY``, ``CrowdParams``
speed_rho0_per_m2 0.358, speed_floor 0.515, repulsion_speed_exponent 2, the scenarios'
pedestrian speed_mps 1.45); its held-out figures are bench/crowd_realism.py's.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import msgspec
import numpy as np

from asfm.daemon.model.params import PER_PER_ZANLUNGO, SocialParams
from asfm.sim import crowd_stats as cs
from asfm.sim.crowd import PEDESTRIAN_FREE_SPEED_MPS, CrowdParams
from asfm.sim.scenario import load_scenario
from asfm.sim.sweep import DEFAULT_DENSITIES

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "ethucy"
CALIBRATION_SEED_BASE = 7_900_000_000
FIT_LO, FIT_HI = 0.03, 0.60  # the bins the fitness covers [1/m²]
RATE_TOL, SPEED_TOL = 0.30, 0.15  # the goals: ±30 % encounters, ±15 % moving speed
ACCEL_TOL = 0.30  # stage 4: ±30 % on the moving accelerations' p90 and p99
D_FIXED = PER_PER_ZANLUNGO.d
LAM_FIXED = 0.986
# log10 F0.5 [m/s²], B [m], k [1/s], ρ0 [1/m²], g_min [-], v0 [m/s]
BOUNDS = [(math.log10(0.5), math.log10(6.0)), (0.25, 1.2), (2.0, 6.0), (0.1, 0.45), (0.3, 0.75), (1.25, 1.6)]
# One member of the initial population: the previous person set (F0.5 3.6, B 0.85, k 3.9) with
# the speed relation fitted by eye to the real moving speeds (ρ0 0.25, g_min 0.45, v0 1.45)
X0 = [math.log10(3.6), 0.85, 3.9, 0.25, 0.45, 1.45]
THESIS_SPEED_MPS = 1.2  # the scenarios' pedestrian speed before the speed relation
# The previous person-only search's result (no speed relation; k 3.9, F0.5 3.6, B 0.85)
PREVIOUS_PERSON = SocialParams(k=3.9, A=5.37, B=0.85, d=0.16, lam=0.986)
# The stage-1 result of the run reported above, as printed (3 digits; the grids were walked from
# these): (person set, ρ0, g_min, v0), for --stage2-only / --stage3-only. The objective is chaotic:
# from A 8.356 (the unrounded F0.5 5.385) the stage-3 grid moves single bins by up to ±15 %, and
# F0.5 × 1.15 passes there too.
STAGE1_BEST = (SocialParams(k=5.11, A=8.36, B=0.776, d=D_FIXED, lam=LAM_FIXED), 0.358, 0.515, 1.45)
STAGE3_P = (2.0,)  # the repulsion's speed exponent (CrowdParams.repulsion_speed_exponent)
STAGE3_F05_STEPS = (1.1, 1.15, 1.2, 1.25)  # × the stage-2 F0.5
STAGE2_B_STEPS = (0.85, 1.0, 1.15)  # × the stage-1 B
STAGE2_F05_STEPS = (0.9, 1.0, 1.1)  # × the stage-1 F0.5


class Walkers(msgspec.Struct, frozen=True):
    """One search point: the person–person set, the speed relation, the pedestrians' mean v0."""

    person: SocialParams
    rho0: float = 0.25
    g_min: float = 0.45
    v0: float = PEDESTRIAN_FREE_SPEED_MPS
    speed_density: bool = True
    exponent: float = 1.0  # CrowdParams.repulsion_speed_exponent
    desired_accel: float = 0.0  # CrowdParams.desired_accel_mps2 (0: the classic walker)

    def crowd_params(self) -> CrowdParams:
        # room in the neighbour list for every other within 2 m up to where g reaches its floor
        sat = self.rho0 * math.sqrt(math.log(100.0)) * math.pi * 2.0**2
        return CrowdParams.for_reaction("oblivious", person=self.person, speed_density=self.speed_density,
                                        speed_rho0_per_m2=self.rho0, speed_floor=self.g_min,
                                        repulsion_speed_exponent=self.exponent,
                                        desired_accel_mps2=self.desired_accel,
                                        max_neighbours=max(12, math.ceil(sat)))

    def scenario(self):
        scn = load_scenario("sweep")
        return scn.replace(crowd=msgspec.structs.replace(scn.crowd, speed_mps=self.v0))


def walkers_from_x(x) -> Walkers:
    f05, B, k = 10.0 ** x[0], float(x[1]), float(x[2])
    person = SocialParams(k=k, A=f05 * math.exp((0.5 - D_FIXED) / B), B=B, d=D_FIXED, lam=LAM_FIXED)
    return Walkers(person, rho0=float(x[3]), g_min=float(x[4]), v0=float(x[5]))


def force_at_half_metre(p: SocialParams) -> float:
    return p.A * math.exp((p.d - 0.5) / p.B)


def sim_rows(w: Walkers, seed_base: int = CALIBRATION_SEED_BASE, agent_experiments: int = 240):
    scn = w.scenario()
    levels, _ = cs.simulated_levels(
        DEFAULT_DENSITIES[1:], lambda d: cs.balanced_experiments(d, agent_experiments, scenario=scn),
        seed_base=seed_base, crowd_params=w.crowd_params(), scenario=scn,
    )
    return cs.summarize(cs.pool(levels.values(), "sim"))


def compare(sim: list[dict], real: list[dict], accel: bool = False) -> dict:
    """Per fitted bin: the rate and moving-speed ratios sim / real (and with ``accel`` the moving
    acceleration's p90 and p99 ratios), the fitness, the worst bin in tolerance units (≤ 1: every
    goal met everywhere) and the pass flags."""
    sel = [i for i, r in enumerate(real)
           if r["density_lo"] >= FIT_LO - 1e-9 and r["density_hi"] <= FIT_HI + 1e-9]

    def ratio(key):
        return np.array([sim[i][key] / real[i][key] for i in sel])

    def units(x, tol):  # no encounter in a bin: ln 0 → a large finite penalty the search can climb out of
        return np.log(np.maximum(np.nan_to_num(x, nan=1e-3), 1e-3)) / math.log(1.0 + tol)

    rate, v = ratio("rate_per_person_min"), ratio("speed_moving_median_mps")
    lr, lv = units(rate, RATE_TOL), units(v, SPEED_TOL)
    out = {
        "bins": [(real[i]["density_lo"], real[i]["density_hi"]) for i in sel],
        "rate_ratio": rate,
        "speed_ratio": v,
        "fitness": float(np.mean(lr**2) + np.mean(lv**2)),
        "worst": float(max(np.max(np.abs(lr)), np.max(np.abs(lv)))),
        "rate_ok": bool(np.all(np.abs(rate - 1.0) <= RATE_TOL)),
        "speed_ok": bool(np.all(np.abs(v - 1.0) <= SPEED_TOL)),
    }
    if accel:  # the tail of the paths' bends: one goal, its two quantiles weighed half each
        a90, a99 = ratio("accel_moving_p90_mps2"), ratio("accel_moving_p99_mps2")
        l90, l99 = units(a90, ACCEL_TOL), units(a99, ACCEL_TOL)
        out.update(accel90_ratio=a90, accel99_ratio=a99,
                   fitness=out["fitness"] + 0.5 * float(np.mean(l90**2) + np.mean(l99**2)),
                   worst=max(out["worst"], float(np.max(np.abs(l90))), float(np.max(np.abs(l99)))),
                   accel_ok=bool(np.all(np.abs(a90 - 1.0) <= ACCEL_TOL)
                                 and np.all(np.abs(a99 - 1.0) <= ACCEL_TOL)))
    return out


def with_f05(p: SocialParams, B: float, f05: float) -> SocialParams:
    """``p`` with range B and the strength that gives the force f05 [m/s²] at 0.5 m."""
    return replace(p, B=B, A=f05 * math.exp((0.5 - p.d) / B))


def describe(w: Walkers) -> str:
    p = w.person
    rel = f"ρ0={w.rho0:.3g} g_min={w.g_min:.3g}" if w.speed_density else "no speed relation"
    aw = f", a_w={w.desired_accel:.3g}" if w.desired_accel > 0 else ""
    return (f"k={p.k:.3g} A={p.A:.4g} B={p.B:.3g} d={p.d:.3g} lam={p.lam:.3g} "
            f"(F0.5={force_at_half_metre(p):.3g} m/s²), {rel}, v0={w.v0:.3g}, p={w.exponent:g}{aw}")


def report(name: str, c: dict, cpu_s: float | None = None) -> None:
    tail = f"  [{cpu_s:.1f} s CPU]" if cpu_s is not None else ""
    print(f"{name}: fitness {c['fitness']:.3f}  worst {c['worst']:.2f}  rate ±30 % "
          f"{'PASS' if c['rate_ok'] else 'fail'}  speed ±15 % {'PASS' if c['speed_ok'] else 'fail'}{tail}")
    print("   bin          " + " ".join(f"{lo:.2f}-{hi:.2f}" for lo, hi in c["bins"]))
    print("   rate ratio   " + " ".join(f"{x:9.2f}" for x in c["rate_ratio"]))
    print("   speed ratio  " + " ".join(f"{x:9.2f}" for x in c["speed_ratio"]), flush=True)
    if "accel90_ratio" in c:
        print(f"   accel ±30 % {'PASS' if c['accel_ok'] else 'fail'}")
        print("   accel p90    " + " ".join(f"{x:9.2f}" for x in c["accel90_ratio"]))
        print("   accel p99    " + " ".join(f"{x:9.2f}" for x in c["accel99_ratio"]), flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--maxiter", type=int, default=4)
    ap.add_argument("--popsize", type=int, default=5, help="DE population per dimension (6 dimensions)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--agent-experiments", type=int, default=240)
    ap.add_argument("--evaluate", action="store_true",
                    help="only the thesis set, the previous proposal and the default")
    ap.add_argument("--stage2-only", action="store_true", help="only the grids, from STAGE1_BEST")
    ap.add_argument("--stage3-only", action="store_true", help="only the exponent grid, from STAGE1_BEST")
    ap.add_argument("--accel", action="store_true",
                    help="stage 4: the search with the desired-velocity limit and the acceleration goal")
    ap.add_argument("--workers", type=int, default=1, help="stage 4: candidates evaluated in parallel")
    args = ap.parse_args(argv)
    if not args.data.is_dir():
        print(f"ETH/UCY data not found at {args.data}", file=sys.stderr)
        return 2
    real = cs.summarize(cs.pool(cs.ethucy_samples(args.data).values(), "real"))

    def run(w: Walkers, n=args.agent_experiments):
        t0 = time.process_time()
        c = compare(sim_rows(w, agent_experiments=n), real)
        return c, time.process_time() - t0

    if args.evaluate:
        d = CrowdParams()
        for name, w in (
            ("thesis  ", Walkers(PER_PER_ZANLUNGO, v0=THESIS_SPEED_MPS, speed_density=False)),
            ("previous", Walkers(PREVIOUS_PERSON, v0=THESIS_SPEED_MPS, speed_density=False)),
            ("default ", Walkers(d.person, d.speed_rho0_per_m2, d.speed_floor, PEDESTRIAN_FREE_SPEED_MPS,
                                 exponent=d.repulsion_speed_exponent)),
        ):
            c, t = run(w)
            report(f"{name} {describe(w)}", c, t)
        return 0
    if args.stage3_only:
        stage3(args, real, Walkers(*STAGE1_BEST))
        return 0
    if args.accel:
        stage4(args, real)
        return 0
    w1 = Walkers(*STAGE1_BEST) if args.stage2_only else stage1(args, real)
    stage3(args, real, stage2(args, real, w1))
    return 0


def stage1(args, real) -> Walkers:
    """Differential evolution over (log10 F₀.₅, B, k, ρ0, g_min, v0); returns the best point."""
    from scipy.optimize import differential_evolution

    cpu0 = time.process_time()
    n_eval = [0]
    best = [math.inf]

    def fitness(x):
        n_eval[0] += 1
        w = walkers_from_x(x)
        c = compare(sim_rows(w, agent_experiments=args.agent_experiments), real)
        if c["fitness"] < best[0]:
            best[0] = c["fitness"]
            print(f"  eval {n_eval[0]:4d}  {time.process_time() - cpu0:7.1f} s  fitness {c['fitness']:.3f}  "
                  f"worst {c['worst']:.2f}  {describe(w)}", flush=True)
        return c["fitness"]

    res = differential_evolution(fitness, BOUNDS, maxiter=args.maxiter, popsize=args.popsize, seed=args.seed,
                                 polish=False, tol=1e-3, init="sobol", updating="immediate", x0=X0)
    cpu = time.process_time() - cpu0
    w = walkers_from_x(res.x)
    print(f"\nDE: {n_eval[0]} evaluations, {cpu:.0f} s CPU ({cpu / max(n_eval[0], 1):.1f} s each), "
          f"{res.message}")
    c = compare(sim_rows(w, agent_experiments=args.agent_experiments), real)
    report("stage 1 best " + describe(w), c)
    print(f"STAGE1_BEST = ({w.person!r}, {w.rho0:.4g}, {w.g_min:.4g}, {w.v0:.4g})")
    return w


def stage2(args, real, w1: Walkers) -> Walkers:
    """The B × F₀.₅ grid around ``w1`` at twice the person-time; the smallest worst bin wins."""
    n = 2 * args.agent_experiments
    cpu0 = time.process_time()
    p1 = w1.person
    B1, f1 = p1.B, force_at_half_metre(p1)
    cands = [("stage 1 best", w1)] + [
        (f"B {B1 * b:.3g} F0.5 {f1 * f:.3g}", replace_person(w1, with_f05(p1, B1 * b, f1 * f)))
        for b in STAGE2_B_STEPS for f in STAGE2_F05_STEPS if (b, f) != (1.0, 1.0)]
    scored = []
    for name, w in cands:
        c = compare(sim_rows(w, agent_experiments=n), real)
        scored.append((c["worst"], c["fitness"], name, w, c))
        print(f"  {name:<18} worst {c['worst']:.2f}  fitness {c['fitness']:.3f}  {describe(w)}", flush=True)
    _, _, name, w, c = min(scored, key=lambda s: (round(s[0], 2), s[1]))
    print(f"\nstage 2: {len(cands)} points, {time.process_time() - cpu0:.0f} s CPU")
    report(f"best ({name}) " + describe(w), c)
    p = w.person
    print(f"\nPER_PER_ETHUCY = SocialParams(k={p.k:.3g}, A={p.A:.3g}, B={p.B:.3g}, d={p.d:.3g}, "
          f"lam={p.lam:.3g})\nspeed_rho0_per_m2={w.rho0:.3g}, speed_floor={w.g_min:.3g}, "
          f"pedestrians' speed_mps={w.v0:.3g}")
    return w


def stage3(args, real, w2: Walkers) -> Walkers:
    """The repulsion's speed exponent p (STAGE3_P) × F₀.₅ (STAGE3_F05_STEPS × w2's) at twice the
    person-time: with p = 1 the dense bins still meet too rarely and the sparse ones too often
    (the stage-1 best: rate ratio 0.68–0.76 above 0.2 /m², 1.35–1.56 at 0.06–0.16), p = 2 lowers
    the push where people are slowed, a stronger F₀.₅ raises it where they walk free."""
    n = 2 * args.agent_experiments
    f2 = force_at_half_metre(w2.person)
    scored = []
    for p in STAGE3_P:
        for m in STAGE3_F05_STEPS:
            w = msgspec.structs.replace(w2, exponent=p, person=with_f05(w2.person, w2.person.B, f2 * m))
            c = compare(sim_rows(w, agent_experiments=n), real)
            scored.append((c["worst"], c["fitness"], w, c))
            report(f"  p {p:g} F0.5 ×{m:g} " + describe(w), c)
    _, _, w, c = min(scored, key=lambda s: (round(s[0], 2), s[1]))
    report(f"best, p {w.exponent:g} " + describe(w), c)
    return w


# Stage 4: log10 F0.5 [m/s²], B [m], k [1/s], λ [-], a_w [m/s²], ρ0 [1/m²], g_min [-], v0 [m/s];
# the speed exponent p held at stage 3's 2.
BOUNDS4 = [(math.log10(0.5), math.log10(8.0)), (0.25, 1.2), (1.5, 6.0), (0.1, 1.0), (0.3, 1.5),
           (0.1, 0.6), (0.3, 0.75), (1.25, 1.7)]


def walkers4_from_x(x) -> Walkers:
    f05, B, k, lam = 10.0 ** x[0], float(x[1]), float(x[2]), float(x[3])
    person = SocialParams(k=k, A=f05 * math.exp((0.5 - D_FIXED) / B), B=B, d=D_FIXED, lam=lam)
    return Walkers(person, rho0=float(x[5]), g_min=float(x[6]), v0=float(x[7]), exponent=2.0,
                   desired_accel=float(x[4]))


def _fitness4(x, real, n):
    return compare(sim_rows(walkers4_from_x(x), agent_experiments=n), real, accel=True)["fitness"]


def stage4(args, real) -> Walkers:
    """Differential evolution over BOUNDS4 with the acceleration goal (:func:`compare`, accel):
    the walkers' desired velocity limited to a_w (CrowdParams.desired_accel_mps2), from the
    default set with a_w 0.6 in the initial population."""
    import functools

    from scipy.optimize import differential_evolution

    d = CrowdParams()
    x0 = [math.log10(force_at_half_metre(d.person)), d.person.B, d.person.k, d.person.lam, 0.6,
          d.speed_rho0_per_m2, d.speed_floor, PEDESTRIAN_FREE_SPEED_MPS]
    t0 = time.time()
    gen = [0]

    def callback(xk, convergence=None):
        gen[0] += 1
        w = walkers4_from_x(xk)
        print(f"  generation {gen[0]}  {time.time() - t0:7.1f} s wall  best {describe(w)}", flush=True)

    fit = functools.partial(_fitness4, real=real, n=args.agent_experiments)
    res = differential_evolution(fit, BOUNDS4, maxiter=args.maxiter, popsize=args.popsize, seed=args.seed,
                                 polish=False, tol=1e-3, init="sobol", x0=x0, callback=callback,
                                 workers=args.workers,
                                 updating="deferred" if args.workers > 1 else "immediate")
    w = walkers4_from_x(res.x)
    print(f"\nstage 4: {res.nfev} evaluations, {time.time() - t0:.0f} s wall, fitness {res.fun:.3f}, "
          f"{res.message}")
    for n in (args.agent_experiments, 2 * args.agent_experiments):
        report(f"stage 4 best at {n} agent-experiments " + describe(w),
               compare(sim_rows(w, agent_experiments=n), real, accel=True))
    return w


def replace_person(w: Walkers, person: SocialParams) -> Walkers:
    return msgspec.structs.replace(w, person=person)


if __name__ == "__main__":
    sys.exit(main())
