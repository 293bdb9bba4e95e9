"""``asfm fit``: learn the force parameters (the thesis's Table 6.1) by differential evolution,
from recorded flights (``--recordings``) or from the companion metric in simulation
(``--metric``). Writes a Table 6.1-style table, the fitness history plot and a parameter file
the daemon config (``model_file = "…"``) and the sweep (``asfm sweep --params``) load.
The method, what is fitted and what is held: ``asfm.sim.fit``."""

from __future__ import annotations

import csv
import importlib.util
import math
import os
import sys
import time
from pathlib import Path

from .common import CliError

DEFAULT_OUT = "fit-results"
SOCIAL_HEAD = ["set", "k [1/s]", "A [m/s²]", "B [m]", "d [m]", "λ"]

EXAMPLES = """examples:
  asfm fit --recordings flight1.mcap flight2.mcap --config /etc/asfm/asfm.toml --lag 0.3
  asfm fit --recordings flight/                  an `asfm export --csv` folder
  asfm fit --metric                              weights and k, B, λ for the sweep's scenario (minutes)
  asfm fit --metric --scenario crowd plaza --popsize 8 --generations 3
  asfm fit --metric --method apf                 the APF baseline's gains, same procedure
then: model_file = "fit-results/params.toml" in the daemon config,
      or asfm sweep --params fit-results/params.toml
"""


def register(sub) -> None:
    p = sub.add_parser(
        "fit",
        help="learn the force parameters (Table 6.1) from recordings or from the companion metric",
        description="Differential evolution (scipy) over the ASFM parameters. --recordings: the "
        "parameters whose ASFM accelerations best explain the drone's recorded ones among the recorded "
        "people (robust soft-L1 loss; fits k, A, B, λ, holds the weights, d and the rest from --config). "
        "--metric: the parameters that maximise the companion performance in simulation on tuning seeds "
        "the sweep never uses, with no more separation-floor breaches and geofence exits than the "
        "starting point. Writes fit_table.md/.csv, fitness_history.png, params.toml, history.csv into --out.",
        epilog=EXAMPLES,
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--recordings", nargs="+", metavar="FILE",
                     help="MCAP files from `asfm record` (mocap frames, and telemetry if recorded), or "
                     "`asfm export --csv` folders / mocap CSV files")
    src.add_argument("--metric", action="store_true", help="fit to the companion metric in simulation")
    p.add_argument("--free", default=None,
                   help="comma-separated parameters to fit (default: k,A,B,lam for recordings; "
                   "alpha,beta,gamma,delta,k_h,c_h,k,B,lam for the metric; xi,eta,rho0_m with --method apf)")
    p.add_argument("--seed", type=int, default=0, help="optimiser seed (and the tuning seeds' block)")
    p.add_argument("--popsize", type=int, default=None,
                   help="population per generation (default 24 for recordings, 12 for the metric)")
    p.add_argument("--generations", type=int, default=None,
                   help="generation limit (default 60 for recordings, 6 for the metric)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help="--metric: local worker processes (default: CPU count, here %(default)s)")
    p.add_argument("--dask", metavar="ADDRESS", default=None,
                   help="--metric: run the simulations on a dask.distributed scheduler")
    p.add_argument("--out", default=DEFAULT_OUT, help="output folder (created)")
    p.add_argument("--params", default=None, metavar="FILE",
                   help="start from this parameter file (what asfm fit writes) instead of the defaults")
    g = p.add_argument_group("recordings")
    g.add_argument("--config", default=None, metavar="FILE",
                   help="the daemon config the drone flew with: the held-fixed parameters "
                   "(default: the daemon's built-in defaults)")
    g.add_argument("--lag", type=float, default=0.2, metavar="S",
                   help="the vehicle's velocity time constant τ [s] (first-order lag)")
    g.add_argument("--delay", type=float, default=0.0, metavar="S", help="the vehicle's dead time [s]")
    g.add_argument("--window", type=float, default=0.4, metavar="S",
                   help="Savitzky–Golay smoothing window for the measured acceleration [s]")
    g.add_argument("--loss-scale", type=float, default=0.5, metavar="M/S2",
                   help="soft-L1 scale σ: residuals beyond it count linearly [m/s²]")
    g.add_argument("--drone", default=None, help="the drone's rigid-body name (default: the only drone body)")
    g.add_argument("--human", default=None,
                   help="the accompanied human's body (default: the only human body)")
    m = p.add_argument_group("metric")
    m.add_argument("--scenario", nargs="+", default=["sweep"], metavar="SCENARIO",
                   help="scenario names or TOML files; the fitness averages over all")
    m.add_argument("--method", choices=("asfm_pred", "apf"), default="asfm_pred", help="the method fitted")
    m.add_argument("--experiments", type=int, default=48,
                   help="tuning experiments per candidate and scenario, split over --densities")
    m.add_argument("--duration", type=float, default=30.0, help="simulated seconds per experiment")
    m.add_argument("--densities", default="0.07,0.21,0.35", help="pedestrian densities [1/m²]")
    m.add_argument("--max-breaches", type=int, default=None,
                   help="constraint: separation-floor breaches allowed on the tuning seeds "
                   "(default: as many as the starting point has)")
    m.add_argument("--max-exits", type=int, default=None,
                   help="constraint: geofence exits allowed (default: as many as the starting point has)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)


def _positive(args, name: str, value, allow_zero: bool = False) -> None:
    if value is None:
        return
    ok = value >= 0 if allow_zero else value > 0
    if not (ok and math.isfinite(value)):
        raise CliError(f"--{name.replace('_', '-')} must be {'≥' if allow_zero else '>'} 0, got {value:g}")


def _run(args) -> int:
    from asfm.sim import fit as F

    for name in ("popsize", "generations", "workers", "experiments"):
        v = getattr(args, name)
        if v is not None and v < 1:
            raise CliError(f"--{name} must be ≥ 1, got {v}")
    if args.popsize is not None and args.popsize < 5:
        raise CliError(f"--popsize must be ≥ 5 (differential evolution mixes three others), "
                       f"got {args.popsize}")
    for name in ("lag", "window", "loss_scale", "duration"):
        _positive(args, name, getattr(args, name))
    _positive(args, "delay", args.delay, allow_zero=True)
    if importlib.util.find_spec("matplotlib") is None:
        raise CliError("the fitness plot needs matplotlib, which is not installed: pip install matplotlib")
    if args.dask and importlib.util.find_spec("distributed") is None:
        raise CliError("--dask needs the optional extra: pip install 'asfm[dask]'")
    try:
        if args.metric:
            return run_metric(args)
        return run_recordings(args)
    except F.FitError as exc:
        raise CliError(str(exc)) from None
    except OSError as exc:
        raise CliError(f"{getattr(exc, 'filename', '') or args.out}: {exc.strerror or exc}") from None


def _bar(total: int, label: str, quiet: bool):
    from .progress import Bar

    return Bar(total, label, enabled=not quiet)


def _write_history(out: Path, history: list[dict]) -> None:
    with (out / "history.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(history[0].keys()))
        w.writeheader()
        w.writerows(history)


def _write_table(out: Path, md: str, rows: list[dict], columns: list[str]) -> None:
    (out / "fit_table.md").write_text(md + "\n")
    with (out / "fit_table.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)


def _base_params(args):
    """(controller, apf) to start from / hold fixed: --params on top of --config or the defaults."""
    from asfm.daemon.config import ConfigError, load_config

    base = None
    if args.config:
        try:
            base = load_config(args.config).model
        except ConfigError as exc:
            raise CliError(f"config: {exc}") from None
    return base


# -- recordings --------------------------------------------------------------------------------


def run_recordings(args) -> int:
    import numpy as np

    from asfm.daemon.model.params import ControllerParams
    from asfm.sim import fit as F

    base = _base_params(args) or ControllerParams()
    if args.params:
        base, _ = F.load_params(args.params, base=base)
    free = F.parse_free(args.free or F.RECORDINGS_FREE, F.SOCIAL)
    popsize, gens = args.popsize or 24, args.generations or 60
    t0 = time.monotonic()
    tracks = []
    for path in args.recordings:
        rec = F.read_recording(path, drone=args.drone, base=base)
        got = F.make_tracks(rec, base, lag_s=args.lag, delay_s=args.delay, window_s=args.window,
                            drone=args.drone, human=args.human)
        n_use = sum(int(t.use.sum()) for t in got)
        print(f"{path}: {rec.t.size} mocap frames, {len(got)} stretch(es), {n_use} samples used"
              + ("" if rec.has_telemetry else " (no telemetry: companion points from the human's track)"),
              file=sys.stderr)
        tracks += got
    obj = F.RecordingsObjective(tracks, base, free, lag_s=args.lag, delay_s=args.delay,
                                loss_scale=args.loss_scale)
    start = F.values_of(base)
    with _bar(gens + 1, "generations", args.quiet) as bar:
        res = F.evolve(obj, free, seed=args.seed, popsize=popsize, generations=gens, init_points=[start],
                       polish=True, tol=1e-4, progress=lambda g, b: bar.advance(1))
    fitted = obj.values(res.x)
    loss_start = obj(np.array([start[n] for n in free]))
    ctrl, _ = F.with_values(base, fitted)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    held = [n for n in F.SOCIAL if n not in free]
    rows = F.table_rows(fitted)
    md = "\n".join([
        "Drone–person parameters fitted to recorded flights (asfm fit --recordings), next to the thesis's "
        "Table 6.1 presets.",
        "",
        F.markdown_table(rows, ["set", *F.SOCIAL], SOCIAL_HEAD),
        "",
        f"Fitted: {', '.join(free)}. Held: {''.join(n + ', ' for n in held)}α {base.alpha:g}, "
        f"β {base.beta:g}, γ {base.gamma:g}, δ {base.delta:g}, k_h {base.height.k_h:g}, "
        f"c_h {base.height.c_h:g}; "
        f"vehicle τ {args.lag:g} s, dead time {args.delay:g} s.",
        f"Loss (mean soft-L1, σ {args.loss_scale:g} m/s²): {loss_start:.5g} at the start, "
        f"{res.fun:.5g} fitted; "
        f"{obj.n_used} samples from {len(args.recordings)} recording(s); {res.evaluations} evaluations, "
        f"{res.seconds:.1f} s.",
    ])
    _write_table(out, md, rows, ["set", *F.SOCIAL])
    _write_history(out, res.history)
    F.plot_history(res.history, out / "fitness_history.png", ylabel="loss (mean soft-L1) [m²/s⁴]", log=True,
                   title=f"asfm fit --recordings: {len(args.recordings)} file(s), {obj.n_used} samples")
    comment = [f"asfm fit --recordings {' '.join(map(str, args.recordings))} (seed {args.seed}, "
               f"{time.strftime('%Y-%m-%d %H:%M')})", f"fitted: {', '.join(free)}; loss {res.fun:.5g}"]
    (out / "params.toml").write_text(F.params_toml(ctrl, comment=comment))
    print(md)
    print(f"wrote {out}/params.toml, fit_table.md, fit_table.csv, fitness_history.png, history.csv "
          f"({time.monotonic() - t0:.1f} s)")
    return 0


# -- metric --------------------------------------------------------------------------------------


def _densities(text: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise CliError(f"--densities: not a comma-separated list of numbers: {text!r}") from None
    if not vals or any(not (v >= 0 and math.isfinite(v)) for v in vals):
        raise CliError(f"--densities: need numbers ≥ 0, got {text!r}")
    return vals


def run_metric(args, method: str | None = None, out_dir: str | Path | None = None) -> int:
    """The metric fit of one method (also what ``asfm sweep --tune`` runs for each)."""
    from asfm.daemon.model.params import ControllerParams
    from asfm.sim import fit as F
    from asfm.sim import sweep as sw
    from asfm.sim.apf import ApfParams
    from asfm.sim.scenario import ScenarioError, load_scenario

    method = method or args.method
    try:
        scenarios = [load_scenario(s) for s in args.scenario]
    except ScenarioError as exc:
        raise CliError(str(exc)) from None
    dens = _densities(args.densities) if isinstance(args.densities, str) else tuple(args.densities)
    base, apf = ControllerParams(), ApfParams(**sw.TUNED_APF)
    if args.params:
        base, apf2 = F.load_params(args.params, base=base, apf=apf)
        apf = apf2 or apf
    allowed = (F.METRIC_FREE + ("A", "d")) if method == "asfm_pred" else F.APF_FREE
    free = F.parse_free(args.free or (F.METRIC_FREE if method == "asfm_pred" else F.APF_FREE), allowed)
    popsize, gens = args.popsize or 12, args.generations or 6
    out = Path(out_dir or args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    n_cand = popsize * (gens + 1)
    print(f"fit --metric {method}: {len(free)} parameters, population {popsize}, ≤ {gens} generations "
          f"(≤ {n_cand} candidates) x {args.experiments} experiments x {len(scenarios)} scenario(s) of "
          f"{args.duration:g} s, {args.workers} worker(s)", file=sys.stderr, flush=True)
    with _bar(n_cand + 1, "candidates", args.quiet) as bar:
        obj = F.MetricObjective(free, method=method, base=base, apf=apf if method == "apf" else None,
                                scenario=scenarios, densities=dens, experiments=args.experiments,
                                duration_s=args.duration, seed=args.seed, workers=args.workers,
                                dask_address=args.dask, max_breaches=args.max_breaches,
                                max_exits=args.max_exits, log=lambda _m: bar.advance(1))
        bar.advance(1)
        init = [F.values_of(base, apf)]
        if method == "asfm_pred":
            d = ControllerParams()  # the daemon's own defaults are a second known-good point
            init.append(F.values_of(F.with_values(base, {k: v for k, v in F.values_of(d).items()
                                                         if k in F.WEIGHTS})[0]))
        try:
            res = F.evolve(obj, free, seed=args.seed, popsize=popsize, generations=gens, init_points=init)
        except RuntimeError as exc:  # the executor (a dask cluster that went away)
            raise CliError(str(exc)) from None
    best = min(obj.evals, key=lambda e: e.fitness)
    ref = obj.reference
    apf_used = apf if method == "apf" else None
    start = F.values_of(base, apf_used)
    fitted = {**start, **best.values}
    ctrl, apf_fit = F.with_values(base, fitted, apf_used)
    names = list(free)
    wrows = [{"set": "start (shipped)", **{n: F._fmt(start[n]) for n in names},
              "rho": f"{ref.performance:.4f}", "breaches": ref.breaches, "exits": ref.exits},
             {"set": "fitted (this run)", **{n: F._fmt(fitted[n]) for n in names},
              "rho": f"{best.performance:.4f}", "breaches": best.breaches, "exits": best.exits}]
    parts = [f"Metric fit of `{method}` (asfm fit --metric): mean companion performance ρ on "
             f"{ref.experiments} tuning experiments ({', '.join(s.name for s in scenarios)}; densities "
             f"{', '.join(f'{x:g}' for x in dens)} /m²; {args.duration:g} s; seeds from TUNING_SEED_BASE), "
             f"constraint: breaches ≤ {obj.max_breaches}, geofence exits ≤ {obj.max_exits}.", "",
             F.markdown_table(wrows, ["set", *names, "rho", "breaches", "exits"],
                              ["set", *names, "ρ (tuning)", "breaches", "exits"])]
    table_rows_out = wrows
    if method == "asfm_pred":
        rows = F.table_rows(fitted)
        parts += ["", "Drone–person set next to the thesis's Table 6.1 presets:", "",
                  F.markdown_table(rows, ["set", *F.SOCIAL], SOCIAL_HEAD)]
        table_rows_out = wrows + rows
    parts += ["", f"{len(obj.evals) + 1} candidates flown, {time.monotonic() - t0:.0f} s; "
              f"scipy: {res.message}"]
    md = "\n".join(parts)
    cols = ["set", *dict.fromkeys(names + (list(F.SOCIAL) if method == "asfm_pred" else [])), "rho",
            "breaches", "exits"]
    _write_table(out, md, table_rows_out, cols)
    _write_history(out, res.history)
    F.plot_history(res.history, out / "fitness_history.png", negate=True, infeasible_above=1.0,
                   ylabel="ρ̄ on the tuning seeds (feasible candidates)",
                   title=f"asfm fit --metric {method}: population {popsize}, "
                   f"{ref.experiments} experiments each")
    with (out / "evaluations.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow([*names, "rho", "breaches", "exits", "fitness"])
        w.writerow([*(ref.values[n] for n in names), ref.performance, ref.breaches, ref.exits, ref.fitness])
        for e in obj.evals:
            w.writerow([*(e.values[n] for n in names), e.performance, e.breaches, e.exits, e.fitness])
    comment = [f"asfm fit --metric --method {method} (seed {args.seed}, {time.strftime('%Y-%m-%d %H:%M')})",
               f"tuning rho {best.performance:.4f} (start {ref.performance:.4f}), breaches {best.breaches}, "
               f"exits {best.exits}"]
    if method == "apf":
        text = F.params_toml(ctrl, apf=apf_fit, comment=comment)
    else:
        text = F.params_toml(ctrl, comment=comment)
    (out / "params.toml").write_text(text)
    print(md)
    print(f"wrote {out}/params.toml, fit_table.md, fit_table.csv, fitness_history.png, history.csv, "
          "evaluations.csv")
    return 0
