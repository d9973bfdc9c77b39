"""Active learning: queries inside the box, away from the data, diverse; the pool variant; bad options."""
from __future__ import annotations

import numpy as np
import pytest

from trust_monitor import STLModel, propose_queries, rank_candidates
from trust_monitor.bench.flights import sample_raw_features
from trust_monitor.features import feature_box
from trust_monitor.levels import boundary_distance
from trust_monitor.operators import easy_operator

LOW, HIGH = feature_box()


@pytest.fixture(scope="module")
def fitted():
    rng = np.random.default_rng(0)
    psi = sample_raw_features(40, rng)
    levels = easy_operator().rate(psi, rng)
    fast = dict(epochs_levels=150)
    return psi, {"paper": STLModel("paper", seed=0, **fast).fit_levels(psi, levels),
                 "kcenter": STLModel("improved", seed=0, **fast).fit_levels(psi, levels)}


def scaled(x):
    return (x - LOW) / (HIGH - LOW)


@pytest.mark.parametrize("strategy", ["paper", "kcenter"])
def test_queries_inside_box_new_and_diverse(strategy, fitted):
    psi, models = fitted
    q = propose_queries(models[strategy], psi, LOW, HIGH, 20, seed=1, strategy=strategy)
    assert q.shape == (20, 3)
    assert np.all((q >= LOW) & (q <= HIGH))
    to_data = np.linalg.norm(scaled(q)[:, None] - scaled(psi)[None], axis=-1).min(axis=1)
    assert to_data.min() > 1e-3  # none repeats a labelled point
    pairwise = np.linalg.norm(scaled(q)[:, None] - scaled(q)[None], axis=-1)
    assert pairwise[~np.eye(20, dtype=bool)].min() > 1e-3  # no query twice
    assert not np.array_equal(q, propose_queries(models[strategy], psi, LOW, HIGH, 20, seed=2,
                                                 strategy=strategy))


def test_kcenter_covers_the_box_better_than_the_data(fitted):
    psi, models = fitted
    q = propose_queries(models["kcenter"], psi, LOW, HIGH, 20, seed=1)
    probe = np.random.default_rng(9).uniform(LOW, HIGH, (2000, 3))

    def coverage_gap(points):  # mean distance from a random box point to the nearest point
        return np.linalg.norm(scaled(probe)[:, None] - scaled(points)[None], axis=-1).min(axis=1).mean()

    assert coverage_gap(np.vstack([psi, q])) < 0.8 * coverage_gap(psi)


def test_least_confidence_prefers_boundaries(fitted):
    psi, models = fitted
    m = models["paper"]
    q = propose_queries(m, psi, LOW, HIGH, 20, seed=1, strategy="paper", lam=0.0)
    random_box = np.random.default_rng(3).uniform(LOW, HIGH, (2000, 3))
    assert boundary_distance(m.predict(q)).mean() < 0.2 * boundary_distance(m.predict(random_box)).mean()
    # the literal reading (distance to the level values) picks the most confident points instead
    literal = propose_queries(m, psi, LOW, HIGH, 20, seed=1, strategy="paper", lam=0.0, targets="levels")
    assert boundary_distance(m.predict(literal)).mean() > boundary_distance(m.predict(random_box)).mean()


def test_pool_ranking(fitted):
    psi, models = fitted
    pool = np.vstack([psi[:5], sample_raw_features(30, np.random.default_rng(4))])
    for strategy, m in models.items():
        idx = rank_candidates(m, pool, psi, 10, strategy=strategy)
        assert len(idx) == len(set(idx.tolist())) == 10 and idx.min() >= 0 and idx.max() < len(pool)
        assert len(rank_candidates(m, pool[:4], psi, 10, strategy=strategy)) == 4
        assert len(rank_candidates(m, pool, np.zeros((0, 3)), 3, strategy=strategy)) == 3
    # k-center never asks first about a window that is already labelled
    assert rank_candidates(models["kcenter"], pool, psi, 1)[0] >= 5


def test_bad_options_are_refused(fitted):
    psi, models = fitted
    m = models["kcenter"]
    with pytest.raises(ValueError, match="strategy"):
        rank_candidates(m, psi, psi, 3, strategy="random")
    with pytest.raises(ValueError, match="targets"):
        rank_candidates(m, psi, psi, 3, strategy="paper", targets="middle")
    with pytest.raises(ValueError, match="keep"):
        rank_candidates(m, psi, psi, 3, keep=0.0)
    with pytest.raises(ValueError, match="labelled must have shape"):
        rank_candidates(m, psi, psi[:30, :2], 3)  # 30 rows of 2 would reshape into 20 of 3 unnoticed
    assert len(rank_candidates(m, psi, [], 3)) == 3
    with pytest.raises(ValueError, match="low < high"):
        propose_queries(m, psi, HIGH, LOW, 3)
