"""``asfm predict``: evaluate the human path predictors on real pedestrians, train the default.

asfm predict eval  [--data DIR|FILE] [--json PATH] [--csv PATH] [--plots DIR] [--scenes a,b]
asfm predict train --data DIR --out FILE
"""

from __future__ import annotations

import json
from pathlib import Path

DEFAULT_DATA = Path("..") / "shared" / "data" / "ethucy"
QUICK_TRAIN_EVERY = 20  # --quick fits the improved model on every 20th training window

EVAL_EXAMPLES = """examples:
  asfm predict eval --quick                 about a minute (the improved model on 1/20 of the windows)
  asfm predict eval --json eval.json --plots plots/   the full table: 3-10 min on 2 cores
  asfm predict eval --scenes eth,hotel      a subset of the five scenes
  asfm predict eval --data my_walk.txt      the shipped model on one 'frame ped_id x y' file
"""
TRAIN_EXAMPLES = """examples:
  asfm predict train --data ../shared/data/ethucy --out predictor.json   about 20 s
"""


def register(sub) -> None:
    p = sub.add_parser("predict", help="human path predictor: ETH/UCY evaluation and training",
                       epilog=EVAL_EXAMPLES + TRAIN_EXAMPLES.removeprefix("examples:\n"))
    s = p.add_subparsers(dest="predict_command", metavar="ACTION", required=True)

    e = s.add_parser(
        "eval",
        help="evaluate constant velocity, the thesis regression and the improved model on ETH/UCY",
        description="Leave-one-scene-out evaluation: fit on each scene's train/, report val/ and test/. "
        "With a single file of 'frame ped_id x y' rows, evaluates the shipped default and "
        "constant velocity on it instead.",
        epilog=EVAL_EXAMPLES,
    )
    e.add_argument(
        "--data",
        default=str(DEFAULT_DATA),
        help="ETH/UCY-layout folder or one file, relative to the working folder (default: %(default)s)",
    )
    e.add_argument("--quick", action="store_true",
                   help=f"about a minute: fit the improved model on every {QUICK_TRAIN_EVERY}th training "
                   "window (close to the full table; without --quick: the published figures)")
    e.add_argument("--quiet", action="store_true", help="no progress bar")
    e.add_argument("--json", metavar="PATH", help="write every row of the results as JSON")
    e.add_argument("--csv", metavar="PATH", help="write every row of the results as CSV")
    e.add_argument(
        "--plots", metavar="DIR", help="write the cost-vs-iteration and forecast-vs-truth plots here"
    )
    e.add_argument("--scenes",
                   help="comma-separated subset of eth,hotel,univ,zara1,zara2 (default: all found)")
    e.add_argument(
        "--weights", metavar="FILE", help="predictor file for single-file evaluation (default: shipped)"
    )
    e.set_defaults(func=_eval)

    t = s.add_parser("train", help="train the default predictor on all training splits and save it",
                     epilog=TRAIN_EXAMPLES)
    t.add_argument("--data", required=True, help="ETH/UCY-layout folder")
    t.add_argument("--out", required=True, help="output predictor file (JSON)")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=_train)


class _Steps:
    """Progress of a sequence of announced steps: each message starts the next step, so the
    previous one is done (the library reports "starting X", not "X done")."""

    def __init__(self, bar) -> None:
        self.bar = bar
        self.started = 0

    def __call__(self, msg: str) -> None:
        self.bar.describe(msg)
        if self.started:
            self.bar.advance(1)
        self.started += 1


def _eval(args) -> int:
    from asfm.cli.common import CliError
    from asfm.sim import prediction as pr

    data = Path(args.data)
    if args.plots:
        import importlib.util

        if importlib.util.find_spec("matplotlib") is None:
            raise CliError("--plots needs matplotlib, which is not installed: pip install matplotlib")
    if not data.exists():
        raise CliError(f"--data {data}: no such file or folder (the ETH/UCY splits; see its README)")
    try:
        if data.is_file():
            from asfm.daemon.model.predictor import load_predictor

            rows = pr.evaluate_file(data, load_predictor(args.weights))
            print(f"{data.name}: {rows[0]['n_windows']} windows (8 observed, 12 predicted)")
            for r in rows:
                print(f"  {r['model']:28s} ADE {r['ade_m']:.3f} m  FDE {r['fde_m']:.3f} m")
            ev = None
        else:
            scenes = [x.strip() for x in args.scenes.split(",") if x.strip()] if args.scenes else None
            scenes = scenes or pr.find_scenes(data)
            protocols = (pr.STANDARD, pr.THESIS)
            from .progress import Bar

            with Bar(len(protocols) * len(scenes), "fits", enabled=not args.quiet) as bar:
                ev = pr.evaluate_ethucy(data, scenes=scenes, protocols=protocols, progress=_Steps(bar),
                                        train_every=QUICK_TRAIN_EVERY if args.quick else 1)
                bar.advance(1)
            rows = ev.rows
            print("Standard protocol (8 observed, 12 predicted), test splits, ADE / FDE [m]:")
            print(pr.format_table(ev, "standard", "test"))
            print("\nSame, val splits (selection):")
            print(pr.format_table(ev, "standard", "val"))
            print("\nThesis setting (5 differences observed, 10 predicted), test splits, RMSE [m]:")
            print(pr.format_table(ev, "thesis", "test"))
            if args.quick:
                print(f"\n(quick: the improved model saw every {QUICK_TRAIN_EVERY}th training window; "
                      "the full evaluation is `asfm predict eval`, 3-10 minutes on 2 cores)")
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")
        print(f"wrote {args.json}")
    if args.csv:
        pr.write_csv(rows, args.csv)
        print(f"wrote {args.csv}")
    if args.plots and ev is not None:
        out = Path(args.plots)
        out.mkdir(parents=True, exist_ok=True)
        pr.plot_cost_history(ev, out / "cost_vs_iteration.png")
        for scene in ev.examples:
            pr.plot_examples(ev, out / f"forecast_{scene}.png", scene)
        print(f"wrote plots to {out}")
    return 0


def _train(args) -> int:
    from asfm.cli.common import CliError
    from asfm.daemon.model.predictor import save_predictor
    from asfm.sim import prediction as pr

    from .progress import Bar

    try:
        n_files = len(pr.all_training_files(args.data))
        # one step per file read, one for the fit (the fit itself reports nothing until done)
        with Bar(n_files + 1, "steps", enabled=not args.quiet) as bar:
            model, trained_on = pr.train_default(args.data, progress=_Steps(bar))
            bar.advance(1)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    save_predictor(model, args.out, trained_on)
    print(
        f"wrote {args.out}: {model.name}, dt_s {model.dt_s}, {trained_on['n_windows']} windows "
        f"from {len(trained_on['files'])} files"
    )
    return 0
