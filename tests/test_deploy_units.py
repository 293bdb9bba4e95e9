"""The systemd units: one daemon (asfm.service) or one per drone (asfm@.service, instance = drone),
and the router of a several-drone site (asfm-router.service).

The template is the single unit with the instance put where a second daemon would collide: its
config, its description and its state folder, plus its ordering after the site router. Every
other directive (the hardening, the watchdog, the restart policy) is the same, so the two cannot
drift apart. The router unit has the daemons' hardening without their devices and state folder.
Where systemd-analyze is installed, all verify (the daemon's binary is absent here, and only that
is said), the template also without the router unit installed (a single-drone ground station)."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
PER_INSTANCE = {"Description", "ExecStart", "ReadWritePaths", "StateDirectory"}
# the template's own lines: after the site router, wanting it without requiring it
TEMPLATE_ONLY = [("Wants", "asfm-router.service"), ("After", "asfm-router.service")]
# what the daemons have and the router has not: the serial links, the state folder, the watchdog
NOT_ROUTER = {"Group", "ReadWritePaths", "StateDirectory", "StateDirectoryMode", "DeviceAllow", "WatchdogSec"}


def _directives(path: Path, section: str | None = None) -> list[tuple[str, str]]:
    out, current = [], None
    for line in path.read_text().splitlines():
        line = line.strip()
        if line.startswith("["):
            current = line.strip("[]")
        elif line and not line.startswith("#") and "=" in line and section in (None, current):
            k, v = line.split("=", 1)
            out.append((k, v))
    return out


def test_the_template_is_the_single_unit_with_the_drone_where_daemons_would_collide():
    single, template = _directives(DEPLOY / "asfm.service"), _directives(DEPLOY / "asfm@.service")
    unit = _directives(DEPLOY / "asfm@.service", "Unit")
    for d in TEMPLATE_ONLY:
        assert template.count(d) == 1 and d in unit, d
    template = [d for d in template if d not in TEMPLATE_ONLY]
    assert [k for k, _ in single] == [k for k, _ in template]
    for (k, v1), (_, v2) in zip(single, template, strict=True):
        if k in PER_INSTANCE:
            assert "%i" in v2 and "%i" not in v1, k
        else:
            assert v1 == v2, k
    d = dict(template)
    assert d["ExecStart"] == "/opt/asfm/venv/bin/asfm run --config /etc/asfm/%i.toml"
    assert d["StateDirectory"] == "asfm/%i" and d["ReadWritePaths"] == "/var/lib/asfm/%i"


def test_the_router_unit_runs_the_site_router_with_the_daemons_hardening():
    router = dict(_directives(DEPLOY / "asfm-router.service"))
    assert router["ExecStart"] == ("/opt/asfm/venv/bin/asfm site router "
                                   "--zenoh-config /etc/asfm/site/router.json5")
    # ready once it listens (asfm site router sends READY=1), so After= in the template means "listening"
    assert (router["Type"], router["NotifyAccess"]) == ("notify", "main")
    assert router["User"] == "asfm" and router["ConditionPathExists"] == "/etc/asfm/site/router.json5"
    assert (router["PrivateDevices"], router["DevicePolicy"]) == ("yes", "closed")
    assert "ReadWritePaths" not in router and "DeviceAllow" not in router
    daemon = _directives(DEPLOY / "asfm.service", "Service")
    mine = _directives(DEPLOY / "asfm-router.service", "Service")
    hardening = [d for d in daemon if d[0] not in NOT_ROUTER | {"ExecStart"}]
    assert [d for d in mine if d[0] not in {"ExecStart", "PrivateDevices"}] == hardening
    assert _directives(DEPLOY / "asfm-router.service", "Install") == [("WantedBy", "multi-user.target")]


def test_site_router_reports_ready_to_systemd(tmp_path):
    """``asfm site router`` under a notify socket: READY=1 once its session is open, STOPPING=1 at the end."""
    import json
    import os
    import socket
    import sys

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    conf = tmp_path / "router.json5"
    conf.write_text(json.dumps({"mode": "router", "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                                "scouting": {"multicast": {"enabled": False}}}))
    addr = str(tmp_path / "notify.sock")
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(addr)
        sock.settimeout(30)
        p = subprocess.run([sys.executable, "-m", "asfm.cli", "site", "router", "--zenoh-config", str(conf),
                            "--duration", "0.5"], env={**os.environ, "NOTIFY_SOCKET": addr},
                           capture_output=True, text=True, timeout=60)
        said = [sock.recv(4096).decode(), sock.recv(4096).decode()]
    assert p.returncode == 0, p.stderr
    assert said[0].startswith("READY=1\nSTATUS=") and said[1] == "STOPPING=1"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_every_unit_verifies(tmp_path):
    def verify(folder: Path, name: str) -> None:
        p = subprocess.run(["systemd-analyze", "verify", str(folder / name)], capture_output=True,
                           text=True, timeout=60, cwd=folder)
        said = [x for x in (p.stdout + p.stderr).splitlines() if x.strip()]
        assert all("/opt/asfm/venv/bin/asfm is not executable" in x for x in said), (name, said)

    alone = tmp_path / "single"  # the template without the router unit: nothing said of the Wants=
    alone.mkdir()
    shutil.copy(DEPLOY / "asfm@.service", alone / "asfm@.service")
    verify(alone, "asfm@drone1.service")
    for src in ("asfm.service", "asfm@.service", "asfm-router.service"):
        shutil.copy(DEPLOY / src, tmp_path / src)
    for name in ("asfm.service", "asfm@drone1.service", "asfm-router.service"):
        verify(tmp_path, name)
