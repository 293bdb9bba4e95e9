"""The systemd units: one daemon (asfm.service) or one per drone (asfm@.service, instance = drone).

The template is the single unit with the instance put where a second daemon would collide: its
config, its description and its state folder. Every other directive (the hardening, the
watchdog, the restart policy) is the same, so the two cannot drift apart. Where systemd-analyze
is installed, both verify (the daemon's binary is absent here, and only that is said)."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
PER_INSTANCE = {"Description", "ExecStart", "ReadWritePaths", "StateDirectory"}


def _directives(path: Path) -> list[tuple[str, str]]:
    out = []
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#") and "=" in line:
            k, v = line.split("=", 1)
            out.append((k, v))
    return out


def test_the_template_is_the_single_unit_with_the_drone_where_daemons_would_collide():
    single, template = _directives(DEPLOY / "asfm.service"), _directives(DEPLOY / "asfm@.service")
    assert [k for k, _ in single] == [k for k, _ in template]
    for (k, v1), (_, v2) in zip(single, template, strict=True):
        if k in PER_INSTANCE:
            assert "%i" in v2 and "%i" not in v1, k
        else:
            assert v1 == v2, k
    d = dict(template)
    assert d["ExecStart"] == "/opt/asfm/venv/bin/asfm run --config /etc/asfm/%i.toml"
    assert d["StateDirectory"] == "asfm/%i" and d["ReadWritePaths"] == "/var/lib/asfm/%i"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_both_units_verify(tmp_path):
    for src, name in (("asfm.service", "asfm.service"), ("asfm@.service", "asfm@drone1.service")):
        shutil.copy(DEPLOY / src, tmp_path / src)
        p = subprocess.run(["systemd-analyze", "verify", str(tmp_path / name)], capture_output=True,
                           text=True, timeout=60, cwd=tmp_path)
        said = [x for x in (p.stdout + p.stderr).splitlines() if x.strip()]
        assert all("/opt/asfm/venv/bin/asfm is not executable" in x for x in said), said
