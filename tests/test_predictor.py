"""Human path predictors (daemon/model/predictor): fits, forecasts, batching, save/load."""

from __future__ import annotations

import json

import numpy as np
import pytest

from asfm.daemon.model.predictor import (
    ConstantVelocity,
    DifferentialRegression,
    DirectHeadingMLP,
    DirectHeadingRegression,
    load_predictor,
    save_predictor,
)


def ar_tracks(w, n_tracks=30, length=150, noise=0.01, seed=1):
    """Tracks whose differences follow the linear process Δ(t) = Σ w_i Δ(t−n+i) + w_bias + noise."""
    rng = np.random.default_rng(seed)
    n = len(w) - 1
    out = []
    for _ in range(n_tracks):
        d = list(rng.normal(0, 0.2, (n, 2)))
        for _ in range(length):
            d.append(sum(w[i] * d[-n + i] for i in range(n)) + w[n] + rng.normal(0, noise, 2))
        out.append(np.cumsum(np.array(d), axis=0))
    return out


def straight_tracks(n_tracks=20, length=40, seed=2):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_tracks):
        p0 = rng.uniform(-5, 5, 2)
        v = rng.uniform(0.05, 0.7) * np.array([np.cos(a := rng.uniform(0, 2 * np.pi)), np.sin(a)])
        out.append(p0 + np.arange(length)[:, None] * v)
    return out


def wiggly_tracks(n_tracks=40, length=60, seed=3):
    """Walkers with slowly turning heading and varying speed, plus some jitter."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_tracks):
        head = rng.uniform(0, 2 * np.pi) + np.cumsum(rng.normal(0, 0.08, length))
        speed = np.clip(0.5 + np.cumsum(rng.normal(0, 0.02, length)), 0.0, 1.0)
        d = speed[:, None] * np.stack([np.cos(head), np.sin(head)], axis=1)
        out.append(np.cumsum(d, axis=0) + rng.normal(0, 0.01, (length, 2)))
    return out


W_TRUE = np.array([0.05, -0.1, 0.15, 0.2, 0.6, 0.01])


@pytest.fixture(scope="module")
def fitted():
    tracks = wiggly_tracks()
    return {
        "cv": ConstantVelocity(),
        "dr": DifferentialRegression(solver="lstsq").fit(tracks),
        "dhr": DirectHeadingRegression(noise_aug_m=(0.0, 0.02), irls_iter=1).fit(tracks),
        "mlp": DirectHeadingMLP(
            noise_aug_m=(0.0, 0.02), irls_iter=1, mlp_hidden=8, mlp_epochs=3, mlp_ensemble=2
        ).fit(tracks),
    }


def test_least_squares_recovers_known_linear_process():
    m = DifferentialRegression(solver="lstsq").fit(ar_tracks(W_TRUE))
    np.testing.assert_allclose(m.coef_, W_TRUE, atol=0.01)
    assert m.coef_.shape == (6,)


def test_rmsprop_reaches_least_squares_cost():
    tracks = ar_tracks(W_TRUE, noise=0.05)
    ls = DifferentialRegression(solver="lstsq").fit(tracks)
    gd = DifferentialRegression(solver="rmsprop", random_state=0).fit(tracks)
    j_ls = ls.cost_history_[-1]
    assert abs(gd.cost_history_[-1] - j_ls) / j_ls < 1e-3
    assert gd.n_iter_ == len(gd.cost_history_) > 10
    # the curve of Fig 5.6: falls from the random start to the optimum
    assert gd.cost_history_[0] > 2 * gd.cost_history_[-1]
    assert np.isclose(gd.cost(tracks), gd.cost_history_[-1])


def test_rmsprop_is_reproducible_and_seeded():
    tracks = ar_tracks(W_TRUE, n_tracks=5)
    a = DifferentialRegression(random_state=3, max_iter=200).fit(tracks)
    b = DifferentialRegression(random_state=3, max_iter=200).fit(tracks)
    c = DifferentialRegression(random_state=4, max_iter=200).fit(tracks)
    np.testing.assert_array_equal(a.coef_, b.coef_)
    assert not np.array_equal(a.coef_, c.coef_)
    assert a.n_iter_ <= 200


def test_recursive_forecast_equals_explicit_recursion():
    m = DifferentialRegression(solver="lstsq").fit(ar_tracks(W_TRUE, n_tracks=5))
    h = np.cumsum(np.random.default_rng(0).normal(0, 0.3, (6, 2)), axis=0)
    d = list(np.diff(h, axis=0))
    p = h[-1].copy()
    expect = []
    for _ in range(10):
        nd = sum(m.coef_[i] * d[-5 + i] for i in range(5)) + m.coef_[5]
        d.append(nd)
        p = p + nd
        expect.append(p.copy())
    np.testing.assert_allclose(m.predict(h, 10), np.array(expect), atol=1e-12)


@pytest.mark.parametrize("solver", ["lstsq", "rmsprop"])
def test_straight_path_forecast_exactly_by_regression(solver):
    tracks = straight_tracks()
    m = DifferentialRegression(solver=solver, max_iter=50000, tol=1e-12).fit(tracks)
    h = np.array([1.0, 2.0]) + np.arange(6)[:, None] * np.array([0.3, -0.2])
    truth = h[-1] + np.arange(1, 11)[:, None] * np.array([0.3, -0.2])
    atol = 1e-9 if solver == "lstsq" else 2e-2
    np.testing.assert_allclose(m.predict(h, 10), truth, atol=atol)


def test_constant_velocity_is_exact_on_straight_path():
    h = np.array([[0.0, 0.0], [0.5, 0.1]])
    np.testing.assert_allclose(ConstantVelocity().predict(h, 3), [[1.0, 0.2], [1.5, 0.3], [2.0, 0.4]])


def test_direct_model_is_exact_on_straight_path_without_noise_augmentation():
    m = DirectHeadingRegression(noise_aug_m=(0.0,), irls_iter=0).fit(straight_tracks())
    v = np.array([-0.25, 0.4])
    h = np.array([3.0, -1.0]) + np.arange(8)[:, None] * v
    np.testing.assert_allclose(m.predict(h, 12), h[-1] + np.arange(1, 13)[:, None] * v, atol=1e-4)


def test_direct_model_beats_constant_velocity_on_jittery_walkers():
    rng = np.random.default_rng(9)
    train = [t + rng.normal(0, 0.03, t.shape) for t in wiggly_tracks(seed=5)]
    test = [t + rng.normal(0, 0.03, t.shape) for t in wiggly_tracks(seed=6)]
    m = DirectHeadingRegression(irls_iter=1).fit(train)
    win = np.concatenate([np.lib.stride_tricks.sliding_window_view(t, 20, axis=0) for t in test]).transpose(
        0, 2, 1
    )
    err = {}
    for name, model in (("cv", ConstantVelocity()), ("dhr", m)):
        p = model.predict(win[:, :8], 12)
        err[name] = np.linalg.norm(p - win[:, 8:], axis=-1).mean()
    assert err["dhr"] < 0.9 * err["cv"]


@pytest.mark.parametrize("key", ["cv", "dr", "dhr", "mlp"])
def test_batched_equals_loop_and_shapes(fitted, key):
    m = fitted[key]
    rng = np.random.default_rng(4)
    hist = np.cumsum(rng.normal(0, 0.3, (3, 4, 9, 2)), axis=-2)
    out = m.predict(hist, steps=7)
    assert out.shape == (3, 4, 7, 2)
    for i in range(3):
        for j in range(4):
            np.testing.assert_allclose(out[i, j], m.predict(hist[i, j], steps=7), atol=1e-12)
    # only the last n_history rows matter
    longer = np.concatenate([rng.normal(0, 9, (3, 4, 5, 2)), hist], axis=-2)
    np.testing.assert_allclose(m.predict(longer, steps=7), out, atol=1e-12)
    assert isinstance(m.name, str) and m.dt_s == 0.4


def test_forecasts_are_translation_and_rotation_equivariant(fitted):
    rng = np.random.default_rng(5)
    h = np.cumsum(rng.normal(0, 0.3, (8, 2)), axis=0)
    a = 0.7
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    shift = np.array([10.0, -3.0])
    for key in ("cv", "dhr", "mlp"):
        m = fitted[key]
        np.testing.assert_allclose(m.predict(h @ R.T + shift), m.predict(h) @ R.T + shift, atol=1e-9)


@pytest.mark.parametrize("key", ["dhr", "mlp"])
def test_direct_model_continues_at_constant_velocity_beyond_horizon(fitted, key):
    m = fitted[key]
    h = np.cumsum(np.random.default_rng(6).normal(0, 0.3, (8, 2)), axis=0)
    p = m.predict(h, steps=m.horizon + 5)
    np.testing.assert_allclose(p[: m.horizon], m.predict(h, steps=m.horizon))
    v = np.diff(p[m.horizon - 1 :], axis=0)
    np.testing.assert_allclose(v, np.repeat(v[:1], len(v), axis=0), atol=1e-12)


def test_bad_input_names_the_problem(fitted):
    with pytest.raises(ValueError, match="needs at least 6"):
        fitted["dr"].predict(np.zeros((5, 2)))
    with pytest.raises(ValueError, match=r"\(\.\.\., H, 2\)"):
        fitted["cv"].predict(np.zeros((5, 3)))
    with pytest.raises(ValueError, match="solver"):
        DifferentialRegression(solver="adam")
    with pytest.raises(RuntimeError, match="not fitted"):
        DifferentialRegression().predict(np.zeros((6, 2)))
    with pytest.raises(ValueError, match="positions needed"):
        DifferentialRegression().fit([np.zeros((3, 2))])


@pytest.mark.parametrize("key", ["cv", "dr", "dhr", "mlp"])
def test_save_load_round_trip(fitted, key, tmp_path):
    m = fitted[key]
    path = save_predictor(m, tmp_path / "p.json", trained_on={"what": "synthetic"})
    back = load_predictor(path)
    assert type(back) is type(m) and back.dt_s == m.dt_s and back.n_history == m.n_history
    assert back.trained_on_ == {"what": "synthetic"}
    h = np.cumsum(np.random.default_rng(7).normal(0, 0.3, (8, 2)), axis=0)
    np.testing.assert_allclose(back.predict(h, 10), m.predict(h, 10), atol=1e-12)


def circling_tracks(n_tracks, length=40, seed=0):
    """Walkers on circles: constant speed, a constant turn rate per walker (±0.25 rad/step).
    Each walker's next step is its last one turned by its own rate, which is linear in the
    past differences only for one rate at a time: a single linear model has to compromise."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_tracks):
        rate, speed, head = rng.uniform(-0.25, 0.25), rng.uniform(0.2, 0.6), rng.uniform(0, 2 * np.pi)
        ang = head + rate * np.arange(length)
        d = speed * np.stack([np.cos(ang), np.sin(ang)], axis=1)
        out.append(np.cumsum(d, axis=0) + rng.uniform(-5, 5, 2))
    return out


def test_residual_mlp_learns_what_the_linear_part_cannot():
    train = circling_tracks(150, seed=1)
    test = np.concatenate(
        [np.lib.stride_tricks.sliding_window_view(t, 20, axis=0) for t in circling_tracks(40, seed=2)]
    ).transpose(0, 2, 1)
    m = DirectHeadingMLP(noise_aug_m=(0.0,), irls_iter=0, mlp_hidden=32, mlp_epochs=40, mlp_ensemble=1).fit(
        train
    )
    lin = m.linear_part()
    # the linear part is exactly the model fitted without the MLP
    alone = DirectHeadingRegression(noise_aug_m=(0.0,), irls_iter=0).fit(train)
    np.testing.assert_allclose(lin.coef_, alone.coef_)
    err = {}
    for name, model in (("lin", lin), ("mlp", m)):
        err[name] = np.linalg.norm(model.predict(test[:, :8], 12) - test[:, 8:], axis=-1).mean()
    assert err["mlp"] < 0.8 * err["lin"]  # 0.68-0.72 over seeds 0-2
    # the training loss fell
    assert m.mlp_loss_.shape == (40,) and m.mlp_loss_[-1] < 0.7 * m.mlp_loss_[0]


def test_mlp_ensemble_is_one_wider_net_averaging_its_members():
    tracks = wiggly_tracks(n_tracks=10, length=30)
    kw = {"noise_aug_m": (0.0,), "irls_iter": 0, "mlp_hidden": 4, "mlp_epochs": 2}
    ens = DirectHeadingMLP(mlp_ensemble=3, **kw).fit(tracks)
    assert ens.mlp_W1_.shape == (14, 12) and ens.mlp_W2_.shape == (12, 24)
    h = np.cumsum(np.random.default_rng(8).normal(0, 0.3, (8, 2)), axis=0)
    lin = ens.linear_part().predict(h, 12)
    res = []
    for i in range(3):
        member = DirectHeadingMLP(mlp_ensemble=1, **kw)
        member.coef_ = ens.coef_
        member.mlp_mean_, member.mlp_scale_ = ens.mlp_mean_, ens.mlp_scale_
        member.mlp_W1_ = ens.mlp_W1_[:, 4 * i : 4 * i + 4]
        member.mlp_b1_ = ens.mlp_b1_[4 * i : 4 * i + 4]
        member.mlp_W2_ = 3 * ens.mlp_W2_[4 * i : 4 * i + 4]
        member.mlp_b2_ = ens.mlp_b2_
        res.append(member.predict(h, 12) - lin)
    np.testing.assert_allclose(ens.predict(h, 12) - lin, np.mean(res, axis=0), atol=1e-12)
    # members differ (different random starts)
    assert not np.allclose(res[0], res[1])


def test_mlp_settings_are_checked():
    with pytest.raises(ValueError, match="mlp_hidden"):
        DirectHeadingMLP(mlp_hidden=0)
    with pytest.raises(ValueError, match="mlp_lr"):
        DirectHeadingMLP(mlp_lr=-1.0)
    with pytest.raises(RuntimeError, match="not fitted"):
        DirectHeadingMLP().predict(np.zeros((8, 2)))


def test_bad_predictor_file_names_the_key(fitted, tmp_path):
    path = save_predictor(fitted["dr"], tmp_path / "p.json")
    doc = json.loads(path.read_text())
    del doc["weights"]["coef"]
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="weights.coef"):
        load_predictor(path)
    doc = json.loads(save_predictor(fitted["dhr"], tmp_path / "q.json").read_text())
    doc["weights"]["coef"] = doc["weights"]["coef"][:3]
    (tmp_path / "q.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="weights.coef"):
        load_predictor(tmp_path / "q.json")
    doc = json.loads(save_predictor(fitted["mlp"], tmp_path / "m.json").read_text())
    doc["weights"]["mlp_W2"] = doc["weights"]["mlp_W2"][:-1]
    (tmp_path / "m.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="weights.mlp_W2"):
        load_predictor(tmp_path / "m.json")
    doc = json.loads(save_predictor(fitted["mlp"], tmp_path / "m.json").read_text())
    del doc["weights"]["mlp_scale"]
    (tmp_path / "m.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="weights.mlp_scale"):
        load_predictor(tmp_path / "m.json")
    (tmp_path / "r.json").write_text(
        json.dumps({"format": "asfm-predictor", "version": 1, "model": "Kalman"})
    )
    with pytest.raises(ValueError, match="'model'"):
        load_predictor(tmp_path / "r.json")
    (tmp_path / "s.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_predictor(tmp_path / "s.json")
    with pytest.raises(ValueError, match="cannot read"):
        load_predictor(tmp_path / "missing.json")


def test_shipped_default_loads_and_records_its_training():
    m = load_predictor()
    assert m.dt_s == pytest.approx(0.4)
    assert m.n_history >= 2
    assert m.trained_on_["files"], "the weights file must say what it was trained on"
    v = np.array([1.2, 0.0]) * m.dt_s  # a person walking east at 1.2 m/s
    h = np.arange(m.n_history)[:, None] * v
    p = m.predict(h, steps=10)
    assert p.shape == (10, 2)
    # keeps walking east, roughly at the observed speed
    assert np.all(np.diff(p[:, 0]) > 0.5 * v[0])
    assert np.all(np.abs(p[:, 1]) < 0.05)
