"""asfm fit, small and fast: parameters recovered from a synthetic recording, the CSV export read
like the MCAP, the A–d degeneracy, the metric fit's race (common experiments, early stopping, the
same results on a Dask cluster, d fixed from the body geometry) and, at a tiny budget, the
parameter file it writes that the daemon config and the sweep load, and one-line errors for bad
input."""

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
    # Pedestrians who barely step aside (the drone–person set): the drone meets them close enough
    # for its drone–person forces to show. Attentive ones keep away, and A runs to its bound.
    from asfm.sim.scenario import load_scenario

    scn = load_scenario("sweep").with_drone_reaction("weak")
    [path] = F.simulate_recordings(out, params, scenario=scn, density=0.21, experiments=1, duration_s=40.0,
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
    assert len(rows) == 1 + 1 + 5  # header, the reference, the race's candidates
    table = (out / "fit_table.md").read_text()
    assert "Decision: **" in table and "Table 6.1 per_per_luber" in table and "start (as given)" in table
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
    (["fit", "--recordings", "{tmp}/junk.mcap", "--popsize", "3"], "--popsize must be ≥ 5"),
    (["fit", "--metric", "--popsize", "0"], "--popsize must be ≥ 1"),
    (["fit", "--metric", "--free", "k,A,d"], "d is not fitted"),
    (["fit", "--metric", "--free", "A,gamma"], "A and gamma are one strength"),
    (["fit", "--metric", "--dask", "tcp://a:1", "--scheduler", "tcp://b:2"], "two schedulers"),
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
    rc = main(["sweep", "--tune", "--candidates", "2", "--generations", "1", "--experiments", "3",
               "--duration", "6", "--workers", "1", "--out", str(out), "--quiet"])
    assert rc == 0
    ctrl, apf = F.load_params(out / "apf" / "params.toml")
    assert apf is not None and (out / "asfm_pred" / "fitness_history.png").exists()
    ctrl2, apf2 = F.load_params(out / "asfm_pred" / "params.toml")
    assert apf2 is None and ctrl2.drone_person.k > 0


# -- the metric fit's race ----------------------------------------------------------------------


def _tuning(experiments=8, stages=2, densities=(0.07, 0.21), duration_s=7.0):
    from asfm.sim.scenario import load_scenario

    return F.TuningSet.make([load_scenario("sweep")], densities, experiments, stages, duration_s)


def test_every_candidate_flies_the_same_experiments():
    """Common random numbers: the same seeds in the same batches for every candidate, and the
    experiment itself (the crowd, the human) the same draw whatever the candidate flies."""
    from asfm.sim import sweep as sw
    from asfm.sim.world import World

    tuning = _tuning()
    ev = F.MetricEvaluator(F.METRIC_FREE, tuning)
    a = F.Evaluation({"k": 2.0, "A": 1.0, "B": 0.3, "lam": 0.5}, "a")
    b = F.Evaluation({"k": 8.0, "A": 12.0, "B": 1.1, "lam": 0.9}, "b")
    (ca, _), (cb, _) = ev.params(a), ev.params(b)
    assert ca != cb
    seen = set()
    for stage in (1, 2):
        sa, sb = (tuning.block_specs("asfm_pred", c, None, stage) for c in (ca, cb))
        assert [(s.scenario, s.density, s.seeds, s.duration_s, s.dt_s, s.vehicle, s.metric) for s in sa] == \
            [(s.scenario, s.density, s.seeds, s.duration_s, s.dt_s, s.vehicle, s.metric) for s in sb]
        assert {s.controller for s in sa} == {ca} and {s.controller for s in sb} == {cb}
        seeds = {x for s in sa for x in s.seeds}
        assert not seeds & seen and min(seeds) >= sw.TUNING_SEED_BASE  # new each block, not the sweep's
        seen |= seeds
    held = {x for s in tuning.held_out_specs("asfm_pred", ca, None, 4) for x in s.seeds}
    assert len(seen) == tuning.n(2) and not held & seen
    # The pedestrians and the human ignore the drone here, so whatever two candidates fly, they meet
    # the very same people and human on one seed; the drones differ.
    from asfm.sim.crowd import CrowdParams

    spec = tuning.block_specs("asfm_pred", ca, None, 1)[0]
    scn = spec.scenario.with_density(spec.density)
    blind = CrowdParams.for_reaction("oblivious", human_drone=None)
    worlds = [World(scn, 2, seeds=spec.seeds[:2], dt_s=spec.dt_s, controller_params=c, crowd_params=blind)
              for c in (ca, cb)]
    for _ in range(40):
        for w in worlds:
            w.step()
    assert np.array_equal(worlds[0].ped_pos, worlds[1].ped_pos)
    assert np.array_equal(worlds[0].human_pos, worlds[1].human_pos)
    assert not np.allclose(worlds[0].drone_pos, worlds[1].drone_pos)
    # A candidate's results are its own: flown alone or beside another, first or second, the same.
    a2, b2 = F.Evaluation(dict(a.values), "a again"), F.Evaluation(dict(b.values), "b again")
    ev.fly([a, b], 2)
    ev.fly([b2], 1)
    ev.fly([a2, b2], 2)
    assert a.n == b.n == tuning.n(2) == len(tuning.experiments(2))
    for x, y in ((a, a2), (b, b2)):
        assert np.array_equal(x.rho, y.rho) and np.array_equal(x.breaches, y.breaches)


class _Synthetic:
    """An executor whose 'flights' are a formula: ρ of an experiment = the candidate's quality
    (by its A) + a draw of the seed (common to every candidate) + a small draw of its own."""

    QUALITY = {1.0: 0.50, 2.0: 0.52, 3.0: 0.515, 4.0: 0.30}  # A -> mean ρ
    BREACHES = {5.0: 3}  # A -> breaches per experiment (else 1)

    def map(self, fn, specs):
        out = []
        for s in specs:
            A = round(s.controller.drone_person.A, 6)
            rows = []
            for seed in s.seeds:
                common = np.random.default_rng(seed).normal(0.0, 0.1)
                own = np.random.default_rng([seed, int(A * 1000)]).normal(0.0, 0.02)
                rows.append({"performance": self.QUALITY.get(A, 0.5) + common + own,
                             "floor_breaches": self.BREACHES.get(A, 1), "geofence_exits": 0})
            out.append(rows)
        return out


def _synthetic_race(points, keep=1.0):
    from asfm.sim.fit.metric import CONTACT_D_M

    tuning = _tuning(experiments=128, stages=4, densities=(0.1,))  # stages of 16 … 128; not flown
    start = SocialParams(k=5.0, A=1.0, B=0.5, d=CONTACT_D_M, lam=0.5)
    base = dataclasses.replace(ControllerParams(), drone_person=start)
    ev = F.MetricEvaluator(("A",), tuning, base=base, executor=_Synthetic())
    res = F.race(ev, popsize=len(points), generations=1, keep=keep,
                 init_points=[(label, {"A": A}) for label, A in points])
    return ev, {c.label: c for c in res.evaluations}, res


def test_early_stopping_drops_the_clearly_worse_and_keeps_the_better():
    ev, c, res = _synthetic_race([("better", 2.0), ("a bit worse", 3.0), ("far worse", 4.0),
                                  ("more breaches", 5.0)])
    N = ev.tuning.n(4)
    first = ev.tuning.n(1)
    assert c["far worse"].dropped.startswith("stage 1 ") and "ρ below" in c["far worse"].dropped
    assert c["far worse"].n == first  # stopped after the first block: flew nothing more
    assert c["more breaches"].dropped.startswith("stage 1 ") and "breaches above the budget" in \
        c["more breaches"].dropped
    assert c["better"].dropped == "" and c["better"].n == N and res.winner is c["better"]
    assert ev.reference.n == N and ev.reference.dropped == ""
    # 0.005 below the better one is not clearly worse on fewer experiments: it flies every stage
    assert c["a bit worse"].n == N and c["a bit worse"].dropped[:7] in ("", "stage 4")
    # ... and stopping early chose what flying every candidate on every experiment chooses
    full = [F.Evaluation({"A": A}, str(A)) for A in (2.0, 3.0, 4.0, 5.0)]
    ev.fly(full, 4)
    assert min(full, key=lambda e: ev.fitness(e, N)).values == res.winner.values
    assert res.experiments < ev.experiments_flown - res.experiments  # the race flew less than the brute force


def test_halving_bounds_the_race():
    """Eight candidates alike: half of them go on after each stage but the last."""
    ev, c, res = _synthetic_race([(f"#{i}", 1.0 + 0.001 * i) for i in range(8)], keep=0.5)
    flown = [sum(e.n >= ev.tuning.n(r) for e in res.evaluations) for r in (1, 2, 3, 4)]
    assert flown == [8, 4, 2, 1] and sum("halving" in e.dropped for e in res.evaluations) == 7
    assert res.experiments == F.max_experiments(ev.tuning, 8, 1)


def test_d_is_fixed_from_the_body_geometry():
    """A and d are one parameter: every metric-fit candidate flies d = the body-contact distance,
    the start point enters with A moved so that its force is the same at every distance."""
    from asfm.sim.verdict import CONTACT_M

    assert F.CONTACT_D_M == CONTACT_M == 0.3
    ev = F.MetricEvaluator(F.METRIC_FREE, _tuning())
    ref_ctrl, _ = ev.params(ev.reference)
    assert ref_ctrl == ControllerParams()  # the reference flies the start exactly as given
    start = F.Evaluation(ev.start_values(), "start")
    ctrl, _ = ev.params(start)
    p, q = ctrl.drone_person, DRONE_PERSON
    assert p.d == CONTACT_M != q.d and (p.k, p.B, p.lam) == (q.k, q.B, q.lam)
    r = np.linspace(0.2, 3.0, 50)
    assert np.allclose(p.A * np.exp((p.d - r) / p.B), q.A * np.exp((q.d - r) / q.B), rtol=1e-9, atol=0)
    other = F.Evaluation({"k": 3.0, "A": 4.0, "B": 0.4, "lam": 0.2}, "x")
    assert ev.params(other)[0].drone_person == SocialParams(k=3.0, A=4.0, B=0.4, d=CONTACT_M, lam=0.2)
    with pytest.raises(F.FitError, match="d is not fitted"):
        F.MetricEvaluator(("A", "d"), _tuning())


@pytest.mark.slow
def test_metric_fit_on_a_dask_cluster_gives_the_same_results(tmp_path):
    pytest.importorskip("distributed")
    args = ["fit", "--metric", "--popsize", "3", "--generations", "2", "--experiments", "2", "--stages", "2",
            "--duration", "6", "--densities", "0.07", "--held-out", "1", "--quiet"]
    assert main([*args, "--workers", "1", "--out", str(tmp_path / "local")]) == 0
    assert main([*args, "--dask", "--workers", "2", "--out", str(tmp_path / "dask")]) == 0
    for name in ("evaluations.csv", "history.csv", "fit_table.csv"):
        assert (tmp_path / "dask" / name).read_text() == (tmp_path / "local" / name).read_text(), name
    rows = (tmp_path / "local" / "evaluations.csv").read_text().splitlines()
    assert len(rows) == 1 + 1 + 4 + 3  # header, the reference, the start and 3 presets, 3 new
