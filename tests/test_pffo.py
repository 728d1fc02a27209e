"""PFFO (options with terminations): the (o, b) chain against brute force, and learning."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from spffo_jax import inference
from spffo_jax.baselines import bc, pffo
from spffo_jax.data import synthetic
from spffo_jax.evaluation.metrics import option_recovery


def _random_heads(key, T, K):
    k1, k2, k3 = jax.random.split(key, 3)
    log_pi_h = jax.nn.log_softmax(2 * jax.random.normal(k1, (T, K)), -1)
    logit = 2 * jax.random.normal(k2, (T, K))
    log_emit = -jnp.abs(3 * jax.random.normal(k3, (T, K)))
    return log_pi_h, jax.nn.log_sigmoid(logit), jax.nn.log_sigmoid(-logit), log_emit


def _brute_force(log_pi_h, log_beta, log_cont, log_emit):
    """Sum over every (o_0..o_{T-1}, b_1..b_{T-1}) of the generative model's probability."""
    lp, lb, lc, le = (np.asarray(x, np.float64) for x in (log_pi_h, log_beta, log_cont, log_emit))
    T, K = le.shape
    total, o_marg, b_marg = 0.0, np.zeros((T, K)), np.zeros(T)
    for opts in itertools.product(range(K), repeat=T):
        for bs in itertools.product((0, 1), repeat=T - 1):
            logp = lp[0, opts[0]] + le[0, opts[0]]
            ok = True
            for t in range(1, T):
                i, j, b = opts[t - 1], opts[t], bs[t - 1]
                if b == 0:
                    if j != i:
                        ok = False
                        break
                    logp += lc[t, i]
                else:
                    logp += lb[t, i] + lp[t, j]
                logp += le[t, j]
            if not ok:
                continue
            p = np.exp(logp)
            total += p
            for t in range(T):
                o_marg[t, opts[t]] += p
            for t in range(1, T):
                b_marg[t] += p * bs[t - 1]
    return np.log(total), o_marg / total, b_marg / total


@pytest.mark.parametrize("T,K", [pytest.param(4, 2, marks=pytest.mark.slow), (3, 3)])
def test_joint_chain_matches_brute_force(T, K):
    heads = _random_heads(jax.random.PRNGKey(T * 10 + K), T, K)
    chain = pffo.joint_chain(*heads)
    post = inference.forward_backward(chain.log_init, chain.log_trans, chain.log_emit, jnp.ones(T, bool))
    ll, o_marg, b_marg = _brute_force(*heads)
    np.testing.assert_allclose(float(post.log_likelihood), ll, rtol=1e-5)
    np.testing.assert_allclose(np.exp(np.asarray(pffo.option_marginals(post, K))), o_marg, atol=1e-5)
    # p(b_t = 1 | tau): the mass of the states z = K + o.
    p_b = np.exp(np.asarray(post.log_gamma))[:, K:].sum(-1)
    np.testing.assert_allclose(p_b[1:], b_marg[1:], atol=1e-5)
    par = inference.forward_backward_parallel(chain.log_init, chain.log_trans, chain.log_emit, jnp.ones(T, bool))
    np.testing.assert_allclose(np.asarray(par.log_gamma), np.asarray(post.log_gamma), atol=1e-4)


def test_expected_log_likelihood_is_finite_with_impossible_transitions():
    heads = _random_heads(jax.random.PRNGKey(0), 5, 2)
    chain = pffo.joint_chain(*heads)
    post = inference.forward_backward(chain.log_init, chain.log_trans, chain.log_emit, jnp.ones(5, bool))
    q, grad = jax.value_and_grad(lambda e: pffo.expected_log_likelihood(chain._replace(log_emit=e), post))(chain.log_emit)
    assert np.isfinite(float(q)) and np.all(np.isfinite(np.asarray(grad)))


@pytest.fixture(scope="module")
def switching():
    return synthetic.switching_linear(num_trajectories=120, horizon=60, num_modes=2, seed=1)


@pytest.fixture(scope="module")
def pffo_fit(switching):
    cfg = pffo.Config(num_options=2, hidden_sizes=(32,), max_epochs=300, eval_every=20, patience=None, learning_rate=3e-3)
    return pffo.fit(switching, cfg, seeds=[0])


def test_pffo_recovers_the_hidden_modes_and_beats_bc(switching, pffo_fit):
    test = switching.subset(pffo_fit.test_indices)
    rec = option_recovery(np.asarray(pffo.segment(pffo_fit, test)), test.mode, test.mask)
    assert rec["accuracy"] >= 0.85, rec
    markov = bc.fit(switching, bc.Config(hidden_sizes=(32,), max_epochs=300, eval_every=20, patience=None,
                                         learning_rate=3e-3))
    assert pffo_fit.test_ll[0] > markov.test_ll[0] + 0.3, (pffo_fit.test_ll, markov.test_ll)


def test_pffo_policy_keeps_its_option_until_it_terminates(pffo_fit, switching):
    params, init_carry, policy = pffo.make_policy(pffo_fit, sample=False)
    obs = jnp.asarray(switching.obs[0, 0], jnp.float32)
    act, carry = policy(params, init_carry(), obs, jax.random.PRNGKey(0))
    assert act.shape == (switching.act_dim,) and 0 <= int(carry.option) < 2


def test_pffo_nll_beta_weighs_q_only_and_scores_the_likelihood(switching, pffo_fit):
    """nll_beta changes the emissions Q weighs, not the chain's transitions; the validation score
    early stopping reads, and the test log-likelihood, stay the exact likelihood of the returned
    parameters; a bad value is named."""
    from spffo_jax.spffo.models import beta_weighted_log_prob

    params = jax.tree.map(lambda x: x[0], pffo_fit.params)
    batch = switching.subset(np.arange(4)).to_jax()
    exact = pffo.chains(pffo_fit.cfg, params, pffo_fit.normalizer, batch)
    weighted = pffo.chains(pffo_fit.cfg, params, pffo_fit.normalizer, batch, nll_beta=0.5)
    np.testing.assert_array_equal(np.asarray(exact.log_trans), np.asarray(weighted.log_trans))
    _, _, _, mean, log_std = pffo._model(pffo_fit.cfg, switching.act_dim).apply(params, pffo_fit.normalizer(batch.obs))
    by_hand = beta_weighted_log_prob(batch.act[..., None, :], mean, log_std, 0.5)
    np.testing.assert_allclose(np.asarray(weighted.log_emit), np.concatenate([by_hand, by_hand], -1), rtol=1e-5)
    assert not np.allclose(np.asarray(weighted.log_emit), np.asarray(exact.log_emit))

    cfg = pffo.Config(num_options=2, hidden_sizes=(32,), max_epochs=20, eval_every=10, patience=None, nll_beta=0.5)
    result = pffo.fit(switching, cfg, seeds=[0])
    test = switching.subset(result.test_indices).to_jax()
    chain = pffo.chains(cfg, jax.tree.map(lambda x: x[0], result.params), result.normalizer, test)
    ll = jax.vmap(inference.log_likelihood)(chain.log_init, chain.log_trans, chain.log_emit, test.mask)
    np.testing.assert_allclose(float(jnp.sum(ll) / jnp.sum(test.mask)), float(result.test_ll[0]), rtol=1e-4)
    with pytest.raises(ValueError, match="nll_beta"):
        pffo.Config(nll_beta=2.0)
