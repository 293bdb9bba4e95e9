"""``asfm predict``: evaluate the human path predictors on real pedestrians, train the default.

asfm predict eval  [--data DIR|FILE] [--json PATH] [--csv PATH] [--plots DIR] [--scenes a,b]
asfm predict train --data DIR --out FILE
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

DEFAULT_DATA = Path("..") / "shared" / "data" / "ethucy"


def register(sub) -> None:
    p = sub.add_parser("predict", help="human path predictor: ETH/UCY evaluation and training")
    s = p.add_subparsers(dest="predict_command", metavar="ACTION", required=True)

    e = s.add_parser(
        "eval",
        help="evaluate constant velocity, the thesis regression and the improved model on ETH/UCY",
        description="Leave-one-scene-out evaluation: fit on each scene's train/, report val/ and test/. "
        "With a single file of 'frame ped_id x y' rows, evaluates the shipped default and "
        "constant velocity on it instead.",
    )
    e.add_argument(
        "--data",
        default=str(DEFAULT_DATA),
        help=f"ETH/UCY-layout folder or one file (default {DEFAULT_DATA}, relative to the working folder)",
    )
    e.add_argument("--json", metavar="PATH", help="write every row of the results as JSON")
    e.add_argument("--csv", metavar="PATH", help="write every row of the results as CSV")
    e.add_argument(
        "--plots", metavar="DIR", help="write the cost-vs-iteration and forecast-vs-truth plots here"
    )
    e.add_argument("--scenes", help="comma-separated subset of scenes (default: all found)")
    e.add_argument(
        "--weights", metavar="FILE", help="predictor file for single-file evaluation (default: shipped)"
    )
    e.set_defaults(func=_eval)

    t = s.add_parser("train", help="train the default predictor on all training splits and save it")
    t.add_argument("--data", required=True, help="ETH/UCY-layout folder")
    t.add_argument("--out", required=True, help="output predictor file (JSON)")
    t.set_defaults(func=_train)


def _progress(msg: str) -> None:
    print(f"  {msg}", file=sys.stderr, flush=True)


def _eval(args) -> int:
    from asfm.cli.main import CliError
    from asfm.sim import prediction as pr

    data = Path(args.data)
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
            scenes = args.scenes.split(",") if args.scenes else None
            ev = pr.evaluate_ethucy(data, scenes=scenes, progress=_progress)
            rows = ev.rows
            print("Standard protocol (8 observed, 12 predicted), test splits, ADE / FDE [m]:")
            print(pr.format_table(ev, "standard", "test"))
            print("\nSame, val splits (selection):")
            print(pr.format_table(ev, "standard", "val"))
            print("\nThesis setting (5 differences observed, 10 predicted), test splits, RMSE [m]:")
            print(pr.format_table(ev, "thesis", "test"))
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
    from asfm.cli.main import CliError
    from asfm.daemon.model.predictor import save_predictor
    from asfm.sim import prediction as pr

    try:
        model, trained_on = pr.train_default(args.data, progress=_progress)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    save_predictor(model, args.out, trained_on)
    print(
        f"wrote {args.out}: {model.name}, dt_s {model.dt_s}, {trained_on['n_windows']} windows "
        f"from {len(trained_on['files'])} files"
    )
    return 0
