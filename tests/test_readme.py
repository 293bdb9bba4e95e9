"""The README's first screen, run as a new user would.

The command lines are read from README.md (the fenced bash blocks under "Run the ... demo" and
"Run the tests"), never copied here, so the test follows the README when it changes. The demo
line runs as written in a fresh virtual environment, installed from a copy of this tree (what a
fresh clone holds), while another asfm daemon holds the default Zenoh endpoint and MAVLink port.
pip uses its ordinary cache and the machine's configured indexes, as it would for the user.
"""

import os
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from asfm.cli.demo_cmd import VERDICT_RE

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def first_screen_commands() -> dict[str, str]:
    """{"demo": line, "tests": line}: the one-line bash block after each bold "Run the ..." lead."""
    text = README.read_text()
    out = {}
    for m in re.finditer(r"\*\*Run the ([^*]+)\*\*.*?```bash\n(.+?)\n```", text, re.S):
        lead, body = m.group(1), m.group(2).strip()
        assert "\n" not in body, f"the first-screen block under {lead!r} must be one line"
        out["demo" if "demo" in lead else "tests" if "test" in lead else lead] = body
    assert set(out) >= {"demo", "tests"}, f"first-screen blocks found: {out}"
    return out


def readme_asfm_commands() -> list[list[str]]:
    """Every ``asfm ...`` of the README's commands table, as argv prefixes (``a|b`` expanded)."""
    text = README.read_text()
    table = text.split("## Commands", 1)[1].split("\n## ", 1)[0]
    cmds = []
    for cell in re.findall(r"^\| `(asfm [^`]+)`", table, re.M):
        words = cell.replace("\\|", "|").split()[1:]
        # sub-commands: not options, not [optional] parts, not PLACEHOLDERS; "a|b" is either
        verbs = [[a for a in w.split("|") if a.upper() != a] for w in words if not w.startswith(("-", "["))]
        verbs = [v for v in verbs if v][:2]
        if len(verbs) == 1:
            cmds += [[a] for a in verbs[0]]
        else:
            cmds += [[a, b] for a in verbs[0] for b in verbs[1]]
    assert len(cmds) >= 8, cmds
    return cmds


def test_ci_runs_exactly_the_readme_test_line():
    line = first_screen_commands()["tests"]
    ci = (ROOT / ".ci" / "run").read_text()
    assert line in ci.splitlines(), f"{line!r} is not a line of .ci/run"


@pytest.mark.slow
def test_every_command_the_readme_shows_exists_and_explains_itself():
    for argv in readme_asfm_commands():
        p = subprocess.run([sys.executable, "-m", "asfm.cli", *argv, "--help"], capture_output=True,
                           text=True, timeout=60)
        assert p.returncode == 0, f"asfm {' '.join(argv)} --help: {p.stderr}"
        assert "usage: asfm" in p.stdout


def free(port: int, kind=socket.SOCK_STREAM) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def fresh_env() -> dict:
    """The environment of a new user's shell: no active venv, no asfm overrides."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("VIRTUAL_ENV", "PYTHONPATH", "PYTHONHOME") and not k.startswith("ASFM_")}
    venv = os.environ.get("VIRTUAL_ENV") or sys.prefix
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep)
                                  if not p.startswith(str(Path(venv))))
    return env


@pytest.mark.slow
@pytest.mark.integration
def test_readme_demo_line_in_a_fresh_venv_beside_another_daemon(tmp_path):
    from test_demo import Listener, check_flight

    line = first_screen_commands()["demo"]
    clone = tmp_path / "asfm"
    junk = (".venv", ".git", "build", "*.egg-info", "__pycache__", ".pytest_cache", ".ruff_cache")
    shutil.copytree(ROOT, clone, ignore=shutil.ignore_patterns(*junk))
    # Another asfm daemon on the defaults (tcp/127.0.0.1:7450, MAVLink 14540), unless one already is.
    foreign = None
    flog = tmp_path / "foreign-daemon.log"
    if free(7450):
        with open(flog, "w") as f:
            foreign = subprocess.Popen([sys.executable, "-m", "asfm.cli", "run"], stdout=f,
                                       stderr=subprocess.STDOUT, env=fresh_env(), cwd=tmp_path)
        deadline = time.monotonic() + 60
        while "daemon up" not in flog.read_text():
            assert foreign.poll() is None and time.monotonic() < deadline, flog.read_text()
            time.sleep(0.2)
    assert not free(7450), "nothing holds the default endpoint"

    out_lines: list[str] = []
    listener: list[Listener] = []

    def read(stream) -> None:
        for ln in stream:
            out_lines.append(ln.rstrip("\n"))
            m = re.search(r"asfm watch --zenoh-endpoint (\S+)", ln)
            if m and not listener:
                listener.append(Listener(m.group(1)))
                listener[0].thread.start()

    proc = subprocess.Popen(["bash", "-c", line], cwd=clone, env=fresh_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    reader = threading.Thread(target=read, args=(proc.stdout,), daemon=True)
    reader.start()
    try:
        err = proc.stderr.read()
        proc.wait(timeout=1200)
    finally:
        if proc.poll() is None:
            proc.kill()
        reader.join(10)
        for li in listener:
            li.stop.set()
            li.thread.join(5)
        if foreign is not None:
            foreign.terminate()
            foreign.wait(20)
    out = "\n".join(out_lines)
    demo_out = out[out.find("asfm demo:"):] if "asfm demo:" in out else ""
    assert proc.returncode == 0, f"README demo line failed\nstdout:{out[-4000:]}\nstderr:{err[-4000:]}"

    # It says what it is doing, in order, then a verdict read at a glance; no JSON.
    phases = ["logs in ", "starting the daemon", "daemon up", "starting the world",
              "waiting for the vehicle's heartbeat", "vehicle heartbeat received", "take-off requested",
              "taking off", "following the human", "land requested", "landing", "landed ("]
    pos = [demo_out.find(p) for p in phases]
    assert all(p >= 0 for p in pos), dict(zip(phases, pos, strict=True))
    assert pos == sorted(pos), dict(zip(phases, pos, strict=True))
    m = VERDICT_RE.match(out_lines[-1])
    assert m and m["verdict"] == "PASS", out_lines[-1]
    assert int(m["followed_s"]) >= 30
    assert "{" not in demo_out
    log_dir = re.search(r"logs in (\S+)", demo_out).group(1)
    assert (Path(log_dir) / "daemon.log").exists() and (Path(log_dir) / "world.log").exists()

    assert listener, "the demo never printed its endpoint"
    check_flight(listener[0].rows)

    # The daemon on the defaults was never touched.
    if foreign is not None:
        text = flog.read_text()
        assert "operator" not in text and "vehicle" not in text.split("daemon up", 1)[1].lower(), text
