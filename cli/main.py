"""The one ``asfm`` command. Each command group lives in its own module with a
``register(subparsers)`` function; modules are imported only when listed here so that
``asfm --help`` stays fast and a broken optional group cannot break the others."""

from __future__ import annotations

import argparse
import importlib
import sys

# (module under asfm.cli, what it registers)
GROUPS = [
    "schemas_cmd",  # asfm schemas export DIR
    "forces_cmd",  # asfm forces (print the forces of an example scene)
    "predict",  # asfm predict eval|train (human path predictor on ETH/UCY)
    "run_cmd",  # asfm run --config FILE (the daemon)
    "demo_cmd",  # asfm demo (closed-loop simulated demo)
    "sim_cmd",  # asfm sim world|vehicle (the simulated world on its own)
    "ctl_cmd",  # asfm ctl status|takeoff|follow|hold|land|resume
    "watch_cmd",  # asfm watch (live telemetry)
    "sweep",  # asfm sweep (10,000-experiment evaluation, tuning)
]


class CliError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="asfm",
        description="Drone companion with the 3D Aerial Social Force Model: daemon, simulator and tools.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in GROUPS:
        importlib.import_module(f"asfm.cli.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        rc = args.func(args)
    except CliError as exc:
        print(f"asfm: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
