"""Train, validation and test splits: what a fit reports and which demos each number saw.

The validation split drives early stopping and the choice among restarts; the test split is
held out from all of it, so its log-likelihood is not a maximum over epochs and restarts. The
pure held-out log-likelihood and the score the selection maximised (the dwell prior's
penalised one, where it differs) are stored under their own names.
"""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from spffo_jax import spffo
from spffo_jax.baselines import bc
from spffo_jax.data import DataError, synthetic
from spffo_jax.evaluation import summary as summary_lib
from spffo_jax.pipeline import methods


def _per_step_ll(cfg, result, ds, idx, index=0):
    batch = spffo.make_batch(ds, idx)
    ll = spffo.marginal_log_likelihood(cfg, result.member(index), result.normalizer, batch)
    return float(jnp.sum(ll) / jnp.sum(batch.mask))


def test_three_disjoint_splits_the_test_split_apart_from_the_validation_fraction():
    ds = synthetic.switching_linear(num_trajectories=20, horizon=10, num_modes=2, seed=0)
    train, val, test = ds.fit_splits(0.2, 0.25, seed=3)
    assert (len(train), len(val), len(test)) == (11, 4, 5)
    assert sorted(np.concatenate([train, val, test]).tolist()) == list(range(20))
    # The test split does not move with the validation fraction, nor the split with the call.
    assert np.array_equal(ds.fit_splits(0.4, 0.25, seed=3)[2], test)
    assert all(np.array_equal(a, b) for a, b in zip(ds.fit_splits(0.2, 0.25, seed=3), (train, val, test)))
    # No test split: the validation split is the two-way split's held-out part, as before.
    two = ds.split_indices(0.2, seed=3)
    none = ds.fit_splits(0.2, 0.0, seed=3)
    assert np.array_equal(none[0], two[0]) and np.array_equal(none[1], two[1]) and none[2].size == 0
    small = synthetic.switching_linear(num_trajectories=2, horizon=10, num_modes=2, seed=0)
    with pytest.raises(DataError, match="at least 3 trajectories"):
        small.fit_splits(0.2, 0.2, seed=0)


def test_config_has_a_validation_and_a_test_fraction():
    cfg = spffo.Config()
    assert cfg.validation_fraction == 0.2 and cfg.test_fraction == 0.2
    assert bc.Config().validation_fraction == 0.2 and bc.Config().test_fraction == 0.2
    for bad in (dict(validation_fraction=0.0), dict(test_fraction=-0.1), dict(validation_fraction=0.5, test_fraction=0.5)):
        with pytest.raises(ValueError, match="fraction"):
            spffo.Config(**bad)
    assert spffo.Config(test_fraction=0.0).test_fraction == 0.0  # no test split


@pytest.fixture(scope="module")
def dwell_fit():
    """A fit whose dwell prior penalises the selection score (D = 1000 steps: every posterior
    switches more often than that), two restarts per seed."""
    ds = synthetic.switching_linear(num_trajectories=20, horizon=30, num_modes=2, seed=1, min_length=20)
    cfg = spffo.Config(num_options=2, hidden_sizes=(8,), batch_size=4, max_epochs=6, eval_every=2, patience=None,
                       restarts=2, min_dwell=1000.0, init="random", decision_weight=None)  # the dwell penalty alone
    return ds, cfg, spffo.fit(ds, cfg, seeds=[0, 1], progress=False)


def test_the_held_out_likelihood_is_the_likelihood_and_the_selection_score_apart(dwell_fit):
    ds, cfg, result = dwell_fit
    for i in range(2):
        pure = _per_step_ll(cfg, result, ds, result.validation_indices, i)
        assert result.heldout_ll[i] == pytest.approx(pure, rel=1e-5)
        batch = spffo.make_batch(ds, result.validation_indices)
        score = float(spffo.heldout_score(cfg, result.member(i), result.normalizer, batch))
        assert result.selection_score[i] == pytest.approx(score, rel=1e-5)
        assert result.selection_score[i] < result.heldout_ll[i] - 1.0  # the penalty, not the likelihood
        assert result.restart_scores[i].max() == result.selection_score[i]
    s = summary_lib.fit_summary(methods.get("spffo"), result, ds)
    np.testing.assert_allclose(s["heldout_log_likelihood_per_step"]["per_seed"], result.heldout_ll, rtol=1e-6)
    np.testing.assert_allclose(s["selection_score"]["per_seed"], result.selection_score, rtol=1e-6)
    row = s["per_seed"][0]
    assert row["heldout_log_likelihood_per_step"] == pytest.approx(float(result.heldout_ll[0]))
    assert row["selection_score"] == pytest.approx(float(result.selection_score[0]))
    assert row["restart_selection_scores"] == pytest.approx([float(v) for v in result.restart_scores[0]])


def test_the_test_likelihood_is_on_demos_no_selection_saw(dwell_fit):
    ds, cfg, result = dwell_fit
    train, val, test = ds.fit_splits(cfg.validation_fraction, cfg.test_fraction, cfg.split_seed)
    assert np.array_equal(result.validation_indices, val) and np.array_equal(result.test_indices, test)
    assert len(test) == 4 and not set(test) & (set(val) | set(train))
    for i in range(2):
        assert result.test_ll[i] == pytest.approx(_per_step_ll(cfg, result, ds, test, i), rel=1e-5)
    s = summary_lib.fit_summary(methods.get("spffo"), result, ds)
    np.testing.assert_allclose(s["test_log_likelihood_per_step"]["per_seed"], result.test_ll, rtol=1e-6)
    assert s["splits"] == {"train": len(train), "validation": len(val), "test": len(test)}
    # Nothing of the fit depends on the test demos: other actions there (5 units off), the same fit.
    act = np.array(ds.act)
    act[test] += 5.0
    other = spffo.fit(dataclasses.replace(ds, act=act), cfg, seeds=[0, 1], progress=False)
    np.testing.assert_array_equal(other.best_epoch, result.best_epoch)
    np.testing.assert_array_equal(other.chosen_restart, result.chosen_restart)
    np.testing.assert_allclose(other.selection_score, result.selection_score, rtol=1e-6)
    assert np.all(other.test_ll < result.test_ll - 1.0)


def test_a_baseline_reports_the_same_three_numbers():
    ds = synthetic.markov_control(num_trajectories=20, horizon=20, seed=0)
    cfg = bc.Config(hidden_sizes=(8,), max_epochs=4, eval_every=2, patience=None, batch_size=4)
    result = bc.fit(ds, cfg, seeds=[0])
    np.testing.assert_allclose(result.selection_score, result.heldout_ll, rtol=1e-6)  # BC selects on the likelihood
    test = ds.subset(result.test_indices).to_jax()
    model = bc.GaussianPolicy(ds.act_dim, (8,))
    ll = float(bc.log_likelihood(model, result.member(0), result.normalizer, test) / jnp.sum(test.mask))
    assert result.test_ll[0] == pytest.approx(ll, rel=1e-5)
    s = summary_lib.fit_summary(methods.get("bc"), result, ds)
    assert s["test_log_likelihood_per_step"]["mean"] == pytest.approx(ll, rel=1e-5)


def test_without_a_test_split_there_is_no_test_likelihood():
    ds = synthetic.markov_control(num_trajectories=6, horizon=10, seed=0)
    cfg = bc.Config(hidden_sizes=(8,), max_epochs=2, eval_every=2, patience=None, batch_size=4, test_fraction=0.0)
    result = bc.fit(ds, cfg, seeds=[0])
    assert result.test_indices.size == 0 and np.isnan(result.test_ll).all()
    s = summary_lib.fit_summary(methods.get("bc"), result, ds)
    assert s["test_log_likelihood_per_step"] is None and s["per_seed"][0]["test_log_likelihood_per_step"] is None
