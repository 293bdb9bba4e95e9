"""The benchmarks still run and measure what they claim (no speed thresholds: those live in
bench/RESULTS.md). A short run of each, checked for well-formed, matched results. No count
depends on how fast the machine is: what was measured is compared with what was sent."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parents[1] / "bench"


def run(argv: list[str], timeout: float = 300):
    """Run a bench script; on failure the assertion shows its stderr."""
    p = subprocess.run([sys.executable, *argv], timeout=timeout, capture_output=True, text=True)
    assert p.returncode == 0, f"{' '.join(argv)} exited {p.returncode}\nstdout:{p.stdout[-2000:]}\n" \
                              f"stderr:{p.stderr[-4000:]}"
    return p


@pytest.mark.slow
def test_latency_bench_matches_setpoints_to_frames(tmp_path):
    out = tmp_path / "latency.json"
    run([str(BENCH / "latency.py"), "--seconds", "2", "--json", str(out)])
    r = json.loads(out.read_text())["default"]
    hop, daemon = r["bare_hop"], r["daemon"]
    assert 1 <= hop["n"] <= 240 * 2  # at most what the 240 Hz publisher can send in 2 s
    # the setpoints the tap saw in the window were matched to the frames they came from (a few at
    # the window's edges may miss their telemetry, more on a busy machine: 9 of 19 at load 3)
    assert daemon["setpoints_in_window"] >= 1
    assert 0.4 * daemon["setpoints_in_window"] - 3 <= daemon["matched"] <= daemon["setpoints_in_window"]
    for s in (hop, daemon):
        assert 0 < s["p50_ms"] <= s["p99_ms"] <= s["max_ms"]
    assert 0 < daemon["daemon_cpu_pct"] < 200


def test_tick_bench_reports_every_piece():
    res = run([str(BENCH / "bench_tick.py"), "--calls", "5"])
    lines = res.stdout.splitlines()
    for piece in ("decode", "tracker ingest", "tracker scene", "controller step", "frame -> step"):
        row = next(line for line in lines if line.startswith(piece))
        hot = float(row[26:].split()[0])
        assert hot > 0


@pytest.mark.slow
def test_latency_breakdown_times_every_piece_of_the_live_daemon():
    res = run([str(BENCH / "latency_breakdown.py"), "--seconds", "2"])
    lines = res.stdout.splitlines()
    assert int(lines[0].split(";")[1].split()[0]) >= 1  # ticks recorded
    pieces = {}
    for line in lines[2:]:
        label, nums = line[:28].strip(), [float(x) for x in line[28:].split()]
        pieces[label] = nums
    assert set(pieces) == {"Zenoh callback -> loop", "decode + tracker ingest", "facts, supervisor, scene",
                           "controller step", "step -> send", "send_velocity", "callback -> sent, in all"}
    step_wall, step_cpu = pieces["controller step"][0], pieces["controller step"][3]
    assert 0 < step_cpu <= step_wall * 1.05  # CPU time cannot exceed wall time (timer granularity aside)
    # the pieces are consecutive segments of the whole: the whole is at least about their sum
    # (medians do not add exactly; on a loaded machine the waits between the pieces grow the
    # whole — 2.7x the sum at load 4 — so only the lower bound holds whatever the load)
    parts = sum(pieces[k][0] for k in pieces if k != "callback -> sent, in all")
    assert 0.5 * parts <= pieces["callback -> sent, in all"][0]


def test_companion_bench_flies_both_variants_on_the_same_seeds(tmp_path):
    out = tmp_path / "companion.json"
    run([str(BENCH / "bench_companion.py"), "--experiments", "2", "--seconds", "12", "--settle", "6",
         "--json", str(out)])
    r = json.loads(out.read_text())
    assert r["seeds"] == [0, 1] and len(r["results"]) == 2
    for v in r["results"].values():
        assert 0 < v["median_error_m"] <= v["worst_median_error_m"]
        assert 0 <= v["share_over_1m"] <= 1 and v["seconds_over_2m_mean"] <= v["seconds_over_2m_worst"]
        assert v["min_separation_m"] > 0


def test_sweep_diff_pairs_by_seed(tmp_path):
    """Only the seeds in both files are paired; the difference is B − A of each pair."""
    head = "method,pedestrians,density,seed,performance,min_separation_m,personal_space_time_s," \
           "floor_breaches,geofence_exits\n"
    a = ["asfm_pred,10,0.07,1,0.5,1,0,2,0", "asfm_pred,10,0.07,2,0.7,1,0,1,0",
         "asfm_pred,10,0.07,3,0.9,1,0,0,0"]
    b = ["asfm_pred,10,0.07,2,0.6,1,0,4,1", "asfm_pred,10,0.07,1,0.7,1,0,0,0"]
    (tmp_path / "a.csv").write_text(head + "\n".join(a) + "\n")
    (tmp_path / "b.csv").write_text(head + "\n".join(b) + "\n")
    out = run([str(BENCH / "sweep_diff.py"), str(tmp_path / "a.csv"), str(tmp_path / "b.csv")]).stdout
    row = out.strip().splitlines()[-1]
    assert row.startswith("| asfm_pred | 0.07 | 2 | 0.600 | 0.650 | +0.050 ± 0.294 | 3 → 4 | 0 → 1 |"), out


def test_variants_bench_flies_each_config_on_the_same_seeds(tmp_path):
    cfg = tmp_path / "react.toml"
    cfg.write_text("[model.guards]\napproach_reaction_s = 0.65\n")
    out = tmp_path / "variants.json"
    run([str(BENCH / "bench_variants.py"), "--variant", f"react={cfg}", "--scenarios", "promenade",
         "--autopilots", "px4", "--experiments", "2", "--seconds", "12", "--settle", "6", "--json", str(out)])
    r = json.loads(out.read_text())
    assert r["seeds"] == [0, 1] and set(r["results"]) == {"promenade/px4/shipped", "promenade/px4/react"}
    for v in r["results"].values():
        assert 0 < v["median_m"] <= v["p90_m"] <= v["max_m"] and v["min_separation_m"] > 0


def test_vehicle_lag_bench_flies_every_case():
    p = run([str(BENCH / "bench_vehicle_lag.py"), "--experiments", "1", "--seconds", "10", "--settle", "4"])
    lines = [ln for ln in p.stdout.splitlines() if "median" in ln]
    assert len(lines) == 5 and all(" m  p90 " in ln for ln in lines)


ETHUCY = Path(__file__).resolve().parents[2] / "shared" / "data" / "ethucy"


def test_polite_sets_the_drone_against_real_pedestrians_at_the_same_density(tmp_path):
    """Breaches per minute of flight against the real encounter rate at the level's local density;
    the paired Δρ against a base sweep of the same seeds."""
    import pytest

    if not ETHUCY.is_dir():
        pytest.skip(f"ETH/UCY data not at {ETHUCY}")
    head = ("method,pedestrians,density,seed,performance,min_separation_m,personal_space_time_s,"
            "floor_breaches,geofence_exits,overflights,drone_reaction,contacts,breaches_drone_closed,"
            "duration_s\n")
    new = ["asfm_pred,10,0.07,1,0.6,0.4,0,1,0,0,attentive,0,1,60.0",
           "asfm_pred,10,0.07,2,0.8,1.0,0,0,0,0,attentive,0,0,60.0",
           "asfm_pred,10,0.07,3,0.7,0.2,0,1,0,0,attentive,1,1,60.0"]
    base = ["asfm_pred,10,0.07,1,0.5,0.4,0,6,0,0,attentive,2,5,60.0",
            "asfm_pred,10,0.07,2,0.7,1.0,0,6,0,0,attentive,0,3,60.0",
            "asfm_pred,10,0.07,3,0.7,0.2,0,6,0,0,attentive,1,6,60.0"]
    for name, rows in (("new", new), ("base", base)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "results.csv").write_text(head + "\n".join(rows) + "\n")
    out = run([str(BENCH / "polite.py"), str(tmp_path / "new"), "--vs", str(tmp_path / "base"),
               "--agent-experiments", "30", "--out", str(tmp_path / "fig.png")]).stdout
    row = next(line for line in out.splitlines() if line.startswith("| asfm_pred | 0.07"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    local, real, per_min, ok, closed, contacts = float(cells[2]), float(cells[3]), cells[4], cells[5], \
        cells[6], cells[7]
    assert 0.05 < local < 0.2 and 0.5 < real < 3.0  # the sweep level's crowding, and real people there
    assert per_min == "0.67"  # 2 breaches in 3 minutes
    assert ok == ("yes" if 0.67 <= real else "**no**")
    assert closed == "100.0 %" and contacts == "1"
    assert cells[9] == "6.00, 77.8 %, 3, 0.633" and cells[10].startswith("+0.0667 ±")
    assert (tmp_path / "fig.png").stat().st_size > 0


def test_vehicle_residual_finds_what_the_model_does_not_explain(tmp_path):
    """A trace flown exactly by the PX4 preset leaves no residual; the same with 0.1 m/s of noise
    per axis leaves √2 · 0.1, and no shift of the dead time explains the first better; the fit's
    grid stops at a disturbance adding at least the target."""
    sys.path.insert(0, str(BENCH))
    import vehicle_residual as vr

    from asfm.daemon.model.response import PX4_RESPONSE

    rng = np.random.default_rng(3)
    n = 1500  # 30 s at the daemon's 50 Hz
    t = np.arange(n) * vr.DT_S
    sp = np.zeros((n, 3))
    sp[:, :2] = np.cumsum(rng.normal(0.0, 0.03, (n, 2)), axis=0)  # a wandering velocity command
    exact = vr._fly(sp, PX4_RESPONSE, np.zeros(3))
    noisy = exact.copy()
    noisy[:, :2] += rng.normal(0.0, 0.1, (n, 2))
    paths = []
    for name, v in (("exact", exact), ("noisy", noisy)):
        paths.append(tmp_path / f"{name}.npz")
        np.savez(paths[-1], t=t, setpoint=sp, drone_velocity=v)
    assert vr.residual(dict(np.load(paths[0])), PX4_RESPONSE)["rms_mps"] < 1e-9
    noisy_rms = vr.residual(dict(np.load(paths[1])), PX4_RESPONSE)["rms_mps"]
    assert noisy_rms == pytest.approx(0.1 * 2 ** 0.5, rel=0.1)
    p = run([str(BENCH / "vehicle_residual.py"), "--autopilot", "px4", *map(str, paths),
             "--fit-target", "0.1", "--shifts"])
    # the exact trace's dead time is the preset's: no shift explains it better
    assert "(least at +0.00 s)" in [ln for ln in p.stdout.splitlines() if "least at" in ln][0]
    adds = [float(ln.split("adds ")[1].split()[0]) for ln in p.stdout.splitlines() if "adds " in ln]
    assert adds and adds[-1] >= 0.1 and all(a < 0.1 for a in adds[:-1])
    assert adds == sorted(adds)
