"""MCAP recording, replay, export and plots of a real (short) demo flight.

One module-scoped demo (``asfm demo --duration 15 --record``) runs with an independent Zenoh
client here that collects every message it sees; the tests compare the file with that.
"""

from __future__ import annotations

import csv
import os
import signal
import socket
import statistics
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from asfm.drivers.mcap_io import (
    McapReadError,
    McapRecorder,
    ReadResult,
    json_schema,
    message_type_for_key,
    read_messages,
)
from asfm.drivers.zenoh_io import make_config
from asfm.schemas import Forces, MocapFrame, Telemetry, Transition, VehicleState, decode, encode

pytestmark = pytest.mark.integration


def free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_cli(*argv, timeout=120) -> subprocess.CompletedProcess:
    p = subprocess.run([sys.executable, "-m", "asfm.cli", *argv], capture_output=True, text=True,
                       timeout=timeout)
    assert p.returncode == 0, f"asfm {' '.join(argv)} failed ({p.returncode})\nstdout:{p.stdout[-2000:]}\n" \
                              f"stderr:{p.stderr[-3000:]}"
    return p


class Collector:
    """A Zenoh session here (client of a peer, or the listening peer itself) keeping every sample."""

    def __init__(self, endpoint: str, role: str, expr: str = "asfm/lab/**") -> None:
        self.endpoint, self.role, self.expr = endpoint, role, expr
        self.rows: list[tuple[float, str, bytes]] = []
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.ready = threading.Event()
        self.session = None
        self.thread = threading.Thread(target=self.run, daemon=True)

    def on(self, s) -> None:
        with self.lock:
            self.rows.append((time.monotonic(), str(s.key_expr), s.payload.to_bytes()))

    def run(self) -> None:
        session = None
        while session is None and not self.stop.is_set():
            try:
                session = zenoh.open(make_config(self.role, endpoint=self.endpoint, connect_timeout_ms=500))
            except Exception:
                time.sleep(0.2)
        if session is None:
            return
        with session:
            self.session = session
            sub = session.declare_subscriber(self.expr, self.on)
            self.ready.set()
            self.stop.wait()
            sub.undeclare()

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(10)


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    d = tmp_path_factory.mktemp("flight")
    path = d / "flight.mcap"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "asfm.cli", "demo", "--duration", "15", "--record", str(path),
           "--zenoh-endpoint", endpoint, "--quiet", "--log-dir", str(d / "logs")]
    with Collector(endpoint, "client") as col:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            out, err = proc.communicate(timeout=150)
        finally:
            if proc.poll() is None:
                proc.kill()
    logs = "".join(p.read_text()[-2000:] for p in (d / "logs").glob("*.log"))
    assert proc.returncode == 0, f"demo failed\nstdout:{out[-2000:]}\nstderr:{err[-3000:]}\nlogs:{logs}"
    return path, list(col.rows)


def _by_key(rows):
    out: dict[str, list] = {}
    for _, key, data in rows:
        out.setdefault(key, []).append(decode(message_type_for_key(key), data))
    return out


@pytest.mark.slow
def test_recording_holds_every_published_message(flight):
    import jsonschema

    path, seen_rows = flight
    res = ReadResult()
    recorded = list(read_messages(path, result=res))
    assert not res.truncated
    keys = {"asfm/lab/mocap/sim/frame": MocapFrame, "asfm/lab/drone1/telemetry": Telemetry,
            "asfm/lab/drone1/vehicle": VehicleState, "asfm/lab/drone1/events": Transition}
    assert {t: f"asfm.{c.__name__}" for t, c in keys.items()}.items() <= res.channels.items()
    by_key: dict[str, dict[int, object]] = {}
    for r in recorded:
        msg = r.typed()
        assert isinstance(msg, keys[r.topic])
        by_key.setdefault(r.topic, {})[msg.seq] = msg
    # The daemon and the world number their messages 0, 1, 2, ...: none is missing in the file.
    for key in ("asfm/lab/drone1/telemetry", "asfm/lab/mocap/sim/frame"):
        seqs = sorted(by_key[key])
        assert seqs == list(range(seqs[0], seqs[-1] + 1)), f"gaps in {key}"
        assert len(seqs) > 300
    states = [m.to_state for m in by_key["asfm/lab/drone1/events"].values()]
    assert states[:2] == ["TAKEOFF", "FOLLOW"] and states[-1] == "LANDED"
    # Everything the independent subscriber saw while the recorder ran is in the file, equal.
    seen = _by_key(seen_rows)
    compared = 0
    for key, msgs in seen.items():
        rec = by_key.get(key, {})
        lo, hi = min(rec), max(rec)
        for m in msgs:
            if lo <= m.seq <= hi and not (key.endswith("vehicle") and m.seq == 0):
                assert rec.get(m.seq) == m, f"{key} seq {m.seq} differs or is missing"
                compared += 1
    assert compared > 1000
    # Each channel's JSON Schema (map-style, self-contained) validates its messages.
    for r in recorded[::50]:
        jsonschema.validate(r.data, res.schemas[r.schema_name])
        schema = res.schemas[r.schema_name]
        assert "$ref" not in str(schema) and schema["type"] == "object"


@pytest.mark.slow
def test_export_rows_and_columns(flight, tmp_path):
    path, _ = flight
    out = tmp_path / "csv"
    run_cli("export", str(path), "--csv", str(out))
    counts: dict[str, list] = {}
    for r in read_messages(path):
        counts.setdefault(r.topic, []).append(r)
    files = {p.name: p for p in out.glob("*.csv")}
    assert set(files) == {t.replace("/", "__") + ".csv" for t in counts}
    for topic, msgs in counts.items():
        with open(files[topic.replace("/", "__") + ".csv"], newline="") as fh:
            rows = list(csv.DictReader(fh))
        assert len(rows) == len(msgs), topic
        assert list(rows[0])[:2] == ["log_time_s", "t_s"]
        if topic.endswith("telemetry"):
            for col in ("state", "seq", "distance_companion_m", "nearest_person_m", "drone_position_x",
                        "drone_position_z", "setpoint_velocity_y", "forces_goal_x", "forces_people_z",
                        "forces_filtered_y", "latency_ms", "counters_overruns"):
                assert col in rows[0], col
            for row, r in list(zip(rows, msgs, strict=True))[::37]:
                t = r.typed()
                assert int(row["seq"]) == t.seq and row["state"] == t.state
                if t.drone_position is not None:
                    assert float(row["drone_position_y"]) == t.drone_position[1]
                if t.forces is not None:
                    assert float(row["forces_people_x"]) == t.forces.people[0]
                else:
                    assert row["forces_goal_x"] == ""
        if "/mocap/" in topic:
            assert "bodies_human_position_x" in rows[0] and "bodies_drone1_position_z" in rows[0]
            t = msgs[-1].typed()
            human = next(b for b in t.bodies if b.name == "human")
            assert float(rows[-1]["bodies_human_position_x"]) == human.position[0]


@pytest.mark.slow
def test_replay_keeps_order_and_timing(flight):
    path, _ = flight
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    speed = 2.0
    expr = "asfm/lab/drone1/**"
    recorded = [r for r in read_messages(path) if r.topic.startswith("asfm/lab/drone1/")]
    with Collector(endpoint, "listen", expr=expr) as col:
        assert col.ready.wait(10)
        run_cli("replay", str(path), "--speed", str(speed), "--keys", expr, "--zenoh-endpoint", endpoint,
                "--keep-stamps", timeout=90)
        time.sleep(0.3)
    got = col.rows
    assert len(got) == len(recorded)
    for (_, key, data), r in zip(got, recorded, strict=True):
        assert key == r.topic
        assert decode(message_type_for_key(key), data) == r.typed()
    t_got = [t - got[0][0] for t, _, _ in got]
    t_rec = [(r.log_time_ns - recorded[0].log_time_ns) * 1e-9 / speed for r in recorded]
    errs = [abs(a - b) for a, b in zip(t_got, t_rec, strict=True)]
    assert statistics.median(errs) < 0.05, f"median timing error {statistics.median(errs):.3f} s"
    assert 0.9 < t_got[-1] / t_rec[-1] < 1.2


@pytest.mark.slow
def test_sigkill_recording_opens_with_its_flushed_messages(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    path = tmp_path / "killed.mcap"
    key = "asfm/lab/drone1/telemetry"
    sent: list[Telemetry] = []
    with zenoh.open(make_config("listen", endpoint=endpoint)) as session:
        pub = session.declare_publisher(key)
        rec = subprocess.Popen([sys.executable, "-m", "asfm.cli", "record", str(path), "--flush-s", "0.2",
                                "--zenoh-endpoint", endpoint], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)
        try:
            deadline = time.monotonic() + 20
            while not (path.exists() and path.stat().st_size > 0) and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(1.0)  # subscribed by now (the file exists once it is)
            f = Forces(goal=(1, 0, 0), goal_pred=(0, 1, 0), people=(0, 0, 0), obstacles=(0, 0, 0),
                       height=(0, 0, 0.5), total=(1, 1, 0.5), filtered=(0.9, 0.9, 0.4))
            t_end = time.monotonic() + 2.0
            seq = 0
            while time.monotonic() < t_end:
                t = Telemetry(seq=seq, stamp_s=time.monotonic(), state="FOLLOW", forces=f,
                              drone_position=(seq * 0.01, 1.0, 1.8), distance_companion_m=0.1 + seq * 1e-3)
                pub.put(encode(t))
                sent.append(t)
                seq += 1
                time.sleep(0.01)
            time.sleep(0.6)  # more than two flush periods
            os.kill(rec.pid, signal.SIGKILL)
        finally:
            if rec.poll() is None:
                rec.kill()
            _, err = rec.communicate(timeout=10)
        pub.undeclare()
    assert rec.returncode == -signal.SIGKILL, err
    res = ReadResult()
    got = [r.typed() for r in read_messages(path, result=res)]
    assert res.truncated, "a killed recorder cannot have written the summary"
    assert len(got) >= 0.8 * len(sent) and len(got) > 50, (len(got), len(sent), err)
    first = next(i for i, t in enumerate(sent) if t.seq == got[0].seq)
    assert got == sent[first:first + len(got)]


def test_truncated_and_foreign_files(tmp_path):
    path = tmp_path / "t.mcap"
    with McapRecorder(path, flush_s=1e9) as rec:
        for i in range(200):
            rec.write("asfm/lab/drone1/telemetry", Telemetry(seq=i, state="IDLE"))
            if i == 99:
                rec.flush()
    whole = path.read_bytes()
    assert [r.typed().seq for r in read_messages(path)] == list(range(200))
    for cut in (len(whole) - 10, len(whole) // 2 + 7):
        p = tmp_path / f"cut{cut}.mcap"
        p.write_bytes(whole[:cut])
        res = ReadResult()
        seqs = [r.typed().seq for r in read_messages(p, result=res)]
        assert res.truncated and seqs == list(range(len(seqs)))
    bad = tmp_path / "bad.mcap"
    bad.write_text("not an mcap file at all")
    with pytest.raises(McapReadError, match="not an MCAP file"):
        list(read_messages(bad))
    p = subprocess.run([sys.executable, "-m", "asfm.cli", "export", str(bad), "--csv", str(tmp_path / "x")],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "not an MCAP file" in p.stderr and "Traceback" not in p.stderr


def test_json_schemas_are_self_contained():
    for cls in (Telemetry, MocapFrame, VehicleState, Transition):
        s = json_schema(cls)
        assert s["type"] == "object" and "$ref" not in str(s) and "$defs" not in s
    assert message_type_for_key("asfm/lab/mocap/sim/frame") is MocapFrame
    assert message_type_for_key("asfm/lab/d2/telemetry") is Telemetry
    assert message_type_for_key("asfm/lab/d2/status") is None


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


@pytest.mark.slow
def test_plot_writes_its_figures(flight, tmp_path):
    path, _ = flight
    out = tmp_path / "plots"
    p = run_cli("plot", str(path), "--out", str(out), "--width-px", "900", "--height-px", "600")
    names = sorted(x.name for x in out.glob("*.png"))
    assert names == ["distances.png", "forces.png", "topview.png"], p.stdout
    for name in names:
        f = out / name
        assert _png_size(f) == (900, 600)
        assert f.stat().st_size > 20_000, f"{name} looks empty"


@pytest.mark.slow
def test_replayed_mocap_feeds_a_fresh_daemon(flight, tmp_path):
    """The recorded flight's mocap, replayed (re-stamped with this host's clock), is taken by a
    new daemon as live mocap: it sees the human and the drone and drops no frame for its stamps."""
    from asfm.cli.common import query_status
    from asfm.schemas import Keys

    path, _ = flight
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = tmp_path / "daemon.log"
    with open(log, "w") as out:
        daemon = subprocess.Popen([sys.executable, "-m", "asfm.cli", "run", "--zenoh-endpoint", endpoint,
                                   "--mavlink-url", f"udpin:127.0.0.1:{free_port(socket.SOCK_DGRAM)}"],
                                  stdout=out, stderr=subprocess.STDOUT)
    replay = None
    try:
        _wait_up(daemon, log)
        with zenoh.open(make_config("connect", endpoint=endpoint, connect_timeout_ms=500)) as session:
            replay = subprocess.Popen([sys.executable, "-m", "asfm.cli", "replay", str(path), "--keys",
                                       "asfm/lab/mocap/**", "--zenoh-endpoint", endpoint],
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            seen = None
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline and replay.poll() is None:
                st = query_status(session, Keys(), 1.0)
                if st is not None and st.human_seen and st.drone_seen:
                    seen = st
                    break
                time.sleep(0.2)
            assert seen is not None, f"the daemon never saw the replayed human and drone\n{log.read_text()}"
            replay.wait(60)
            assert replay.returncode == 0, replay.stderr.read()
            st = query_status(session, Keys(), 2.0)
            n = sum(1 for r in read_messages(path) if r.topic == "asfm/lab/mocap/sim/frame")
            drops = {k: v for k, v in st.counters.items() if k.startswith("dropped") and v}
            assert st.counters["accepted"] >= 0.95 * n and not drops, (n, st.counters)
    finally:
        for p in (replay, daemon):
            if p is not None and p.poll() is None:
                p.terminate()
                p.wait(15)


def _wait_up(daemon, log, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert daemon.poll() is None, log.read_text()
        if "daemon up" in log.read_text():
            return
        time.sleep(0.1)
    raise AssertionError(f"the daemon did not come up\n{log.read_text()}")


def test_collector_drain_skips_a_bad_payload_with_one_line_and_hands_on_the_rest(capsys):
    """asfm ros2, asfm foxglove: a payload that is not its schema is counted and said once; the
    good ones around it still arrive, in order."""
    import threading

    from asfm.cli.record_cmd import Collector
    from asfm.schemas import Telemetry, decode, encode

    class Sample:
        def __init__(self, key: str, data: bytes) -> None:
            self.key_expr = key
            self.payload = type("P", (), {"to_bytes": lambda _self: data})()

    col, got, stop = Collector(), [], threading.Event()
    key = "asfm/lab/drone1/telemetry"
    good = [encode(Telemetry(state="IDLE", seq=n)) for n in (1, 2)]
    for data in (good[0], b"\x00garbage", good[1], b"\xff"):
        col.on_sample(Sample(key, data))

    def handle(k: str, data: bytes) -> None:
        got.append(decode(Telemetry, data).seq)
        if len(got) == 2:
            stop.set()

    assert col.drain(stop, 5.0, handle, "asfm test") == 2
    assert got == [1, 2]
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"asfm test: skipped a bad message on {key}: ")
