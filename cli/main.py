"""The one ``asfm`` command. Each command group lives in its own module with a
``register(subparsers)`` function; modules are imported only when listed here so that
``asfm --help`` stays fast and a broken optional group cannot break the others."""

from __future__ import annotations

import argparse
import importlib
import sys
import traceback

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
    "mocap_cmd",  # asfm mocap natnet|motioncapture (motion capture in)
    "foxglove_cmd",  # asfm foxglove (live 3D view of the forces for Foxglove)
    "record_cmd",  # asfm record OUT.mcap
    "replay_cmd",  # asfm replay IN.mcap
    "export_cmd",  # asfm export IN.mcap --csv DIR
    "plot_cmd",  # asfm plot IN.mcap --out DIR
    "sweep",  # asfm sweep (10,000-experiment evaluation, tuning)
    "fit_cmd",  # asfm fit --recordings FILE... | --metric (learn the force parameters, Table 6.1)
    "doctor_cmd",  # asfm doctor (check the installation)
    "site_cmd",  # asfm site init DIR | router (hardened sites: certificates, access control)
]


class CliError(Exception):
    """A user-facing error: printed as one line, exit status 2. ``detail`` (the library's own
    words) is shown only with ``--debug``."""

    def __init__(self, message: str, detail: str | None = None) -> None:
        super().__init__(message)
        self.detail = detail


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every option's help ends with its default (unless it has none, is a flag, or says it
    already); a description or epilog with line breaks (the examples) is kept as written,
    one without is wrapped."""

    def _fill_text(self, text, width, indent):
        if "\n" in text:
            return "".join(indent + line for line in text.splitlines(keepends=True))
        return super()._fill_text(text, width, indent)

    def _get_help_string(self, action):
        h = action.help or ""
        d = action.default
        if (
            "%(default)" in h
            or "default" in h.lower()
            or d is None
            or d is False
            or d is argparse.SUPPRESS
            or (not action.option_strings and action.nargs not in (argparse.OPTIONAL, argparse.ZERO_OR_MORE))
        ):
            return h
        if isinstance(d, list | tuple):
            return h + " (default: " + " ".join(str(x) for x in d) + ")"
        return h + " (default: %(default)s)"


class Parser(argparse.ArgumentParser):
    """ArgumentParser whose help shows defaults and examples; sub-parsers inherit it."""

    def __init__(self, *args, **kw) -> None:
        kw.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kw)


def version() -> str:
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as _v

    try:
        return _v("asfm")
    except PackageNotFoundError:  # running from a source tree that was never installed
        return "unknown (not installed)"


EXAMPLES = """examples:
  asfm demo                      closed-loop simulated demo (about 90 s)
  asfm doctor                    check this installation
  asfm ctl status                ask the running daemon (asfm run / the service) for its state
  asfm COMMAND --help            options, defaults and an example of one command
"""


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="asfm",
        description="Drone companion with the 3D Aerial Social Force Model: daemon, simulator and tools.",
        epilog=EXAMPLES,
    )
    parser.add_argument("--version", action="version", version=f"asfm {version()}")
    parser.add_argument("--debug", action="store_true",
                        help="on an error, show the library's message and the traceback too")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in GROUPS:
        importlib.import_module(f"asfm.cli.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # --debug is accepted anywhere before a "--" (people add it at the end of the line they ran)
    cut = argv.index("--") if "--" in argv else len(argv)
    debug = "--debug" in argv[:cut]
    if debug:
        argv = [a for a in argv[:cut] if a != "--debug"] + argv[cut:]
    parser = build_parser()
    args = parser.parse_args(argv)
    args.debug = debug
    try:
        rc = args.func(args)
    except CliError as exc:
        print(f"asfm: error: {exc}", file=sys.stderr)
        if debug and exc.detail:
            print(f"asfm: detail: {exc.detail}", file=sys.stderr)
        if debug and (exc.__cause__ or exc.__context__):
            traceback.print_exception(exc, file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # a bug or an unforeseen failure: one line, the traceback on request
        if debug:
            traceback.print_exc()
        print(f"asfm: error: unexpected {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
              + ("" if debug else " (run again with --debug for the traceback)"), file=sys.stderr)
        return 1
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
