"""The simulated crowd against real pedestrians (ETH/UCY), measured the same way.

    .venv/bin/python bench/crowd_realism.py                       # tables + bench/crowd_realism.png, ≈ 30 s
    .venv/bin/python bench/crowd_realism.py --no-thesis           # the calibrated walkers only
    .venv/bin/python bench/crowd_realism.py --agent-experiments 2000   # more simulated person-time

Real: the six ETH/UCY ``test`` files (eth, hotel, zara1, zara2, students003, students001), read in
place from ``../shared/data/ethucy``. Simulated: the sweep's arena (``sweep`` scenario, 12 m × 12 m)
at every density the sweep flies (0, 0.07, …, 0.35 /m²), on the sweep's own seeds (held out: the
calibration, bench/crowd_calibration.py, walked other seeds), with no drone (the pedestrians'
``oblivious`` reaction, the drone 100 km away), 60 s each, the first 5 s dropped
(``--seed-base`` for other seeds). Two crowds: ``calibrated``, the crowd's defaults
(``CrowdParams()``: the ETH/UCY person–person set ``PER_PER_ETHUCY`` and the speed–density
relation; the scenario's pedestrian speed) and, unless ``--no-thesis``, ``thesis``: the thesis's
Zanlungo set (``PER_PER_ZANLUNGO``), no speed relation, pedestrians at 1.2 ± 0.15 m/s (the
crowd before the calibration). Experiments per level: ⌈agent_experiments / (pedestrians + 1)⌉,
about the same person-time per level.

Everything goes through :mod:`asfm.sim.crowd_stats` (definitions there): trajectories resampled to
the real 0.4 s step, local density = others within 3 m over the walkable area within 3 m,
averaged over 4 s of the person's track; close-encounter episodes (< 0.5 m, 0.1 m hysteresis) per
person-minute; contact fraction = share of person-frames with a neighbour within 0.3 m; nearest-
neighbour distance; the share of person-frames with a neighbour within 0.5 m (``<0.5 m``: time
spent close, where the encounter rate counts entries); speed by central difference over 0.8 s.

Table 0 is the calibration's goals per local-density bin from 0.03 to 0.60 /m²: the encounter rate
within ±30 % of the real one, the median speed of the moving (≥ 0.3 m/s) within ±15 %. Table 1 is
every figure by local-density bin (both sources binned alike). Table 2 is by source: each real file
and each simulated sweep level, at its person-time-weighted mean local density; the sweep's
nominal density (pedestrians / 144 m²) reads lower than its local density, because random-
waypoint walkers gather in the middle of the arena. The figure: encounter rate and median speed
against local density; nearest-neighbour and speed histograms, the simulated person-frames
weighted to the real data's mix of densities (so the histograms compare the same crowding).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import msgspec
import numpy as np

from asfm.sim import crowd_stats as cs
from asfm.sim.crowd import PER_PER_ZANLUNGO, CrowdParams
from asfm.sim.scenario import load_scenario
from asfm.sim.sweep import DEFAULT_DENSITIES

HERE = Path(__file__).resolve().parent
DATA = HERE.parents[1] / "shared" / "data" / "ethucy"
THESIS_SPEED_MPS = 1.2  # the scenarios' pedestrian speed before the calibration [m/s]
GOAL_LO, GOAL_HI, RATE_TOL, SPEED_TOL, ACCEL_TOL = 0.03, 0.60, 0.30, 0.15, 0.30


def crowds(thesis: bool = True) -> dict:
    """name → (CrowdParams, scenario) of the simulated crowds compared with the real one."""
    scn = load_scenario("sweep")
    out = {"calibrated": (CrowdParams.for_reaction("oblivious"), scn)}
    if thesis:
        old = scn.replace(crowd=msgspec.structs.replace(scn.crowd, speed_mps=THESIS_SPEED_MPS))
        cp = CrowdParams.for_reaction("oblivious", person=PER_PER_ZANLUNGO, speed_density=False)
        out["thesis"] = (cp, old)
    return out


def goal_table(real: list[dict], sims: dict[str, list[dict]]) -> str:
    """Per bin of the goals: encounters and moving speed, real and each crowd, the ratio's
    deviation and PASS/fail (rate ±30 %, speed ±15 %); a last line counts the passing bins."""
    names = list(sims)
    head = (f"{'density /m²':<12} {'enc real':>12} " + " ".join(f"{n[:10]:>16}" for n in names)
            + f" {'v real':>6} " + " ".join(f"{n[:10]:>16}" for n in names))
    lines = [head, "-" * len(head)]
    count = {n: [0, 0] for n in names}
    nb = 0
    for i, r in enumerate(real):
        if not (r["density_lo"] >= GOAL_LO - 1e-9 and r["density_hi"] <= GOAL_HI + 1e-9):
            continue
        nb += 1
        enc, spd = [], []
        for n in names:
            x = sims[n][i]
            dr = x["rate_per_person_min"] / r["rate_per_person_min"] - 1.0
            dv = x["speed_moving_median_mps"] / r["speed_moving_median_mps"] - 1.0
            okr, okv = abs(dr) <= RATE_TOL, abs(dv) <= SPEED_TOL
            count[n][0] += okr
            count[n][1] += okv
            enc.append(f"{_f(x['rate_per_person_min'], '5.2f')} {dr:+4.0%} {'PASS' if okr else 'fail'}")
            spd.append(f"{_f(x['speed_moving_median_mps'], '5.2f')} {dv:+4.0%} {'PASS' if okv else 'fail'}")
        lines.append(f"{r['density_lo']:.2f}–{r['density_hi']:.2f}    "
                     f"{r['rate_per_person_min']:5.2f} ±{r['rate_se_per_person_min']:4.2f} "
                     + " ".join(f"{e:>16}" for e in enc)
                     + f" {r['speed_moving_median_mps']:6.2f} " + " ".join(f"{v:>16}" for v in spd))
    lines.append("bins passing: " + ", ".join(f"{n} encounters {c[0]}/{nb}, speed {c[1]}/{nb}"
                                             for n, c in count.items()))
    return "\n".join(lines)


def accel_table(real: list[dict], sims: dict[str, list[dict]]) -> str:
    """Per bin of the goals: the moving person-frames' acceleration p50 / p90 / p99 [m/s²], real
    and each crowd; p90 and p99 within ±30 % PASS/fail (the tail: how hard people turn and stop);
    a last line counts the passing bins."""
    names = list(sims)
    keys = ("accel_moving_p50_mps2", "accel_moving_p90_mps2", "accel_moving_p99_mps2")
    head = (f"{'density /m²':<12} {'real p50/p90/p99':>17} "
            + " ".join(f"{n[:10] + ' p50/p90/p99':>30}" for n in names))
    lines = [head, "-" * len(head)]
    count = {n: 0 for n in names}
    nb = 0
    for i, r in enumerate(real):
        if not (r["density_lo"] >= GOAL_LO - 1e-9 and r["density_hi"] <= GOAL_HI + 1e-9):
            continue
        nb += 1
        cells = []
        for n in names:
            x = sims[n][i]
            ok = all(abs(x[k] / r[k] - 1.0) <= ACCEL_TOL for k in keys[1:])
            count[n] += ok
            cells.append(f"{'/'.join(_f(x[k], '.2f') for k in keys)} "
                         f"({x[keys[1]] / r[keys[1]]:.2f}×, {x[keys[2]] / r[keys[2]]:.2f}×) "
                         f"{'PASS' if ok else 'fail'}")
        lines.append(f"{r['density_lo']:.2f}–{r['density_hi']:.2f}    "
                     f"{'/'.join(_f(r[k], '.2f') for k in keys):>17} " + " ".join(f"{c:>30}" for c in cells))
    lines.append("bins passing (p90 and p99 within ±30 %): "
                 + ", ".join(f"{n} {c}/{nb}" for n, c in count.items()))
    return "\n".join(lines)


def _f(x, fmt):
    """x formatted, or a dash as wide as the format (a bin or level without that figure)."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        width = fmt.split(".")[0]
        return "—".rjust(int(width) if width.isdigit() else 1)
    return format(x, fmt)


def bin_table(real: list[dict], sims: dict[str, list[dict]]) -> str:
    names = list(sims)
    head = (f"{'density /m²':<12} {'src':<8} {'p-min':>6} {'enc/p-min':>9} {'±':>5} {'contact':>8} "
            f"{'NN med':>6} {'NN p10':>6} {'v med':>5} {'v IQR':>11} {'v mov':>5}")
    lines = [head, "-" * len(head)]
    for i, r in enumerate(real):
        rows = [("real", r)] + [(n, sims[n][i]) for n in names]
        for k, (src, x) in enumerate(rows):
            label = f"{r['density_lo']:.2f}–{r['density_hi']:.2f}" if k == 0 else ""
            lines.append(
                f"{label:<12} {src:<8} {x['person_min']:>6.0f} {_f(x['rate_per_person_min'], '9.2f')} "
                f"{_f(x['rate_se_per_person_min'], '5.2f')} "
                f"{_f(x['contact_frac'], '8.4f')} {_f(x['nn_median_m'], '6.2f')} {_f(x['nn_p10_m'], '6.2f')} "
                f"{_f(x['speed_median_mps'], '5.2f')} "
                f"{_f(x['speed_q25_mps'], '.2f')}–{_f(x['speed_q75_mps'], '.2f'):<6} "
                f"{_f(x['speed_moving_median_mps'], '5.2f')}")
    return "\n".join(lines)


def source_table(rows: list[dict]) -> str:
    head = (f"{'source':<22} {'ρ local':>7} {'p-min':>6} {'enc/p-min':>9} {'contact':>8} {'pairs<0.3':>9} "
            f"{'<0.5 m':>6} {'NN med':>6} {'NN p10':>6} {'v med':>5} {'v IQR':>11} {'v mov':>5}")
    lines = [head, "-" * len(head)]
    for x in rows:
        lines.append(
            f"{x['name']:<22} {x['density_mean']:>7.3f} {x['person_min']:>6.0f} "
            f"{_f(x['rate_per_person_min'], '9.2f')} {_f(x['contact_frac'], '8.4f')} "
            f"{_f(x['contact_pair_frac'], '9.1e')} {_f(x['close_frac'], '6.3f')} "
            f"{_f(x['nn_median_m'], '6.2f')} {_f(x['nn_p10_m'], '6.2f')} "
            f"{_f(x['speed_median_mps'], '5.2f')} "
            f"{_f(x['speed_q25_mps'], '.2f')}–{_f(x['speed_q75_mps'], '.2f'):<6} "
            f"{_f(x['speed_moving_median_mps'], '5.2f')}")
    return "\n".join(lines)


def density_weights(sim: cs.Samples, real: cs.Samples, bins=cs.DENSITY_BINS) -> np.ndarray:
    """Per simulated person-frame, the weight that gives the simulated person-frames the real
    data's share in every density bin (0 in bins the real data does not have)."""
    b = np.asarray(bins)

    def share(s):
        h = np.histogram(s.density[np.isfinite(s.density)], b)[0].astype(float)
        return h / h.sum()
    rs, ss = share(real), share(sim)
    ratio = np.divide(rs, ss, out=np.zeros_like(rs), where=ss > 0)
    idx = np.clip(np.searchsorted(b, sim.density, side="right") - 1, 0, len(b) - 2)
    return np.where(np.isfinite(sim.density), ratio[idx], 0.0)


def plot(path: Path, real_bins, real_scenes, sim_bins: dict, sim_levels: dict, real_s, sim_s: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = {"thesis": "tab:red", "calibrated": "tab:blue"}
    fig, ax = plt.subplots(2, 2, figsize=(11.5, 8.4), dpi=110)
    a, b, c, d = ax.ravel()

    def centres(rows):
        return np.array([r["density_mean"] for r in rows])

    ok = [r for r in real_bins if r["episodes"] >= 10]
    x = centres(ok)
    y = np.array([r["rate_per_person_min"] for r in ok])
    err = np.array([r["rate_se_per_person_min"] for r in ok])
    a.errorbar(x, y, yerr=err, fmt="o", color="k", zorder=3,
               label="real, by local-density bin (± Poisson, distinct episodes)")
    for k, r in enumerate(sorted(real_scenes, key=lambda r: r["density_mean"])):
        a.plot(r["density_mean"], r["rate_per_person_min"], "s", mfc="none", color="0.4", ms=8,
               label="real, one file (its mean density)" if k == 0 else None)
        a.annotate(r["name"], (r["density_mean"], r["rate_per_person_min"]), textcoords="offset points",
                   xytext=(8, -14 + 9 * (k % 3)), fontsize=7, color="0.3")
    for n, rows in sim_bins.items():
        rr = [r for r in rows if r["person_min"] >= 5]
        a.plot(centres(rr), [r["rate_per_person_min"] for r in rr], "-", color=colors.get(n, "tab:green"),
               label=f"simulated ({n}), by bin")
        lv = [r for r in sim_levels[n] if r["person_min"] > 0 and r["density_mean"] > 0]
        a.plot([r["density_mean"] for r in lv], [r["rate_per_person_min"] for r in lv], "^",
               color=colors.get(n, "tab:green"), mfc="none", label=f"simulated ({n}), sweep levels")
    a.set_xlabel("local density [people/m²] (others within 3 m / walkable area, 4 s mean)")
    a.set_ylabel("close encounters (< 0.5 m) per person-minute")
    a.set_xlim(0, 0.62)
    a.set_ylim(bottom=0)
    a.grid(alpha=0.3)
    a.legend(fontsize=7)

    def speed_band(axis, rows, color, label, key="speed_median_mps"):
        rr = [r for r in rows if r["person_min"] >= 5]
        xx = centres(rr)
        axis.plot(xx, [r[key] for r in rr], "-o", color=color, ms=3, label=label)
        axis.fill_between(xx, [r["speed_q25_mps"] for r in rr], [r["speed_q75_mps"] for r in rr],
                          color=color, alpha=0.12)

    speed_band(b, real_bins, "k", "real: median (band: IQR)")
    b.plot(centres(real_bins), [r["speed_moving_median_mps"] for r in real_bins], "--", color="k",
           label="real: median of moving (≥ 0.3 m/s)")
    for n, rows in sim_bins.items():
        speed_band(b, rows, colors.get(n, "tab:green"), f"simulated ({n})")
    b.set_xlabel("local density [people/m²]")
    b.set_ylabel("speed [m/s] (central difference over 0.8 s)")
    b.set_xlim(0, 0.62)
    b.set_ylim(0, 2.0)
    b.grid(alpha=0.3)
    b.legend(fontsize=7)

    def real_vs_simulated(ax, field: str, edges, weighted: str) -> None:
        """The real histogram of ``field`` and each simulated crowd's, weighted to the real
        density mix (:func:`density_weights`)."""
        v = getattr(real_s, field)
        ax.hist(v[np.isfinite(v)], edges, density=True, histtype="step", color="k", lw=1.6, label="real")
        for n, s in sim_s.items():
            w, v = density_weights(s, real_s), getattr(s, field)
            f = np.isfinite(v)
            ax.hist(v[f], edges, weights=w[f], density=True, histtype="step",
                    color=colors.get(n, "tab:green"), label=f"simulated ({n}), {weighted}")

    real_vs_simulated(c, "nn", np.linspace(0, 3.0, 61), "weighted to the real density mix")
    c.axvline(cs.ENCOUNTER_M, color="0.5", ls=":")
    c.axvline(cs.CONTACT_M, color="0.5", ls=":")
    c.set_xlabel("nearest-neighbour distance [m] (dotted: 0.3 contact, 0.5 encounter)")
    c.set_ylabel("density of person-frames [1/m]")
    c.legend(fontsize=7)
    c.grid(alpha=0.3)

    real_vs_simulated(d, "speed", np.linspace(0, 2.5, 51), "weighted")
    d.set_xlabel("speed [m/s]")
    d.set_ylabel("density of person-frames [s/m]")
    d.legend(fontsize=7)
    d.grid(alpha=0.3)
    fig.suptitle("Simulated crowd (sweep arena, no drone) vs ETH/UCY test files, both through "
                 "asfm.sim.crowd_stats", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--agent-experiments", type=int, default=960,
                    help="experiments per level × (pedestrians + 1); 960 ≈ 880 person-minutes per level")
    ap.add_argument("--no-thesis", action="store_true", help="the calibrated crowd only")
    ap.add_argument("--seed-base", type=int, default=0,
                    help="seeds of level i: base + i·10⁶ + j (0: the sweep's own seeds)")
    ap.add_argument("--out", type=Path, default=HERE / "crowd_realism.png")
    args = ap.parse_args(argv)
    if not args.data.is_dir():
        print(f"ETH/UCY data not found at {args.data}", file=sys.stderr)
        return 2
    cpu = {}
    t0 = time.process_time()
    real = cs.ethucy_samples(args.data)
    real_all = cs.pool(real.values(), "real (all six)")
    cpu["real"] = time.process_time() - t0
    sets = crowds(thesis=not args.no_thesis)
    sim_bins, sim_levels, sim_all = {}, {}, {}
    for n, (cp, scn) in sets.items():
        t0 = time.process_time()
        lv, _ = cs.simulated_levels(
            DEFAULT_DENSITIES,
            lambda d, scn=scn: cs.balanced_experiments(d, args.agent_experiments, scenario=scn),
            seed_base=args.seed_base, crowd_params=cp, scenario=scn,
        )
        sim_all[n] = cs.pool(lv.values(), f"sim {n}")
        sim_bins[n] = cs.summarize(sim_all[n])
        sim_levels[n] = [dict(cs.summarize(s, None)[0], name=f"{n} @ {d:.2f} nominal") for d, s in lv.items()]
        cpu[f"sim {n}"] = time.process_time() - t0
    real_bins = cs.summarize(real_all)
    real_scenes = [cs.summarize(s, None)[0] for s in real.values()]
    print("Table 0 — the goals by local density: close encounters per person-minute (real ± Poisson) "
          "and median speed of the moving [m/s],\neach crowd's value, its deviation from the real one "
          f"and PASS/fail (encounters ±{RATE_TOL:.0%}, speed ±{SPEED_TOL:.0%})\n")
    print(goal_table(real_bins, sim_bins))
    print("\nTable 0b — the paths' accelerations by local density (moving person-frames, 0.4 s grid, "
          "bench/crowd_calibration.py stage 4's goal on p90 and p99)\n")
    print(accel_table(real_bins, sim_bins))
    print()
    print("Table 1 — by local density (person-minutes, close encounters per person-minute ± Poisson error "
          "on the distinct episodes,\ncontact fraction, nearest neighbour median / p10 [m], speed median and "
          "IQR [m/s], median of moving)\n")
    print(bin_table(real_bins, sim_bins))
    print("\nTable 2 — by source (real files; simulated sweep levels)\n")
    rows = real_scenes + [cs.summarize(real_all, None)[0]]
    for n in sets:
        rows += sim_levels[n] + [cs.summarize(sim_all[n], None)[0]]
    print(source_table(rows))
    print()
    for n, (cp, scn) in sets.items():
        p = cp.person
        rel = (f"speed relation g = {cp.speed_floor:g} + {1 - cp.speed_floor:g}·exp(−(ρ̄/"
               f"{cp.speed_rho0_per_m2:g})²), person forces × g^{cp.repulsion_speed_exponent:g}"
               if cp.speed_density else "no speed relation")
        print(f"{n}: person set k={p.k:g} A={p.A:g} B={p.B:g} d={p.d:g} λ={p.lam:g}, "
              f"cutoff {cp.person_cutoff_m:.2f} m, {rel}, pedestrians {scn.crowd.speed_mps:g} ± "
              f"{scn.crowd.speed_sd_mps:g} m/s")
    plot(args.out, real_bins, real_scenes, sim_bins, sim_levels, real_all, sim_all)
    print(f"\nfigure: {args.out}")
    print("CPU: " + ", ".join(f"{k} {v:.1f} s" for k, v in cpu.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
