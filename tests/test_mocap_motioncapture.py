"""asfm mocap motioncapture, driven by libmotioncapture's own mock backend."""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

motioncapture = pytest.importorskip("motioncapture")

from asfm.drivers.mocap.bodymap import parse_body_map  # noqa: E402
from asfm.drivers.mocap.motioncapture_bridge import MotionCaptureBridge, MotionCaptureOptions  # noqa: E402

S = math.sqrt(0.5)
# mock syntax: name(x, y, z, qw, qx, qy, qz); Y-up poses, like Motive through libmotioncapture
RIGID_BODIES = f"Helmet(1.0,1.7,-2.0,{S},0,{S},0);Quad(0.5,1.2,0.5,1,0,0,0);Other(0,0,0,1,0,0,0)"
BODY_MAP = """
[bodies.Helmet]
kind = "human"
name = "human"
[bodies.Quad]
kind = "drone"
name = "drone1"
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.integration
def test_mock_backend_end_to_end_over_zenoh(tmp_path):
    import zenoh

    from asfm.drivers.zenoh_io import make_config
    from asfm.schemas import Keys, MocapFrame, decode

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bm = tmp_path / "bodies.toml"
    bm.write_text(BODY_MAP)
    got: list[tuple[float, MocapFrame]] = []
    with zenoh.open(make_config("listen", endpoint=endpoint)) as session:
        sub = session.declare_subscriber(
            Keys().mocap, lambda s: got.append((time.monotonic(), decode(MocapFrame, s.payload.to_bytes()))))
        proc = subprocess.Popen(
            [sys.executable, "-m", "asfm.cli", "mocap", "motioncapture", "--backend", "mock",
             "--option", f"rigid_bodies={RIGID_BODIES}", "--option", "frequency=100", "--frame", "y-up",
             "--body-map", str(bm), "--zenoh-endpoint", endpoint, "--duration", "3", "--report-every", "1"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            out, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
        sub.undeclare()
    assert proc.returncode == 0, err[-3000:]
    assert len(got) >= 50, f"{len(got)} frames\n{err[-2000:]}"
    seqs = [f.seq for _, f in got]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    for t_here, f in got:
        assert f.source == "motioncapture" and f.stamp_s <= t_here
    f = got[-1][1]
    by = {b.name: b for b in f.bodies}
    assert set(by) == {"human", "drone1"}  # "Other" is not in the map
    assert by["human"].kind == "human" and by["human"].valid
    assert by["human"].position == pytest.approx((1.0, 2.0, 1.7), abs=1e-6)  # Y-up → ENU
    assert by["human"].orientation == pytest.approx((0.0, 0.0, S, S), abs=1e-6)
    assert by["drone1"].position == pytest.approx((0.5, -0.5, 1.2), abs=1e-6)
    assert err.count("'Other' is not in the body map") == 1
    assert "Hz" in err


class Flaky:
    """The real mock connection; fails after ``fail_after`` frames, hides ``hide`` after ``hide_after``."""

    def __init__(self, real, fail_after: int, hide: str, hide_after: int) -> None:
        self.real, self.n = real, 0
        self.fail_after, self.hide, self.hide_after = fail_after, hide, hide_after

    def waitForNextFrame(self) -> None:  # noqa: N802 (libmotioncapture's name)
        self.n += 1
        if self.n > self.fail_after:
            raise RuntimeError("connection lost")
        self.real.waitForNextFrame()

    @property
    def rigidBodies(self):  # noqa: N802
        rb = dict(self.real.rigidBodies)
        if self.n > self.hide_after:
            rb.pop(self.hide, None)
        return rb


def flaky_connect(backend, options):
    """Runs in the bridge's backend process: the first connect fails, the others give a Flaky."""
    counter = Path(options.pop("attempts_file"))
    n = int(counter.read_text()) + 1 if counter.exists() else 1
    counter.write_text(str(n))
    if n == 1:
        raise RuntimeError("no server")
    return Flaky(motioncapture.connect(backend, options), fail_after=20, hide="Quad", hide_after=10)


def test_reconnects_and_marks_missing_bodies_untracked(tmp_path):
    attempts = tmp_path / "attempts"
    out = []
    opts = MotionCaptureOptions(backend="mock", frame="y-up", retry_s=0.05, timeout_s=1.0, report_s=0,
                                options={"rigid_bodies": RIGID_BODIES, "frequency": "200",
                                         "attempts_file": str(attempts)})
    br = MotionCaptureBridge(opts, parse_body_map({"bodies": {"Quad": {"kind": "drone"}}}), out.append,
                             connect=flaky_connect)
    stop = threading.Event()
    th = threading.Thread(target=br.run, args=(stop,), daemon=True)
    th.start()
    deadline = time.monotonic() + 30
    while len(out) < 45 and time.monotonic() < deadline:
        time.sleep(0.02)
    stop.set()
    th.join(10)
    assert int(attempts.read_text()) >= 3 and br.stats.reconnects >= 1
    assert [f.seq for f in out] == list(range(1, len(out) + 1))  # the count goes on across reconnects
    valid = [f.bodies[0].valid for f in out[:20]]
    assert valid == [True] * 10 + [False] * 10  # hidden after 10 frames: published untracked
    assert out[15].bodies[0].position == out[5].bodies[0].position  # at its last tracked pose


def test_unknown_backend_stops_with_one_line(tmp_path):
    bm = tmp_path / "bodies.toml"
    bm.write_text(BODY_MAP)
    res = subprocess.run([sys.executable, "-m", "asfm.cli", "mocap", "motioncapture", "--backend", "nokov",
                          "--body-map", str(bm), "--no-zenoh", "--print"], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 2
    line = "asfm: error: motioncapture backend 'nokov': RuntimeError: Unknown motion capture type!"
    assert line in res.stderr


@pytest.mark.integration
def test_blocking_backend_does_not_freeze_the_bridge(tmp_path):
    """vicon with no server: its connect blocks holding the GIL; the bridge still stops on time."""
    bm = tmp_path / "bodies.toml"
    bm.write_text(BODY_MAP)
    t0 = time.monotonic()
    res = subprocess.run([sys.executable, "-m", "asfm.cli", "mocap", "motioncapture", "--backend", "vicon",
                          "--option", "hostname=127.0.0.1:1", "--body-map", str(bm), "--no-zenoh", "--print",
                          "--duration", "3"], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr[-2000:]
    assert time.monotonic() - t0 < 30
