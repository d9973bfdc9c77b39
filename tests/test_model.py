"""STL model: levels, shapes and ranges, the two losses by hand, the λ anchor, persistence, bad input."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from trust_monitor import STLModel
from trust_monitor.bench.flights import sample_raw_features
from trust_monitor.features import feature_box
from trust_monitor.levels import LEVELS, boundary_distance, key_to_level, level_index, nearest_level
from trust_monitor.model import EnsembleMLP, _level_loss, _preference_loss
from trust_monitor.operators import easy_operator

FAST = dict(epochs_levels=150, epochs_preferences=100)


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    op = easy_operator()
    psi = sample_raw_features(100, rng)
    return op, psi, op.rate(psi, rng), sample_raw_features(500, rng)


def test_levels_helpers():
    assert nearest_level(np.array([-0.9, -0.3, 0.2, 0.26, 0.8, 1.0])).tolist() == [-1, -0.5, 0, 0.5, 1, 1]
    assert boundary_distance(np.array([0.25, 0.0, 1.0, -0.6])).tolist() == pytest.approx([0, 0.25, 0.25, 0.15])
    assert [key_to_level(k) for k in range(1, 6)] == LEVELS.tolist()
    with pytest.raises(ValueError):
        key_to_level(6)
    with pytest.raises(ValueError, match="not a trust level"):
        level_index(np.array([0.5, 0.7]))


@pytest.mark.parametrize("method", ["paper", "improved"])
def test_shapes_ranges_and_learning(method, data):
    op, psi, levels, test = data
    m = STLModel(method, seed=1, **FAST).fit_levels(psi, levels)
    pred, lvl, unc = m.predict(test), m.predict_level(test), m.uncertainty(test)
    assert pred.shape == lvl.shape == unc.shape == (500,)
    assert np.all(np.abs(pred) <= 1) and set(np.unique(lvl)) <= set(LEVELS) and np.all(unc >= 0)
    assert (unc.max() == 0) == (m.config.ensemble == 1)
    both = m.predict_with_uncertainty(test)
    assert np.array_equal(both[0], pred) and np.array_equal(both[1], unc)
    assert np.mean(lvl == op.bayes_level(test)) > 0.75  # a near-noiseless rater is learnt well


def test_level_loss_by_hand():
    f = torch.tensor([[0.5, -0.5], [1.0, 0.0]])  # two members, two samples
    y = torch.tensor([1.0, 0.0])
    w = torch.tensor([[1.0, 1.0], [2.0, 0.0]])  # member 2 sees sample 1 twice, sample 2 never
    # member 1: (0.25 + 0.25) / 2; member 2: (2 * 0) / 2
    assert float(_level_loss(f, y, w)) == pytest.approx(0.25)


def test_preference_loss_by_hand():
    net = EnsembleMLP(3, (4,), 1, 2.0, torch.Generator().manual_seed(0))  # β = 2
    fp, fq = torch.tensor([[0.5, 0.0]]), torch.tensor([[-0.5, 0.0]])
    target, w = torch.tensor([1.0, 0.0]), torch.ones(1, 2)
    # pair 1: p preferred, logit 2 * 1 -> -log σ(2); pair 2: logit 0 -> log 2
    expect = (np.log1p(np.exp(-2.0)) + np.log(2.0)) / 2
    assert float(_preference_loss(net, None, None, target, w, fp, fq).detach()) == pytest.approx(expect, rel=1e-6)


def test_anchor_keeps_task_a_when_strong_and_lets_go_when_weak(data):
    _, psi, levels, test = data
    p, q = psi[:40], psi[40:80]
    task_a = STLModel("paper", seed=2, **FAST).fit_levels(psi, levels)
    before = task_a.predict(test)
    prefer_lower = task_a.predict(p) < task_a.predict(q)  # preferences that contradict task a
    moved = {}
    for lam in (0.0, 100.0):
        m = STLModel("paper", seed=2, lam=lam, **FAST).fit_levels(psi, levels)
        assert np.allclose(m.predict(test), before)  # same seed, same task-a model
        m.fit_preferences(p, q, prefer_lower)
        moved[lam] = np.abs(m.predict(test) - before).mean()
    assert moved[100.0] < 0.05 < moved[0.0]
    assert moved[100.0] < moved[0.0] / 4


def test_learned_temperature_sharpens_consistent_preferences(data):
    op, psi, levels, _ = data
    p, q = psi[:50], psi[50:]
    m = STLModel("paper", seed=3, temperature="learned", **FAST).fit_levels(psi, levels)
    assert m.beta == pytest.approx(1.0)
    m.fit_preferences(p, q, op.bayes_prefer(p, q))
    assert m.beta > 1.5
    prob = m.prefer_probability(p, q)
    assert np.mean((prob > 0.5) == op.bayes_prefer(p, q)) > 0.85


def test_joint_preferences_use_the_ratings(data):
    op, psi, levels, test = data
    m = STLModel("improved", seed=4, preferences="joint", **FAST).fit_levels(psi, levels)
    m.fit_preferences(psi[:50], psi[50:], op.bayes_prefer(psi[:50], psi[50:]))
    assert np.mean(m.predict_level(test) == op.bayes_level(test)) > 0.7


def test_save_load_round_trip(tmp_path, data):
    _, psi, levels, test = data
    m = STLModel("improved", seed=5, **FAST).fit_levels(psi, levels)
    m.fit_preferences(psi[:30], psi[30:60], np.arange(30) % 2 == 0)
    m.save(tmp_path / "m.pt")
    back = STLModel.load(tmp_path / "m.pt")
    assert back.features == m.features and back.config == m.config and back.method == "improved"
    assert np.array_equal(back.predict(test), m.predict(test))
    assert np.array_equal(back.uncertainty(test), m.uncertainty(test))
    assert back.version == m.version != "unfitted"
    # the loaded model trains on exactly as the original would, joint training (which needs the
    # stored ratings) too
    joint = STLModel("improved", seed=6, preferences="joint", **FAST).fit_levels(psi[:20], levels[:20])
    joint.save(tmp_path / "joint.pt")
    more = (psi[:5], psi[5:10], np.ones(5, bool))
    for original, loaded in ((m, back), (joint, STLModel.load(tmp_path / "joint.pt"))):
        original.fit_preferences(*more)
        loaded.fit_preferences(*more)
        assert np.array_equal(loaded.predict(test), original.predict(test))
    (tmp_path / "bad.pt").write_bytes(b"not a model")
    with pytest.raises(ValueError, match="cannot read an STL model"):
        STLModel.load(tmp_path / "bad.pt")


def test_bad_input_is_refused(data):
    _, psi, levels, _ = data
    with pytest.raises(ValueError, match="method"):
        STLModel("best")
    with pytest.raises(ValueError, match="scaling"):
        STLModel(scaling="minmax")
    with pytest.raises(ValueError, match=r"unknown feature\(s\) \['battery'\]"):
        STLModel(features=("avg_speed", "battery"))
    m = STLModel(seed=0, **FAST)
    with pytest.raises(RuntimeError, match="fit_levels first"):
        m.fit_preferences(psi[:2], psi[2:4], [True, False])
    with pytest.raises(RuntimeError, match="not fitted"):
        m.predict(psi)
    with pytest.raises(ValueError, match="not a trust level"):
        m.fit_levels(psi, np.full(len(psi), 0.3))
    with pytest.raises(ValueError, match="as many levels"):
        m.fit_levels(psi, levels[:-1])
    m.fit_levels(psi, levels)
    with pytest.raises(ValueError, match="shape"):
        m.predict(psi[:, :2])
    with pytest.raises(ValueError, match="NaN"):
        m.predict(np.where(np.eye(3, dtype=bool), np.nan, 1.0))
    with pytest.raises(ValueError, match="do not match"):
        m.predict(psi, feature_names=("formation_error", "avg_speed", "heading_variance"))
    assert m.predict(psi[:3], feature_names=m.features).shape == (3,)
    low, high = feature_box(m.features)
    assert np.all(np.abs(m.predict(np.stack([low, high]))) <= 1)
