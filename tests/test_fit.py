"""asfm fit, small and fast: parameters recovered from a synthetic recording, the CSV export read
like the MCAP, the A–d degeneracy, the metric fit at a tiny budget writing a parameter file
that the daemon config and the sweep load, and one-line errors for bad input."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from asfm.cli.main import main
from asfm.daemon.config import ConfigError, load_config
from asfm.daemon.model.params import DRONE_PERSON, ControllerParams, SocialParams
from asfm.sim import fit as F

# Known parameters, away from every preset and from the search box's centre.
TRUE = SocialParams(k=4.0, A=3.5, B=0.45, d=DRONE_PERSON.d, lam=0.35)
LAG_S, DELAY_S = 0.2, 0.1


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec")
    params = dataclasses.replace(ControllerParams(), drone_person=TRUE)
    [path] = F.simulate_recordings(out, params, density=0.21, experiments=1, duration_s=40.0,
                                   vehicle_tau_s=LAG_S, vehicle_delay_s=DELAY_S, noise_m=0.002, seed=3)
    return path


@pytest.fixture(scope="module")
def tracks(recording):
    rec = F.read_recording(recording)
    assert rec.has_telemetry
    return F.make_tracks(rec, ControllerParams(), lag_s=LAG_S, delay_s=DELAY_S)


def test_recordings_fit_recovers_known_parameters(tracks):
    obj = F.RecordingsObjective(tracks, ControllerParams(), F.RECORDINGS_FREE, lag_s=LAG_S, delay_s=DELAY_S)
    res = F.evolve(obj, obj.free, seed=1, popsize=16, generations=30, polish=True, tol=1e-4)
    got = obj.values(res.x)
    assert got["A"] == pytest.approx(TRUE.A, rel=0.15)
    assert got["B"] == pytest.approx(TRUE.B, rel=0.15)
    assert got["k"] == pytest.approx(TRUE.k, rel=0.15)
    assert abs(got["lam"] - TRUE.lam) < 0.15
    start = obj(np.array([getattr(DRONE_PERSON, n) for n in obj.free]))
    assert res.fun < start
    # the history is per generation, best-so-far never rises
    best = [h["best_so_far"] for h in res.history]
    assert len(best) >= 2 and all(b2 <= b1 for b1, b2 in zip(best, best[1:], strict=False))


def test_a_and_d_are_one_parameter(tracks):
    """A·e^((d − r)/B) depends on A and d only through A·e^(d/B): why d is held by default."""
    obj = F.RecordingsObjective(tracks, ControllerParams(), ("A", "B", "d"), lag_s=LAG_S, delay_s=DELAY_S)
    A, B, d = 3.0, 0.5, 0.3
    d2 = 0.1
    same = obj(np.array([[A, A * math.exp((d - d2) / B)], [B, B], [d, d2]]))
    assert same[0] == pytest.approx(same[1], rel=1e-9)
    other = obj(np.array([A, B, d2]))
    assert abs(other - same[0]) > 1e-6 * same[0]


def test_csv_export_reads_like_the_mcap(recording, tracks, tmp_path):
    from asfm.cli.export_cmd import export_csv

    export_csv(recording, tmp_path / "csv")
    rec = F.read_recording(tmp_path / "csv")
    assert rec.has_telemetry
    t2 = F.make_tracks(rec, ControllerParams(), lag_s=LAG_S, delay_s=DELAY_S)
    assert [t.t.size for t in t2] == [t.t.size for t in tracks]
    a = F.RecordingsObjective(tracks, ControllerParams(), F.RECORDINGS_FREE, lag_s=LAG_S, delay_s=DELAY_S)
    b = F.RecordingsObjective(t2, ControllerParams(), F.RECORDINGS_FREE, lag_s=LAG_S, delay_s=DELAY_S)
    x = np.array([TRUE.k, TRUE.A, TRUE.B, TRUE.lam])
    assert a.n_used == b.n_used and b(x) == pytest.approx(a(x), rel=1e-6)


def test_fit_recordings_cli_writes_a_file_the_daemon_loads(recording, tmp_path, capsys):
    out = tmp_path / "fit"
    rc = main(["fit", "--recordings", str(recording), "--lag", str(LAG_S), "--delay", str(DELAY_S),
               "--popsize", "8", "--generations", "3", "--out", str(out), "--quiet"])
    assert rc == 0
    for name in ("params.toml", "fit_table.md", "fit_table.csv", "fitness_history.png", "history.csv"):
        assert (out / name).stat().st_size > 0
    table = (out / "fit_table.md").read_text()
    assert "drone_person" in table and "fitted (this run)" in table and "per_per_zanlungo" in table
    cfg_file = tmp_path / "asfm.toml"
    cfg_file.write_text('model_file = "fit/params.toml"\n')
    cfg = load_config(cfg_file)
    fitted, _ = F.load_params(out / "params.toml")
    assert cfg.model.drone_person == fitted.drone_person != DRONE_PERSON
    assert cfg.model_file == str(out / "params.toml")


def test_metric_fit_tiny_budget_then_daemon_and_sweep_load_it(tmp_path, capsys):
    out = tmp_path / "m"
    rc = main(["fit", "--metric", "--popsize", "5", "--generations", "1", "--experiments", "2",
               "--duration", "6", "--densities", "0.07", "--workers", "1", "--out", str(out), "--quiet"])
    assert rc == 0
    text = (out / "params.toml").read_text()
    assert "[model]" in text and "drone_person" in text and "[model.height]" in text
    rows = (out / "evaluations.csv").read_text().splitlines()
    assert len(rows) == 1 + 1 + 5 * 2  # header, the start, population x (initial + 1 generation)
    fitted, _ = F.load_params(out / "params.toml")
    # the daemon's config takes it with its own builder
    cfg_file = tmp_path / "daemon.toml"
    cfg_file.write_text(f'model_file = "{out / "params.toml"}"\n')
    cfg = load_config(cfg_file)
    assert (cfg.model.alpha, cfg.model.gamma, cfg.model.height) == (fitted.alpha, fitted.gamma, fitted.height)
    # and the sweep flies it
    sw_out = tmp_path / "sw"
    rc = main(["sweep", "--params", str(out / "params.toml"), "--experiments", "1", "--methods", "asfm_pred",
               "--densities", "0.07", "--duration", "3", "--workers", "1", "--out", str(sw_out), "--quiet"])
    assert rc == 0 and (sw_out / "results.csv").exists()


def test_model_file_conflicts_and_bad_keys_are_named(tmp_path):
    pf = tmp_path / "p.toml"
    pf.write_text("[model]\nalpha = 0.3\ngama = 1.0\n")
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'model_file = "{pf}"\n')
    with pytest.raises(ConfigError, match=r"p\.toml: model\.gama: unknown key"):
        load_config(cfg)
    pf.write_text("[model]\nalpha = 0.3\n")
    cfg.write_text(f'model_file = "{pf}"\n[model]\nalpha = 0.5\n')
    with pytest.raises(ConfigError, match=r"model\.alpha: set to 0\.5 here and to 0\.3 in model_file"):
        load_config(cfg)
    cfg.write_text(f'model_file = "{pf}"\n[model]\nalpha = 0.3\nbeta = 0.7\n')  # equal values agree
    c = load_config(cfg)
    assert (c.model.alpha, c.model.beta) == (0.3, 0.7)
    cfg.write_text('model_file = "missing.toml"\n')
    with pytest.raises(ConfigError, match="missing.toml does not exist"):
        load_config(cfg)


@pytest.mark.parametrize("argv, words", [
    (["fit", "--recordings", "/nonexistent/x.mcap"], "no such file"),
    (["fit", "--recordings", "{tmp}/junk.mcap"], "not an MCAP file"),
    (["fit", "--recordings", "{tmp}/tel.mcap"], "no mocap frames"),
    (["fit", "--recordings", "{tmp}/junk.mcap", "--free", "k,gamma"], "cannot fit 'gamma'"),
    (["fit", "--metric", "--popsize", "3"], "--popsize must be ≥ 5"),
    (["fit", "--metric", "--params", "{tmp}/bad.toml"], "model.gama: unknown key"),
    (["fit", "--metric", "--scenario", "nosuchscenario"], "nosuchscenario"),
    (["sweep", "--params", "{tmp}/bad.toml", "--experiments", "1"], "model.gama: unknown key"),
])
def test_bad_input_is_one_line(argv, words, tmp_path, capsys):
    from asfm.drivers.mcap_io import McapRecorder
    from asfm.schemas import Telemetry

    (tmp_path / "junk.mcap").write_text("not mcap")
    (tmp_path / "bad.toml").write_text("[model]\ngama = 1\n")
    with McapRecorder(tmp_path / "tel.mcap") as rec:
        rec.write("asfm/lab/drone1/telemetry", Telemetry(state="FOLLOW"))
    rc = main([a.replace("{tmp}", str(tmp_path)) for a in argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("asfm: error:"), err
    assert words in err[0]


def test_sweep_tune_runs_the_metric_fit_for_both_methods(tmp_path, capsys):
    out = tmp_path / "tune"
    rc = main(["sweep", "--tune", "--candidates", "5", "--generations", "1", "--duration", "1",
               "--workers", "1", "--out", str(out), "--quiet"])
    assert rc == 0
    ctrl, apf = F.load_params(out / "apf" / "params.toml")
    assert apf is not None and (out / "asfm_pred" / "fitness_history.png").exists()
    ctrl2, apf2 = F.load_params(out / "asfm_pred" / "params.toml")
    assert apf2 is None and ctrl2.drone_person.k > 0
