"""ETH/UCY loading, the Social-GAN window rule, metrics, and the evaluation on real data."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from asfm.cli.main import main
from asfm.daemon.model.predictor import ConstantVelocity, load_predictor
from asfm.sim import prediction as pr

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "ethucy"
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"ETH/UCY data not found at {DATA}")


def write_rows(path: Path, rows) -> Path:
    path.write_text("".join(f"{f * 10:.1f}\t{p:.1f}\t{x:.3f}\t{y:.3f}\n" for f, p, x, y in rows))
    return path


def presence_rows(spans: dict[int, range]):
    """Rows for pedestrians present over the given frame ranges, walking east at 0.5 m/step."""
    rows = [(f, p, 0.5 * f, float(p)) for p, span in spans.items() for f in span]
    return sorted(rows)


@pytest.fixture
def handmade(tmp_path):
    # frames 0..24: A everywhere, B in 0..21, C in 4..24, D only in 10..12.
    # 20-frame windows start at 0..5; A and B are both full at starts 0-2, A and C at 4-5,
    # and at start 3 only A is full: a single-pedestrian window, excluded.
    spans = {1: range(0, 25), 2: range(0, 22), 3: range(4, 25), 4: range(10, 13)}
    return write_rows(tmp_path / "hand.txt", presence_rows(spans))


def test_window_counts_and_single_pedestrian_rule(handmade):
    rec = pr.read_recording(handmade)
    assert rec.positions.shape == (25, 4, 2)
    assert len(pr.extract_windows(rec, 20)) == 10
    assert len(pr.extract_windows(rec, 20, min_peds=1)) == 11  # the single-pedestrian window at start 3
    assert len(pr.extract_windows(rec, 26)) == 0
    w = pr.extract_windows(rec, 20)
    # first window: pedestrian 1 from frame 0, x = 0.5 * frame, y = its id
    np.testing.assert_allclose(w[0, :, 0], 0.5 * np.arange(20))
    np.testing.assert_allclose(w[0, :, 1], 1.0)


def test_frame_gaps_follow_the_distinct_frame_axis(tmp_path):
    # frame numbers jump from 40 to 100 (as in biwi_eth): still consecutive time steps
    rows = [(f, p, 0.1 * f, p) for p in (1, 2) for f in [0, 1, 2, 3, 4, 10, 11]]
    rec = pr.read_recording(write_rows(tmp_path / "gap.txt", sorted(rows)))
    assert len(pr.extract_windows(rec, 7)) == 2


def test_tracks_split_where_a_pedestrian_is_missing(tmp_path):
    rows = [(f, 1, f, 0.0) for f in [0, 1, 2, 5, 6, 7, 8]] + [(f, 2, f, 1.0) for f in range(9)]
    rec = pr.read_recording(write_rows(tmp_path / "t.txt", sorted(rows)))
    lengths = sorted(len(t) for t in pr.recording_tracks(rec))
    assert lengths == [3, 4, 9]


def test_constant_velocity_scores_zero_on_straight_walk(handmade):
    rows = pr.evaluate_file(handmade, ConstantVelocity())
    assert rows[0]["model"] == "constant velocity" and rows[0]["n_windows"] == 10
    for r in rows[:1]:
        assert r["ade_m"] == pytest.approx(0.0, abs=1e-12)
        assert r["fde_m"] == pytest.approx(0.0, abs=1e-12)


def test_metrics():
    truth = np.zeros((2, 3, 2))
    pred = truth.copy()
    pred[0, :, 0] = [3.0, 0.0, 6.0]  # errors 3, 0, 6
    pred[1, -1, 1] = 4.0  # errors 0, 0, 4
    ade, fde = pr.ade_fde(pred, truth)
    assert ade == pytest.approx(13 / 6)
    assert fde == pytest.approx(5.0)
    assert pr.rmse(pred, truth) == pytest.approx(np.sqrt((9 + 36 + 16) / 6))


def test_bad_files_are_named(tmp_path):
    (tmp_path / "three.txt").write_text("0 1 2.0\n")
    with pytest.raises(ValueError, match="three.txt.*4 columns"):
        pr.read_recording(tmp_path / "three.txt")
    (tmp_path / "dup.txt").write_text("0 1 2 3\n0 1 2 4\n")
    with pytest.raises(ValueError, match="twice in the same frame"):
        pr.read_recording(tmp_path / "dup.txt")
    with pytest.raises(ValueError, match="no .*txt files"):
        pr.split_files(tmp_path, "eth", "train")


def test_cli_eval_single_file(handmade, capsys, tmp_path):
    out = tmp_path / "rows.json"
    assert main(["predict", "eval", "--data", str(handmade), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "10 windows" in text and "constant velocity" in text
    rows = json.loads(out.read_text())
    assert {r["model"] for r in rows} == {"constant velocity", load_predictor().name}


def test_cli_train_writes_a_loadable_default(tmp_path, capsys):
    rng = np.random.default_rng(0)
    for scene in ("a", "b"):
        for split in ("train", "val", "test"):
            d = tmp_path / "data" / scene / split
            d.mkdir(parents=True)
            rows = []
            for p in range(6):
                v = rng.uniform(0.2, 0.6) * np.array([np.cos(a := rng.uniform(0, 6.3)), np.sin(a)])
                rows += [(f, p, *(np.array([p, 0.0]) + f * v + rng.normal(0, 0.01, 2))) for f in range(40)]
            write_rows(d / f"{scene}_{split}.txt", sorted(rows))
    out = tmp_path / "p.json"
    assert main(["predict", "train", "--data", str(tmp_path / "data"), "--out", str(out)]) == 0
    m = load_predictor(out)
    assert m.dt_s == pytest.approx(0.4)
    assert sorted(m.trained_on_["files"]) == ["a_train.txt", "b_train.txt"]
    h = np.arange(m.n_history)[:, None] * np.array([0.4, 0.0])
    assert m.predict(h, 12)[-1, 0] > h[-1, 0] + 3.0


def test_cli_eval_missing_data_is_a_clear_error(tmp_path, capsys):
    assert main(["predict", "eval", "--data", str(tmp_path / "nope")]) == 2
    assert "no such file or folder" in capsys.readouterr().err


@needs_data
@pytest.mark.data
def test_constant_velocity_on_real_test_splits_matches_the_published_protocol():
    """The five-scene average of constant velocity is ≈ 0.52 / 1.14 m with this protocol
    (issue 5); a wrong window rule moves it (min_peds=1 or 16-frame windows give other values)."""
    res = []
    for scene in pr.SCENES:
        w = pr.load_split(DATA, scene, "test", 20).windows
        res.append(pr.ade_fde(ConstantVelocity().predict(w[:, :8], 12), w[:, 8:]))
    ade, fde = np.mean(res, axis=0)
    assert ade == pytest.approx(0.52, abs=0.005)
    assert fde == pytest.approx(1.14, abs=0.005)


@needs_data
@pytest.mark.data
def test_real_data_evaluation_on_one_scene(tmp_path):
    # every 8th training window for the improved model keeps the test fast
    ev = pr.evaluate_ethucy(DATA, scenes=["hotel"], protocols=(pr.STANDARD,), train_every=8)
    models, scenes, cell = ev.table("standard", "test")
    assert scenes == ["hotel", "average"]
    cv = cell[("constant velocity", "hotel")]
    gd = cell[("regression (RMSprop)", "hotel")]
    ls = cell[("regression (least squares)", "hotel")]
    lin = cell[("direct heading regression", "hotel")]
    im = cell[(pr.IMPROVED, "hotel")]
    assert cv["n_windows"] == im["n_windows"] == lin["n_windows"] > 500
    # gradient descent lands on the least-squares fit
    assert gd["ade_m"] == pytest.approx(ls["ade_m"], rel=0.02)
    # on the jittery hand-annotated hotel tracks the improved model beats constant velocity clearly
    assert im["ade_m"] < 0.95 * cv["ade_m"] and im["fde_m"] < 0.95 * cv["fde_m"]
    assert lin["ade_m"] < 0.95 * cv["ade_m"] and lin["fde_m"] < 0.95 * cv["fde_m"]
    pr.plot_cost_history(ev, tmp_path / "cost.png")
    pr.plot_examples(ev, tmp_path / "ex.png")
    assert (tmp_path / "cost.png").stat().st_size > 1000 and (tmp_path / "ex.png").stat().st_size > 1000
    assert "| direct heading regression |" in pr.format_table(ev)
    assert f"| {pr.IMPROVED} |" in pr.format_table(ev)
