"""``asfm demo --drones N`` (issue #27): the per-drone verdicts and their aggregation with the
drone–drone figures (separation, downwash) from the mocap, the generated daemon configs, the
refusals, and a short two-drone demo end to end."""

from __future__ import annotations

import json
import stat
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
from test_demo import report_bound_m

from asfm.cli.demo_cmd import VERDICT_RE
from asfm.cli.demo_drones import (
    DronePairs,
    DroneRecorder,
    client_config,
    daemon_config,
    drones_line,
    drones_report,
)
from asfm.daemon.config import check_flying_file, load_config
from asfm.daemon.model.params import GuardParams
from asfm.schemas import Body, MocapFrame, Telemetry, Transition, encode

G = GuardParams()
NAMES = ["drone1", "drone2"]


def _sample(data: bytes):
    return SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: data))


def _flight(rec: DroneRecorder, *, land: bool = True, nearest: float = 2.0) -> None:
    """A synthetic flight into ``rec``: 30 s at 50 Hz, FOLLOW from 3 s, LANDED at the end (or not)."""
    t0 = 1000.0

    def tr(t: float, a: str, b: str, why: str) -> None:
        rec.transitions.append((t0 + t, Transition(from_state=a, to_state=b, reason=why)))

    tr(0.1, "IDLE", "TAKEOFF", "operator: takeoff")
    tr(3.0, "TAKEOFF", "FOLLOW", "take-off complete")
    for i in range(1500):
        t = t0 + i * 0.02
        state = "TAKEOFF" if t < t0 + 3.0 else ("FOLLOW" if t < t0 + 26.0 else "LANDING")
        if land and t >= t0 + 29.0:
            state = "LANDED"
        rec.telemetry.append((t, Telemetry(seq=i, stamp_s=t, state=state, nearest_person_m=nearest,
                                           distance_companion_m=0.3, setpoint_rate_hz=50.0)))
    tr(26.0, "FOLLOW", "LANDING", "operator: land")
    if land:
        tr(29.0, "LANDING", "LANDED", "on the ground")


def _frame(seq: int, positions: dict[str, tuple[float, float, float]]) -> MocapFrame:
    bodies = [Body(name=n, kind="drone", position=p) for n, p in positions.items()]
    bodies += [Body(name="human1", kind="human", position=(0.0, 0.0, 1.8))]
    return MocapFrame(seq=seq, stamp_s=seq / 120.0, source="sim", bodies=bodies)


def _pairs(frames) -> DronePairs:
    pairs = DronePairs(NAMES)
    pairs.on_frame(_frame(0, {"drone1": (0.0, 0.0, 1.8), "drone2": (0.0, 0.3, 1.8)}))  # not scoring yet
    pairs.scoring = True
    for seq, pos in enumerate(frames, start=1):
        pairs.on_frame(_frame(seq, pos))
    return pairs


APART = [{"drone1": (0.0, 0.0, 1.8), "drone2": (3.0 + 0.01 * k, 0.0, 1.8)} for k in range(50)]


def _report(recs, pairs, **kw):
    return drones_report(recs, pairs, 1000.0, 1031.0, t0=999.0,
                         land_requested={d: 1025.9 for d in recs}, follow_window_s=22.0, **kw)


def test_every_drone_passing_and_apart_is_a_pass_with_each_drones_report():
    recs = {d: DroneRecorder(d, h) for d, h in zip(NAMES, ["human1", "human2"], strict=True)}
    for r in recs.values():
        _flight(r)
    report = _report(recs, _pairs(APART))
    assert report["verdict"] == "PASS" and report["verdict_reasons"] == []
    assert set(report["drones"]) == set(NAMES)
    for r in report["drones"].values():
        assert r["verdict"] == "PASS" and r["took_off"] and r["landed"] and r["daemon_exit"] == 0
        assert r["median_companion_error_m"] == pytest.approx(0.3)
    assert report["drone_drone_min_separation_m"] == pytest.approx(3.0)
    assert report["downwash_incursions"] == 0 and report["drone_pair_frames"] == 50
    assert report["drone_separation_m"] == G.drone_separation_m
    assert report["downwash_radius_m"] == G.downwash_radius_m
    assert report["downwash_depth_m"] == G.downwash_depth_m
    json.dumps(report)  # the --report file
    assert drones_line(report) == "PASS  2 drones, 2 passed, closest two 3.00 m apart (separation 1 m), " \
                                  "no downwash incursion"


def test_one_drone_failing_fails_the_demo_naming_it():
    recs = {d: DroneRecorder(d, h) for d, h in zip(NAMES, ["human1", "human2"], strict=True)}
    _flight(recs["drone1"])
    _flight(recs["drone2"], land=False)
    report = _report(recs, _pairs(APART))
    assert report["drones"]["drone1"]["verdict"] == "PASS"
    assert report["drones"]["drone2"]["verdict"] == "FAIL"
    assert report["verdict"] == "FAIL"
    assert report["verdict_reasons"] == ["drone2: did NOT land"]
    assert drones_line(report).startswith("FAIL  2 drones, 1 passed")
    # a daemon that exited badly fails its drone alone
    for r in recs.values():
        r.telemetry.clear()
        r.transitions.clear()
        _flight(r)
    report = _report(recs, _pairs(APART), daemon_exit={"drone1": 3, "drone2": 0})
    assert report["verdict"] == "FAIL"
    assert [r["verdict"] for r in report["drones"].values()] == ["FAIL", "PASS"]


def test_drones_too_close_or_in_the_wash_fail_the_demo():
    recs = {d: DroneRecorder(d, h) for d, h in zip(NAMES, ["human1", "human2"], strict=True)}
    for r in recs.values():
        _flight(r)
    close = APART[:10] + [{"drone1": (0.0, 0.0, 1.8), "drone2": (0.8, 0.0, 1.8)}] * 5 + APART[:10]
    report = _report(recs, _pairs(close))
    assert report["verdict"] == "FAIL" and all(r["verdict"] == "PASS" for r in report["drones"].values())
    assert report["drone_drone_min_separation_m"] == pytest.approx(0.8)
    assert report["drone_separation_episodes"] == 2  # once for each drone of the pair
    assert "two drones came 0.80 m apart" in report["verdict_reasons"][0]
    assert drones_line(report).startswith("FAIL  two drones came 0.80 m apart")
    # drone2 1.2 m under drone1, 0.3 m aside: inside its cylinder (> 1 m apart: no separation breach)
    wash = APART[:10] + [{"drone1": (0.0, 0.0, 2.5), "drone2": (0.3, 0.0, 1.3)}] * 5 + APART[:10]
    report = _report(recs, _pairs(wash))
    assert report["drone_drone_min_separation_m"] > G.drone_separation_m
    assert report["downwash_incursions"] == 1 and report["verdict"] == "FAIL"
    assert any("downwash" in r for r in report["verdict_reasons"])
    # below the cylinder's depth is no incursion
    deep = [{"drone1": (0.0, 0.0, 3.8), "drone2": (0.3, 0.0, 0.3)}] * 5
    assert _report(recs, _pairs(deep))["downwash_incursions"] == 0
    # no frame with both drones: unknown, not a pass
    missing = DronePairs(NAMES)
    missing.scoring = True
    missing.on_frame(_frame(1, {"drone1": (0.0, 0.0, 1.8)}))
    report = _report(recs, missing)
    assert report["drone_drone_min_separation_m"] is None and report["verdict"] == "FAIL"
    assert report["drone_pair_incomplete_frames"] == 1


def test_a_drones_breach_is_named_from_its_own_view_of_the_frame():
    """drone2's recorder names the person nearest drone2 (not drone1), and another drone's human
    as a person, not as its accompanied one."""
    rec = DroneRecorder("drone2", "human2")
    frame = MocapFrame(seq=1, stamp_s=0.0, source="sim", bodies=[
        Body(name="drone1", kind="drone", position=(0.0, 0.0, 1.5)),
        Body(name="human1", kind="human", position=(10.3, 0.0, 1.8)),
        Body(name="human2", kind="human", position=(12.0, 0.0, 1.8)),
        Body(name="drone2", kind="drone", position=(10.0, 0.0, 1.5))])
    rec.on_mocap(_sample(encode(frame)))
    rec.on_tel(_sample(encode(Telemetry(seq=1, stamp_s=1.0, state="FOLLOW", nearest_person_m=0.3))))
    assert rec.who[0][:2] == ("human1", "pedestrian")


def test_the_generated_daemon_config_names_its_drone_human_link_and_site(tmp_path):
    path = tmp_path / "drone2.toml"
    client = tmp_path / "zenoh-client.json5"
    client.write_text(client_config("tcp/127.0.0.1:7999"))
    path.write_text(daemon_config("lab", "drone2", "human2", ["drone1", "drone2", "drone3"], 40001,
                                  "tcp/127.0.0.1:7999", client))
    check_flying_file(path)  # what asfm run --config asks of a config that flies
    cfg = load_config(path)
    assert (cfg.site, cfg.drone, cfg.bodies.drone, cfg.bodies.human) == ("lab", "drone2", "drone2", "human2")
    assert cfg.drones.names == ["drone1", "drone2", "drone3"]
    assert cfg.mavlink.url == "udpin:127.0.0.1:40001"
    assert cfg.zenoh.config_file == str(client)
    assert (cfg.model.guards.fence_min, cfg.model.guards.fence_max) == (G.fence_min, G.fence_max)
    conf = json.loads(client.read_text())
    assert conf["mode"] == "client" and conf["connect"]["endpoints"] == ["tcp/127.0.0.1:7999"]


def _demo(*argv: str, timeout_s: float = 60.0):
    return subprocess.run([sys.executable, "-m", "asfm.cli", "demo", *argv], capture_output=True, text=True,
                          timeout=timeout_s)


@pytest.mark.parametrize("argv, words", [
    (["--drones", "2", "--secure", "--record", "x.mcap"], "--record with --secure"),
    (["--drones", "5", "--scenario", "crossing"], "1 to 4"),
    (["--drones", "0"], "--drones"),
    (["--drones", "two"], "--drones"),
])
def test_the_demo_refuses_what_several_drones_cannot_do_in_one_line(argv, words, tmp_path):
    p = _demo(*argv, "--duration", "15", "--log-dir", str(tmp_path / "logs"))
    assert p.returncode == 2, p.stdout + p.stderr
    err = p.stderr.strip().splitlines()
    assert words in err[-1] and "Traceback" not in p.stderr, p.stderr
    assert "starting the daemon" not in p.stdout


@pytest.mark.integration
@pytest.mark.slow
def test_demo_with_two_drones_takes_off_accompanies_and_lands(tmp_path):
    report_path = tmp_path / "report.json"
    p = _demo("--drones", "2", "--scenario", "plaza", "--duration", "30", "--autopilot", "ardupilot",
              "--report", str(report_path), "--quiet", "--log-dir", str(tmp_path), timeout_s=300)
    logs = "".join(f.read_text()[-2000:] for f in tmp_path.glob("*.log"))
    assert p.returncode == 0, f"stdout:{p.stdout[-2000:]}\nstderr:{p.stderr[-3000:]}\nlogs:{logs}"
    lines = p.stdout.strip().splitlines()
    assert len(lines) == 3, p.stdout  # --quiet: a verdict line per drone and one for the drones together
    report = json.loads(report_path.read_text())
    for name, line in zip(NAMES, lines, strict=False):
        assert line.startswith(f"{name}  ")
        m = VERDICT_RE.match(line.removeprefix(f"{name}  "))
        assert m and m["verdict"] == "PASS" and m["took"] == "took off" and m["landed"] == "landed", line
        r = report["drones"][name]
        assert float(m["error_m"]) <= report_bound_m(r), (line, r["overruns"], r["counters"]["ticks"])
    assert lines[2].startswith("PASS  2 drones, 2 passed")
    assert report["verdict"] == "PASS" and set(report["drones"]) == set(NAMES)
    assert report["drone_drone_min_separation_m"] >= G.drone_separation_m
    assert report["downwash_incursions"] == 0 and report["drone_pair_frames"] > 0
    for name in NAMES:
        r = report["drones"][name]
        assert r["took_off"] and r["landed"] and r["verdict"] == "PASS" and r["daemon_exit"] in (0, -15)
        assert [s["to"] for s in r["state_transitions"]][:2] == ["TAKEOFF", "FOLLOW"]
        assert r["state_transitions"][-1]["to"] == "LANDED"
        assert r["mocap_frames"] > 0 and r["telemetry_messages"] > 0
    for name in NAMES:  # each daemon ran with its generated config
        cfg = load_config(tmp_path / f"{name}.toml")
        assert cfg.drone == name and cfg.drones.names == NAMES


@pytest.mark.integration
@pytest.mark.slow
def test_secure_demo_with_two_drones_over_natnet_flies_each_on_its_own_identity(tmp_path):
    """``--secure --mocap natnet --drones 2``: one site (asfm site init, several drones), its router
    the hub, each daemon on its own identity, the world serving NatNet as Motive does and the
    bridge publishing every drone and person as the site's mocap identity, the demo commanding as
    the operator."""
    log_dir = tmp_path / "demo"
    p = _demo("--drones", "2", "--secure", "--mocap", "natnet", "--scenario", "plaza", "--duration", "20",
              "--autopilot", "px4",
              "--report", str(tmp_path / "report.json"), "--log-dir", str(log_dir), timeout_s=300)
    logs = {f.name: f.read_text() for f in log_dir.glob("*.log")}
    tails = "".join(f"\n--- {k}\n{v[-2000:]}" for k, v in logs.items())
    assert p.returncode == 0, p.stdout + p.stderr + tails
    assert "starting the site router on tls/127.0.0.1:" in p.stdout, p.stdout
    assert f"asfm watch --all --zenoh-config {log_dir / 'site' / 'viewer.json5'}" in p.stdout
    bridge = logs["natnet-bridge.log"]
    assert "connected to asfm simulated Motive" in bridge and "malformed 0" in bridge, bridge[-2000:]
    assert "not in the body map" not in bridge, bridge[-2000:]
    site = log_dir / "site"
    assert stat.S_IMODE((site / "ca.key").stat().st_mode) == 0o600
    for name in NAMES:
        assert f"starting the daemon of {name} as daemon-{name}" in p.stdout
        cfg = load_config(log_dir / f"{name}.toml")
        assert Path(cfg.zenoh.config_file) == site / f"daemon-{name}.json5"
        assert stat.S_IMODE((site / f"daemon-{name}.key").stat().st_mode) == 0o600
        log = logs[f"daemon-{name}.log"]
        # commanded as the site's operator, fed by the site's mocap identity (the only source the
        # router lets publish mocap), and its neighbour heard
        assert "operator operator takeoff" in log and "operator operator land" in log, log[-2000:]
        assert "new mocap source 'mocap'" in log, log[-2000:]
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["verdict"] == "PASS" and report["drone_pair_frames"] > 0
    for name in NAMES:
        r = report["drones"][name]
        assert r["took_off"] and r["landed"] and r["verdict"] == "PASS"
        assert r["median_companion_error_m"] <= report_bound_m(r)
