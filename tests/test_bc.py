"""BC baseline: maximum likelihood of a Markov Gaussian MLP; SPFFO with K=1 is the same model."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from spffo_jax import spffo
from spffo_jax.baselines import bc
from spffo_jax.data import synthetic


@pytest.fixture(scope="module")
def markov_ds():
    return synthetic.markov_control(num_trajectories=40, horizon=50, seed=0)


def test_spffo_with_one_option_has_exactly_the_bc_likelihood(markov_ds):
    # min_std None: the default std floor (0.3) is SPFFO's, BC's heads have none
    cfg = spffo.Config(restarts=1, num_options=1, hidden_sizes=(16,), min_usage=None, min_std=None)
    state = spffo.init_state(cfg, markov_ds, jax.random.PRNGKey(0))
    model = bc.GaussianPolicy(markov_ds.act_dim, (16,))
    bc_params = model.init(jax.random.PRNGKey(1), jnp.zeros((1, markov_ds.obs_dim)))
    # Put BC's network into SPFFO's low level; SPFFO's pi_H (one option) is the constant 1.
    params = {"params": {**state.params["params"], "low": bc_params["params"]["low"]}}
    batch = spffo.make_batch(markov_ds, np.arange(markov_ds.num_trajectories))
    ll_spffo = float(jnp.sum(spffo.marginal_log_likelihood(cfg, params, state.normalizer, batch)))
    ll_bc = float(bc.log_likelihood(model, bc_params, state.normalizer, batch))
    assert ll_spffo == pytest.approx(ll_bc, rel=1e-5)


def test_bc_learns_and_matches_spffo_k1(markov_ds):
    cfg = bc.Config(hidden_sizes=(32,), max_epochs=400, eval_every=20, patience=None, learning_rate=3e-3)
    res = bc.fit(markov_ds, cfg, seeds=[0, 1])
    untrained = bc.fit(markov_ds, bc.Config(hidden_sizes=(32,), max_epochs=1, eval_every=1, learning_rate=1e-9))
    assert np.all(res.test_ll > untrained.test_ll[0] + 1.0)  # it learned, by a wide margin
    k1 = spffo.fit(markov_ds, spffo.Config(restarts=1, num_options=1, hidden_sizes=(32,), max_epochs=400, eval_every=20,
                                           patience=None, learning_rate=3e-3, min_usage=None, min_std=None),
                   seeds=[0, 1],
                   progress=False)
    assert abs(float(np.mean(res.test_ll)) - float(np.mean(k1.test_ll))) < 0.15
    params, _, policy = bc.make_policy(res)
    test = markov_ds.subset(res.test_indices)
    act, _ = policy(params, (), jnp.asarray(test.obs[0, 0], jnp.float32), jax.random.PRNGKey(0))
    assert act.shape == (markov_ds.act_dim,) and np.all(np.isfinite(np.asarray(act)))


def test_bc_train_window_trains_on_pieces(markov_ds):
    cfg = bc.Config(hidden_sizes=(16,), max_epochs=6, eval_every=2, patience=None, batch_size=8)
    whole = bc.fit(markov_ds, cfg, seeds=[0])
    same = bc.fit(markov_ds, bc.Config(**{**cfg.__dict__, "train_window": markov_ds.horizon}), seeds=[0])
    short = bc.fit(markov_ds, bc.Config(**{**cfg.__dict__, "train_window": 10}), seeds=[0])
    first = [np.asarray(jax.tree.leaves(r.params)[0]) for r in (whole, same, short)]
    np.testing.assert_array_equal(first[0], first[1])  # pieces as long as the horizon: the same fit
    assert not np.allclose(first[0], first[2])  # five times the batches per epoch


def test_bc_nll_beta_trains_on_the_weighted_loss_and_scores_the_likelihood(markov_ds):
    """The validation score early stopping reads, and the test log-likelihood, stay the
    likelihood of the returned policy, whatever the training loss; a bad nll_beta is named."""
    from spffo_jax.spffo.models import Normalizer

    cfg = bc.Config(max_epochs=20, eval_every=10, patience=None, nll_beta=0.5)
    result = bc.fit(markov_ds, cfg, seeds=(0,))
    test = markov_ds.subset(result.test_indices).to_jax()
    model = bc.GaussianPolicy(markov_ds.act_dim, tuple(cfg.hidden_sizes))
    params = jax.tree.map(lambda x: x[0], result.params)
    assert isinstance(result.normalizer, Normalizer)
    per_step = bc.log_likelihood(model, params, result.normalizer, test) / jnp.sum(test.mask)
    np.testing.assert_allclose(float(per_step), float(result.test_ll[0]), rtol=1e-4)
    np.testing.assert_allclose(result.selection_score, result.heldout_ll, rtol=1e-5)
    with pytest.raises(ValueError, match="nll_beta"):
        bc.Config(nll_beta=2.0)
