"""bench/bench_mocap.py still runs and matches what it sends to what the subscriber got."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"


@pytest.mark.integration
@pytest.mark.slow
def test_mocap_bench_short_run(tmp_path):
    out = tmp_path / "r.json"
    cmd = [sys.executable, str(BENCH / "bench_mocap.py"), "--seconds", "2.5", "--json", str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-3000:]
    r = json.loads(out.read_text())
    assert r["rigid_bodies"] == 40 and r["rate_hz"] == 240
    for key in ("bare_hop", "natnet_bridge"):
        assert r[key]["n"] > 100 and 0 < r[key]["p50_ms"] <= r[key]["p99_ms"] <= r[key]["max_ms"]
    assert r["natnet_bridge"]["frames_delivered"] >= 0.9 * r["natnet_bridge"]["frames_sent"] - 240
