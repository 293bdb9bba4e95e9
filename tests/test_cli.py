"""The ``asfm`` command as a user meets it: --help shows defaults, choices and examples;
errors are one line in the user's words (the library's own words with --debug); --version;
doctor; the long jobs' progress and quick paths."""

import argparse
import io
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from asfm.cli.main import build_parser, version
from asfm.cli.progress import Bar

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "ethucy"

# Commands whose help this test holds to an example (every command of the README's first screen
# and commands table that lives in the cli modules checked here).


def asfm(*argv, timeout=120, cwd=None, env=None):
    return subprocess.run([sys.executable, "-m", "asfm.cli", *argv], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd, env=env)


def leaves(parser=None, path=()):
    parser = parser or build_parser()
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield " ".join(path), parser
        return
    for a in subs:
        for name, sp in a.choices.items():
            yield from leaves(sp, (*path, name))


# Every command and sub-command holds to an example in its help.
WITH_EXAMPLES = sorted(name for name, _ in leaves())  # every command, every sub-command


def flat(text: str) -> str:
    return re.sub(r"\s+", " ", text)


def option_help(parser, action) -> str:
    """One option's entry exactly as ``--help`` renders it (the parser's own formatter)."""
    fmt = parser._get_formatter()
    fmt.add_argument(action)
    return flat(fmt.format_help())


def test_every_option_with_a_default_says_it():
    for name, parser in leaves():
        for a in parser._actions:
            if not a.option_strings or a.help in (None, argparse.SUPPRESS) or a.default in (None, False):
                continue
            if a.default is argparse.SUPPRESS:
                continue
            para = option_help(parser, a)
            assert "default" in para.lower(), f"asfm {name} {a.option_strings[-1]}: no default in {para!r}"


@pytest.mark.parametrize("command", WITH_EXAMPLES)
def test_help_has_examples_that_start_with_asfm(command):
    parser = dict(leaves())[command]
    text = parser.format_help()
    assert "examples:" in text
    examples = text.split("examples:", 1)[1].strip().splitlines()
    assert examples and examples[0].strip().startswith("asfm "), examples  # the first one runs as written


def test_help_snapshots_of_the_defaults_a_user_asks_about():
    """The figures a new user looks for, as printed by --help (not as stored in the parser)."""
    h = dict(leaves())
    demo = flat(h["demo"].format_help())
    assert "--duration S seconds from the take-off request" in demo and "(default: 60.0)" in demo
    assert "{px4,ardupilot}" in demo and "(default: px4)" in demo
    assert "(crowd|empty|plaza|promenade)" in demo and "(default: promenade)" in demo
    assert "(default: a free port)" in demo and "(default: 0 = a free port)" in demo
    sweep = flat(h["sweep"].format_help())
    assert "(default: 10000, or 504 with --quick)" in sweep and "(default: sweep-results)" in sweep
    assert "60 becomes 72" in sweep
    ctl = flat(h["ctl"].format_help())
    for verb in ("status", "takeoff", "follow", "hold", "land", "resume"):
        assert re.search(rf"\b{verb} [a-z]", ctl.split("verbs:", 1)[1]), f"ctl {verb} is not explained"
    assert "(default: 2.0)" in ctl
    forces = flat(h["forces"].format_help())
    assert "(default: 0.5 1.0 1.5)" in forces
    ev = flat(h["predict eval"].format_help())
    assert "(default: ../shared/data/ethucy)" in ev and "--quick" in ev
    run = flat(h["run"].format_help())
    assert "{DEBUG,INFO,WARNING,ERROR}" in run and "(default: INFO)" in run


def test_version_and_top_level_help():
    p = asfm("--version")
    assert p.returncode == 0 and p.stdout.strip() == f"asfm {version()}"
    assert re.fullmatch(r"asfm \d+\.\d+\.\d+\S*", p.stdout.strip())
    p = asfm("--help")
    assert p.returncode == 0 and "--debug" in p.stdout and "examples:" in p.stdout and "doctor" in p.stdout


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("argv", [["ctl", "status"], ["ctl", "land"], ["watch", "--duration", "1"]])
@pytest.mark.slow
def test_no_daemon_is_one_line_in_the_users_words(argv):
    ep = f"tcp/127.0.0.1:{free_port()}"  # nobody listens there
    p = asfm(*argv, "--zenoh-endpoint", ep)
    assert p.returncode == 2, p.stdout + p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    assert lines[0].startswith(f"asfm: error: no asfm daemon answers at {ep}")
    assert ".rs" not in p.stderr and "Timeout!" not in p.stderr and "Traceback" not in p.stderr
    d = asfm(*argv, "--zenoh-endpoint", ep, "--debug")
    assert d.returncode == 2
    assert "asfm: detail: cannot open zenoh session" in d.stderr and "Traceback" in d.stderr


def test_bad_arguments_are_one_line_before_any_work(tmp_path):
    for argv, words in [
        (["sweep", "--experiments", "0", "--out", str(tmp_path / "s")], "--experiments must be >= 1"),
        (["sweep", "--duration", "-1", "--out", str(tmp_path / "s")], "--duration must be > 0"),
        (["sweep", "--methods", "asfm,zz", "--out", str(tmp_path / "s")], "--methods: unknown zz"),
        (["demo", "--scenario", "nowhere"], "scenario 'nowhere'"),
        (["predict", "eval", "--data", str(tmp_path / "none")], "no such file or folder"),
    ]:
        p = asfm(*argv)
        assert p.returncode == 2, (argv, p.stdout, p.stderr)
        err = p.stderr.strip().splitlines()
        assert len(err) == 1 and words in err[0] and "Traceback" not in p.stderr, (argv, p.stderr)
    assert not (tmp_path / "s").exists()


def test_doctor_checks_the_installation():
    p = asfm("doctor", timeout=120)
    assert p.returncode == 0, p.stdout + p.stderr
    for what in ("imports", "command groups", "shipped predictor weights", "loopback Zenoh session",
                 "free loopback port", "MAVLink serial links", "PM QoS"):
        line = next((ln for ln in p.stdout.splitlines() if what in ln), None)
        assert line is not None, f"doctor says nothing about {what}:\n{p.stdout}"
        assert line.split()[0] in ("ok", "warn"), line
    assert p.stdout.strip().splitlines()[-1].startswith("installation ok")


@pytest.mark.slow
def test_sweep_default_out_rounding_and_progress(tmp_path):
    """No --out: writes ./sweep-results; 20 experiments are 36 (2 seeds in each of 18 cells),
    and it says so before starting; progress with an ETA on stderr."""
    p = asfm("sweep", "--experiments", "20", "--duration", "2", "--workers", "1", cwd=tmp_path, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "36 experiments = 3 methods x 6 densities x 2 seeds (20 rounded up" in p.stderr
    assert re.search(r"\d+/36 experiments, .* elapsed, (eta|done)", p.stderr), p.stderr
    out = tmp_path / "sweep-results"
    assert (out / "results.csv").exists() and (out / "performance_vs_density.png").exists()
    assert len((out / "results.csv").read_text().splitlines()) == 36 + 1


@pytest.mark.data
@pytest.mark.skipif(not DATA.is_dir(), reason="needs ../shared/data/ethucy")
def test_predict_eval_quick_shows_progress_and_the_full_command(tmp_path):
    p = asfm("predict", "eval", "--quick", "--data", str(DATA), "--scenes", "hotel", timeout=300)
    assert p.returncode == 0, p.stderr
    assert re.search(r"\d/2 fits, .* elapsed", p.stderr), p.stderr
    assert "(quick:" in p.stdout and "`asfm predict eval`" in p.stdout
    assert "| heading regression + residual MLP |" in p.stdout


def test_every_command_group_loads_in_this_installation():
    """The dev install has every package: a placeholder here is a bug in our own imports."""
    assert build_parser().unavailable == {}


def without(tmp_path, module: str) -> dict:
    """An environment in which ``import module`` fails as it does when the package is missing."""
    (tmp_path / f"{module}.py").write_text(
        f"raise ModuleNotFoundError(\"No module named '{module}'\", name={module!r})\n")
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")])}


@pytest.mark.slow
def test_a_missing_optional_package_breaks_only_its_commands(tmp_path):
    """mcap missing: the MCAP commands are listed as unavailable and say so in one line (with any
    arguments); every other command still parses and runs."""
    env = without(tmp_path, "mcap")

    def run(*argv):
        return asfm(*argv, env=env, cwd=tmp_path)

    h = run("--help")
    assert h.returncode == 0, h.stderr
    listing = flat(h.stdout)
    assert re.search(r"record unavailable: No module named 'mcap'", listing), h.stdout
    assert "forces print the ASFM force components" in listing and "demo closed-loop" in listing
    for argv in (["record", "out.mcap", "--duration", "1"], ["export", "in.mcap", "--csv", "d"], ["plot"]):
        p = run(*argv)
        assert p.returncode == 2, (argv, p.stdout, p.stderr)
        err = p.stderr.strip().splitlines()
        assert len(err) == 1 and "Traceback" not in p.stderr, p.stderr
        assert err[0].startswith(f"asfm: error: asfm {argv[0]} is unavailable: module 'mcap' does not import")
    assert not (tmp_path / "out.mcap").exists() and not (tmp_path / "d").exists()
    assert run("record", "--help").returncode == 0
    doc = run("doctor")
    assert doc.returncode == 1, doc.stdout
    assert re.search(r"FAIL +asfm record: No module named 'mcap'", doc.stdout), doc.stdout
    f = run("forces")
    assert f.returncode == 0 and f.stdout.strip(), f.stderr
    bad = run("forces", "--no-such-option")  # a working command still refuses what it does not know
    assert bad.returncode == 2 and "unrecognized arguments: --no-such-option" in bad.stderr


def test_a_package_imported_when_the_command_runs_is_one_line_too(tmp_path):
    """foxglove-sdk is imported only by ``asfm foxglove`` itself: missing, that is one line."""
    env = without(tmp_path, "foxglove")
    p = asfm("foxglove", "--write-layout", str(tmp_path / "l.json"), env=env)
    assert p.returncode == 2, p.stdout + p.stderr
    err = p.stderr.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in p.stderr, p.stderr
    assert err[0].startswith("asfm: error: asfm foxglove is unavailable: module 'foxglove' does not import")
    assert not (tmp_path / "l.json").exists()


def test_progress_bar_plain_lines_with_eta():
    buf = io.StringIO()
    with Bar(4, "things", stream=buf, every_s=0.0, label="work") as bar:
        assert bar.eta_s() is None
        bar.advance(1)
        assert bar.eta_s() is not None and bar.eta_s() >= 0
        bar.advance(3)
    lines = buf.getvalue().splitlines()
    assert lines[0].startswith("  work: 1/4 things, ") and "eta" in lines[0]
    assert lines[-1].endswith("done") and "4/4 things" in lines[-1]
    quiet = io.StringIO()
    with Bar(4, "things", stream=quiet, enabled=False) as bar:
        bar.advance(4)
    assert quiet.getvalue() == ""
