"""``asfm sweep``: the batched evaluation of ASFM (with and without prediction) against APF over
pedestrian density (the thesis's Fig 6.4), and the tuning procedure that picks both methods'
gains."""

from __future__ import annotations

import os


def register(sub) -> None:
    p = sub.add_parser(
        "sweep",
        help="evaluate asfm_pred / asfm / apf over pedestrian density (results.csv, summary.csv, plot)",
        description="Run E experiments split evenly over methods and densities (paired seeds) and write "
        "results.csv, summary.csv and performance_vs_density.png into --out.",
    )
    p.add_argument("--experiments", type=int, default=10000, help="total experiments (default 10000)")
    p.add_argument("--out", required=True, help="output folder (created)")
    p.add_argument(
        "--workers",
        type=int,
        default=os.cpu_count() or 1,
        help="local worker processes (default: CPU count); results do not depend on it",
    )
    p.add_argument(
        "--dask",
        metavar="ADDRESS",
        default=None,
        help="run the batches on a dask.distributed scheduler (needs the 'dask' extra)",
    )
    p.add_argument("--seed", type=int, default=0, help="sweep seed (default 0)")
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        help="simulated seconds per experiment (default: the scenario's, 60 s)",
    )
    p.add_argument("--dt", type=float, default=0.05, help="simulation step [s] (default 0.05)")
    p.add_argument(
        "--densities",
        default=None,
        help="comma-separated pedestrian densities [1/m²] (default 0,0.07,0.14,0.21,0.28,0.35)",
    )
    p.add_argument("--methods", default=None, help="comma-separated subset of asfm_pred,asfm,apf")
    p.add_argument("--scenario", default="sweep", help="scenario name or TOML file (default: sweep)")
    p.add_argument("--batch-size", type=int, default=128, help="experiments per batch (default 128)")
    p.add_argument(
        "--tune",
        action="store_true",
        help="instead of sweeping, run the tuning procedure for ASFM and APF (tuning seeds) and "
        "write tuning.csv",
    )
    p.add_argument("--candidates", type=int, default=24, help="--tune: candidates per method (default 24)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)


def _floats(text: str, what: str) -> tuple[float, ...]:
    from asfm.cli.main import CliError

    try:
        vals = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError as exc:
        raise CliError(f"--{what}: not a comma-separated list of numbers: {text!r}") from exc
    if not vals:
        raise CliError(f"--{what}: empty list")
    return vals


def _run(args) -> int:
    from asfm.cli.main import CliError
    from asfm.sim import sweep as sw
    from asfm.sim.scenario import ScenarioError, load_scenario

    if args.experiments < 1:
        raise CliError("--experiments must be >= 1")
    if args.workers < 1:
        raise CliError("--workers must be >= 1")
    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as exc:
        raise CliError(str(exc)) from exc
    kw = {"scenario": scenario, "duration_s": args.duration, "dt_s": args.dt, "batch_size": args.batch_size}
    if args.densities:
        dens = _floats(args.densities, "densities")
        if any(d < 0 for d in dens):
            raise CliError("--densities must be >= 0")
        kw["densities"] = dens
    if args.methods:
        methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
        bad = [m for m in methods if m not in sw.METHODS]
        if bad:
            raise CliError(f"--methods: unknown {', '.join(bad)} (expected {', '.join(sw.METHODS)})")
        kw["methods"] = methods

    if args.tune:
        return _tune(args, sw, scenario, kw)
    try:
        summary = sw.run_sweep(
            args.out,
            args.experiments,
            workers=args.workers,
            dask_address=args.dask,
            seed=args.seed,
            progress=not args.quiet,
            **kw,
        )
    except (ValueError, RuntimeError) as exc:
        raise CliError(str(exc)) from exc
    print(sw.format_summary(summary))
    print(f"wrote {os.path.join(args.out, 'results.csv')}, summary.csv, performance_vs_density.png")
    return 0


def _tune(args, sw, scenario, kw) -> int:
    import csv

    os.makedirs(args.out, exist_ok=True)
    rows = []
    wanted = [m for m in ("asfm_pred", "apf") if m in kw.get("methods", ("asfm_pred", "apf"))]
    for method in wanted:
        best, scored = sw.tune(
            method, candidates=args.candidates, seed=args.seed, workers=args.workers, scenario=scenario
        )
        print(f"{method}: best " + " ".join(f"{k}={v:.4g}" for k, v in best.items()))
        for i, (score, pt) in enumerate(scored):
            rows.append(
                {
                    "method": method,
                    "candidate": i,
                    "score": score,
                    "params": " ".join(f"{k}={v:.6g}" for k, v in pt.items()),
                    "chosen": pt is best,
                }
            )
    path = os.path.join(args.out, f"tuning_{'_'.join(wanted)}.csv")
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {path}")
    return 0
