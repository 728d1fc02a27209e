"""Specifications of the option-chain inference: brute force on tiny problems, invariants, numerics."""

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from spffo_jax import inference

jax.config.update("jax_enable_x64", False)

FB = jax.jit(inference.forward_backward)
FB_PAR = jax.jit(inference.forward_backward_parallel)
FB_BLOCKED = jax.jit(functools.partial(inference.forward_backward_parallel, block_size=3))
VIT = jax.jit(inference.viterbi)
LL = jax.jit(inference.log_likelihood)


def random_chain(rng, num_steps, num_options, emit_scale=5.0, length=None):
    log_init = np.log(rng.dirichlet(np.ones(num_options)))
    log_trans = np.log(rng.dirichlet(np.ones(num_options), size=(num_steps, num_options)))
    log_emit = emit_scale * rng.standard_normal((num_steps, num_options))
    length = num_steps if length is None else length
    mask = np.arange(num_steps) < length
    return log_init.astype(np.float32), log_trans.astype(np.float32), log_emit.astype(np.float32), mask


def brute_force(log_init, log_trans, log_emit, mask):
    """Enumerate every option sequence of the L valid steps (float64)."""
    length = int(mask.sum())
    num_options = log_init.shape[0]
    paths = np.array(list(itertools.product(range(num_options), repeat=length)))
    scores = log_init[paths[:, 0]] + log_emit[0, paths[:, 0]]
    for t in range(1, length):
        scores = scores + log_trans[t, paths[:, t - 1], paths[:, t]] + log_emit[t, paths[:, t]]
    scores = scores.astype(np.float64)
    log_z = np.logaddexp.reduce(scores)
    probs = np.exp(scores - log_z)
    gamma = np.zeros((length, num_options))
    xi = np.zeros((length, num_options, num_options))
    for p, path in zip(probs, paths):
        gamma[np.arange(length), path] += p
        for t in range(1, length):
            xi[t, path[t - 1], path[t]] += p
    return gamma, xi, log_z, paths[np.argmax(scores)]


CASES = [(k, t, scale, seed) for seed, (k, t, scale) in enumerate(itertools.product([1, 2, 3], [1, 2, 4, 6], [1.0, 30.0]))]


@pytest.mark.parametrize("num_options,num_steps,scale,seed", CASES)
def test_forward_backward_and_viterbi_match_brute_force(num_options, num_steps, scale, seed):
    rng = np.random.default_rng(seed)
    length = int(rng.integers(1, num_steps + 1))
    args = random_chain(rng, num_steps, num_options, emit_scale=scale, length=length)
    gamma, xi, log_z, best = brute_force(*args)
    for fb in (FB, FB_PAR, FB_BLOCKED):
        post = fb(*map(jnp.asarray, args))
        got_gamma = np.exp(np.asarray(post.log_gamma))
        got_xi = np.exp(np.asarray(post.log_xi))
        np.testing.assert_allclose(got_gamma[:length], gamma, atol=1e-5)
        np.testing.assert_allclose(got_xi[1:length], xi[1:], atol=1e-5)
        np.testing.assert_allclose(float(post.log_likelihood), log_z, rtol=1e-5, atol=1e-4)
        # Padding and the unused row 0 of xi hold no mass.
        assert np.all(got_gamma[length:] == 0) and np.all(got_xi[0] == 0) and np.all(got_xi[length:] == 0)
    np.testing.assert_allclose(float(LL(*args)), log_z, rtol=1e-5, atol=1e-4)
    path = np.asarray(VIT(*args))
    np.testing.assert_array_equal(path[:length], best)
    assert np.all(path[length:] == -1)


def test_padding_changes_nothing_on_valid_steps():
    rng = np.random.default_rng(7)
    log_init, log_trans, log_emit, _ = random_chain(rng, 12, 3)
    short = (log_init, log_trans[:8], log_emit[:8], np.ones(8, bool))
    # Garbage (huge, -inf) in the padded steps must not leak into the valid ones.
    trans_pad = log_trans.copy()
    trans_pad[8:] = -1e4
    emit_pad = log_emit.copy()
    emit_pad[8:, 0] = -np.inf
    emit_pad[8:, 1] = 1e4
    padded = (log_init, trans_pad, emit_pad, np.arange(12) < 8)
    for fb in (FB, FB_PAR, FB_BLOCKED):
        a, b = fb(*short), fb(*padded)
        np.testing.assert_allclose(np.asarray(b.log_gamma[:8]), np.asarray(a.log_gamma), atol=1e-5)
        np.testing.assert_allclose(np.exp(np.asarray(b.log_xi[:8])), np.exp(np.asarray(a.log_xi)), atol=1e-6)
        np.testing.assert_allclose(float(b.log_likelihood), float(a.log_likelihood), rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(VIT(*padded))[:8], np.asarray(VIT(*short)))


def test_gradient_of_log_likelihood_is_the_posterior():
    """d log p / d log_emit = gamma, d log p / d log_trans = xi, d log p / d log_init = gamma_0."""
    rng = np.random.default_rng(3)
    args = random_chain(rng, 9, 3, length=7)
    post = FB(*args)
    g_init, g_trans, g_emit = jax.grad(inference.log_likelihood, argnums=(0, 1, 2))(*args)
    np.testing.assert_allclose(np.asarray(g_emit), np.exp(np.asarray(post.log_gamma)), atol=1e-5)
    np.testing.assert_allclose(np.asarray(g_trans), np.exp(np.asarray(post.log_xi)), atol=1e-5)
    np.testing.assert_allclose(np.asarray(g_init), np.exp(np.asarray(post.log_gamma[0])), atol=1e-5)


def test_structural_zeros_in_transitions_are_allowed():
    """-inf transitions (as PFFO's (option, termination) chain has) give no NaN."""
    rng = np.random.default_rng(11)
    log_init, log_trans, log_emit, mask = random_chain(rng, 6, 3)
    log_trans[:, 0, 2] = -np.inf
    log_trans[:, 2, 0] = -np.inf
    gamma, xi, log_z, best = brute_force(log_init, log_trans, log_emit, mask)
    for fb in (FB, FB_PAR, FB_BLOCKED):
        post = fb(log_init, log_trans, log_emit, mask)
        assert np.all(np.isfinite(np.asarray(post.log_gamma)) | (np.asarray(post.log_gamma) == -np.inf))
        np.testing.assert_allclose(np.exp(np.asarray(post.log_gamma)), gamma, atol=1e-5)
        np.testing.assert_allclose(np.exp(np.asarray(post.log_xi))[1:], xi[1:], atol=1e-5)
    np.testing.assert_array_equal(np.asarray(VIT(log_init, log_trans, log_emit, mask)), best)


def test_vmap_over_a_batch_of_trajectories_with_different_lengths():
    rng = np.random.default_rng(5)
    batch = [random_chain(rng, 6, 2, length=L) for L in (1, 3, 6)]
    stacked = [np.stack(x) for x in zip(*batch)]
    posts = jax.vmap(inference.forward_backward)(*stacked)
    for n, args in enumerate(batch):
        gamma, _, log_z, _ = brute_force(*args)
        L = int(args[3].sum())
        np.testing.assert_allclose(np.exp(np.asarray(posts.log_gamma[n, :L])), gamma, atol=1e-5)
        np.testing.assert_allclose(float(posts.log_likelihood[n]), log_z, rtol=1e-5)


def test_shape_errors_name_the_argument():
    log_init, log_trans, log_emit, mask = random_chain(np.random.default_rng(0), 5, 3)
    with pytest.raises(ValueError, match="log_trans"):
        inference.forward_backward(log_init, log_trans[:, :2], log_emit, mask)
    with pytest.raises(ValueError, match="mask"):
        inference.forward_backward_parallel(log_init, log_trans, log_emit, mask[:4])
    with pytest.raises(ValueError, match="one trajectory"):
        inference.viterbi(log_init, log_trans, log_emit[None], mask)
    with pytest.raises(ValueError, match="block_size"):
        inference.forward_backward_parallel(log_init, log_trans, log_emit, mask, block_size=0)


def long_chain(num_steps, num_options, seed):
    """A long, sharply informative chain: per-step log-emissions of magnitude ~50."""
    key = jax.random.PRNGKey(seed)
    k1, k2, k3 = jax.random.split(key, 3)
    log_init = jax.nn.log_softmax(jax.random.normal(k1, (num_options,)))
    log_trans = jax.nn.log_softmax(3.0 * jax.random.normal(k2, (num_steps, num_options, num_options)), axis=-1)
    log_emit = -50.0 * jax.random.uniform(k3, (num_steps, num_options))
    return log_init, log_trans, log_emit, jnp.ones(num_steps, bool)


FB_BLOCKED_32 = jax.jit(functools.partial(inference.forward_backward_parallel, block_size=32))


@pytest.mark.parametrize("fb,num_options", [(FB, 64), (FB_PAR, 8), (FB_BLOCKED_32, 8)])
def test_numerically_robust_at_twenty_thousand_steps(fb, num_options):
    args = long_chain(20_000, num_options, seed=num_options)
    post = fb(*args)
    gamma = np.exp(np.asarray(post.log_gamma, np.float64))
    xi = np.exp(np.asarray(post.log_xi, np.float64))
    assert np.all(np.isfinite(np.asarray(post.log_gamma)) | (np.asarray(post.log_gamma) == -np.inf))
    assert np.isfinite(float(post.log_likelihood))
    np.testing.assert_allclose(gamma.sum(-1), 1.0, atol=1e-3)
    np.testing.assert_allclose(xi[1:].sum((-2, -1)), 1.0, atol=1e-3)
    # xi's marginals are the gammas: the two halves of the pass agree.
    np.testing.assert_allclose(xi[1:].sum(-2), gamma[1:], atol=1e-3)
    np.testing.assert_allclose(xi[1:].sum(-1), gamma[:-1], atol=1e-3)
    ref_gamma, ref_log_lik = numpy_forward_backward(*args[:3])
    np.testing.assert_allclose(gamma, ref_gamma, atol=1e-3)
    np.testing.assert_allclose(float(post.log_likelihood), ref_log_lik, rtol=1e-5)


def numpy_forward_backward(log_init, log_trans, log_emit):
    """A plain float64 log-space forward-backward: the reference for long chains. -> (gamma, log p)."""
    from scipy.special import logsumexp

    log_init, log_trans, log_emit = (np.asarray(a, np.float64) for a in (log_init, log_trans, log_emit))
    num_steps, num_options = log_emit.shape
    alpha, beta = np.zeros((num_steps, num_options)), np.zeros((num_steps, num_options))
    alpha[0] = log_init + log_emit[0]
    log_lik = logsumexp(alpha[0])
    alpha[0] -= log_lik
    for t in range(1, num_steps):
        x = logsumexp(alpha[t - 1][:, None] + log_trans[t], axis=0) + log_emit[t]
        c = logsumexp(x)
        alpha[t], log_lik = x - c, log_lik + c
    for t in range(num_steps - 1, 0, -1):
        x = logsumexp(log_trans[t] + (log_emit[t] + beta[t])[None, :], axis=1)
        beta[t - 1] = x - logsumexp(x)
    g = alpha + beta
    return np.exp(g - logsumexp(g, axis=1, keepdims=True)), log_lik


def test_parallel_agrees_with_sequential_on_a_long_batch():
    keys = range(4)
    chains = [long_chain(3000, 4, seed=s) for s in keys]
    stacked = [jnp.stack(x) for x in zip(*chains)]
    lengths = jnp.array([3000, 2500, 1, 1777])
    stacked[3] = jnp.arange(3000)[None, :] < lengths[:, None]
    seq = jax.jit(jax.vmap(inference.forward_backward))(*stacked)
    par = jax.jit(jax.vmap(inference.forward_backward_parallel))(*stacked)
    np.testing.assert_allclose(np.exp(np.asarray(par.log_gamma)), np.exp(np.asarray(seq.log_gamma)), atol=1e-4)
    np.testing.assert_allclose(np.exp(np.asarray(par.log_xi)), np.exp(np.asarray(seq.log_xi)), atol=1e-4)
    np.testing.assert_allclose(np.asarray(par.log_likelihood), np.asarray(seq.log_likelihood), rtol=1e-5)


@pytest.mark.parametrize("num_options", [3, 8, 12])
def test_both_forms_of_the_log_semiring_product(num_options):
    """K <= 8 takes the unrolled elementwise product, larger K the reduction: both exact."""
    args = long_chain(300, num_options, seed=num_options)
    seq, par = FB(*args), FB_PAR(*args)
    np.testing.assert_allclose(np.exp(np.asarray(par.log_gamma)), np.exp(np.asarray(seq.log_gamma)), atol=1e-5)
    np.testing.assert_allclose(np.exp(np.asarray(par.log_xi)), np.exp(np.asarray(seq.log_xi)), atol=1e-5)
    np.testing.assert_allclose(float(par.log_likelihood), float(seq.log_likelihood), rtol=1e-6)
    a = jax.random.normal(jax.random.PRNGKey(0), (2, num_options, num_options)) * 30
    b = jax.random.normal(jax.random.PRNGKey(1), (2, num_options, num_options)) * 30
    ref = np.logaddexp.reduce(np.asarray(a, np.float64)[:, :, :, None] + np.asarray(b, np.float64)[:, None, :, :], axis=2)
    np.testing.assert_allclose(np.asarray(inference._log_matmul(a, b)), ref, rtol=1e-6)
