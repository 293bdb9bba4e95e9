"""The benchmarks still run and measure what they claim (no speed thresholds: those live in
bench/RESULTS.md). A short run of each, checked for well-formed, matched results."""

import json
import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "bench"


def test_latency_bench_matches_setpoints_to_frames(tmp_path):
    out = tmp_path / "latency.json"
    subprocess.run([sys.executable, str(BENCH / "latency.py"), "--seconds", "2", "--json", str(out)],
                   check=True, timeout=120, capture_output=True)
    r = json.loads(out.read_text())["default"]
    hop, daemon = r["bare_hop"], r["daemon"]
    assert hop["n"] > 200  # 240 Hz for 2 s, the first (warm-up) second dropped
    # every setpoint in the window was matched to the frame it came from (50 Hz for 2 s)
    assert daemon["matched"] >= 50 and daemon["matched"] <= daemon["setpoints_in_window"]
    for s in (hop, daemon):
        assert 0 < s["p50_ms"] <= s["p99_ms"] <= s["max_ms"]
    assert 0 < daemon["daemon_cpu_pct"] < 200


def test_tick_bench_reports_every_piece():
    res = subprocess.run([sys.executable, str(BENCH / "bench_tick.py"), "--calls", "5"],
                         check=True, timeout=120, capture_output=True, text=True)
    lines = res.stdout.splitlines()
    for piece in ("decode", "tracker ingest", "tracker scene", "controller step", "frame -> step"):
        row = next(line for line in lines if line.startswith(piece))
        hot = float(row[26:].split()[0])
        assert hot > 0


def test_latency_breakdown_times_every_piece_of_the_live_daemon():
    res = subprocess.run([sys.executable, str(BENCH / "latency_breakdown.py"), "--seconds", "2"],
                         check=True, timeout=120, capture_output=True, text=True)
    lines = res.stdout.splitlines()
    assert int(lines[0].split(";")[1].split()[0]) >= 50  # ticks recorded (50 Hz, 2 s + settling)
    pieces = {}
    for line in lines[2:]:
        label, nums = line[:28].strip(), [float(x) for x in line[28:].split()]
        pieces[label] = nums
    assert set(pieces) == {"Zenoh callback -> loop", "decode + tracker ingest", "facts, supervisor, scene",
                           "controller step", "step -> send", "send_velocity", "callback -> sent, in all"}
    step_wall, step_cpu = pieces["controller step"][0], pieces["controller step"][3]
    assert 0 < step_cpu <= step_wall * 1.05  # CPU time cannot exceed wall time (timer granularity aside)
    # the pieces are consecutive segments of the whole: their medians add up to about its median
    parts = sum(pieces[k][0] for k in pieces if k != "callback -> sent, in all")
    assert 0.6 * parts <= pieces["callback -> sent, in all"][0] <= 1.4 * parts


def test_companion_bench_flies_both_variants_on_the_same_seeds(tmp_path):
    out = tmp_path / "companion.json"
    subprocess.run([sys.executable, str(BENCH / "bench_companion.py"), "--experiments", "2",
                    "--seconds", "12", "--settle", "6", "--json", str(out)],
                   check=True, timeout=120, capture_output=True)
    r = json.loads(out.read_text())
    assert r["seeds"] == [0, 1] and len(r["results"]) == 2
    for v in r["results"].values():
        assert 0 < v["median_error_m"] <= v["worst_median_error_m"]
        assert 0 <= v["share_over_1m"] <= 1 and v["seconds_over_2m_mean"] <= v["seconds_over_2m_worst"]
        assert v["min_separation_m"] > 0
