"""Specifications of the option-chain inference: brute force on tiny problems, invariants, numerics."""

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from spffo_jax import inference
from spffo_jax.inference import chain, parallel

jax.config.update("jax_enable_x64", False)

FB = jax.jit(inference.forward_backward)
FB_LOG = jax.jit(inference.forward_backward_log)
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
    for fb in (FB, FB_LOG, FB_PAR, FB_BLOCKED):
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
    for fb in (FB, FB_LOG, FB_PAR, FB_BLOCKED):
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
    for fb in (FB, FB_LOG, FB_PAR, FB_BLOCKED):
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


@pytest.mark.parametrize("fb,num_options", [(FB, 64), pytest.param(FB_PAR, 8, marks=pytest.mark.slow),
                                             pytest.param(FB_BLOCKED_32, 8, marks=pytest.mark.slow)])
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


def _np_lse(x, axis):
    peak = np.max(x, axis=axis)
    safe = np.where(np.isfinite(peak), peak, 0.0)
    with np.errstate(divide="ignore"):
        return np.log(np.sum(np.exp(x - np.expand_dims(safe, axis)), axis=axis)) + safe


def numpy_forward_backward(log_init, log_trans, log_emit):
    """A plain float64 log-space forward-backward: the reference for long chains. -> (gamma, log p)."""
    log_init, log_trans, log_emit = (np.asarray(a, np.float64) for a in (log_init, log_trans, log_emit))
    num_steps, num_options = log_emit.shape
    alpha, beta = np.zeros((num_steps, num_options)), np.zeros((num_steps, num_options))
    alpha[0] = log_init + log_emit[0]
    log_lik = _np_lse(alpha[0], 0)
    alpha[0] -= log_lik
    for t in range(1, num_steps):
        x = _np_lse(alpha[t - 1][:, None] + log_trans[t], 0) + log_emit[t]
        c = _np_lse(x, 0)
        alpha[t], log_lik = x - c, log_lik + c
    for t in range(num_steps - 1, 0, -1):
        x = _np_lse(log_trans[t] + (log_emit[t] + beta[t])[None, :], 1)
        beta[t - 1] = x - _np_lse(x, 0)
    g = alpha + beta
    return np.exp(g - _np_lse(g, 1)[:, None]), log_lik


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


@pytest.mark.parametrize("num_options", [3, pytest.param(8, marks=pytest.mark.slow), 12])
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
    np.testing.assert_allclose(np.asarray(parallel._log_matmul(a, b)), ref, rtol=1e-6)


# --------------------------------------------------------------------------- the scaled sequential pass


def _underflowing_chain(num_steps=6):
    """Emissions of magnitude ~100 where, at every step, the option with the best emission is
    unreachable: the options that can be reached lie 110-120 nats under the step's maximum, so
    exp(log_emit - max_k log_emit) is exactly 0 on them in float32 (PFFO-style structural zeros)."""
    rng = np.random.default_rng(21)
    num_options = 3
    log_init = np.array([np.log(0.6), np.log(0.4), -np.inf])  # option 2 never starts ...
    log_trans = np.log(rng.dirichlet(np.ones(2), size=(num_steps, 2)))
    log_trans = np.pad(log_trans, ((0, 0), (0, 1), (0, 1)), constant_values=-np.inf)  # ... nor is entered
    log_trans[:, 2, 2] = 0.0
    log_emit = np.stack([-110.0 - 10.0 * rng.random(num_steps), -110.0 - 10.0 * rng.random(num_steps), np.zeros(num_steps)], 1)
    mask = np.ones(num_steps, bool)
    return (log_init.astype(np.float32), log_trans.astype(np.float32), log_emit.astype(np.float32), mask), num_options


def test_scaled_pass_keeps_reachable_options_whose_emissions_underflow():
    args, _ = _underflowing_chain()
    log_init, log_trans, log_emit, mask = args
    # The case is real: scaling by the emissions' maximum alone (as dynamax's filter does) leaves
    # an all-zero message at step 1, whatever the transitions.
    emit_scaled = np.exp(log_emit - log_emit.max(-1, keepdims=True))
    assert np.all(np.exp(log_init) * emit_scaled[0] == 0)
    gamma, xi, log_z, best = brute_force(*args)
    # float32 spacing at 115 is 8e-6: that much of each log-emission is rounding already.
    for fb in (FB, FB_LOG, FB_PAR):
        post = fb(*args)
        assert np.all(~np.isnan(np.asarray(post.log_gamma))) and np.all(~np.isnan(np.asarray(post.log_xi)))
        np.testing.assert_allclose(np.exp(np.asarray(post.log_gamma)), gamma, atol=3e-5)
        np.testing.assert_allclose(np.exp(np.asarray(post.log_xi))[1:], xi[1:], atol=3e-5)
        np.testing.assert_allclose(float(post.log_likelihood), log_z, rtol=1e-6)
        assert np.all(np.asarray(post.log_gamma)[:, 2] == -np.inf)  # structural zeros stay exact
    np.testing.assert_allclose(float(LL(*args)), log_z, rtol=1e-6)


def test_impossible_observation_gives_minus_infinity_not_nan():
    """A step whose every option has zero likelihood: log p = -inf, and no NaN anywhere."""
    rng = np.random.default_rng(4)
    log_init, log_trans, log_emit, mask = random_chain(rng, 6, 3)  # shapes compiled above already
    log_emit[4] = -np.inf
    for fb in (FB, FB_LOG, FB_PAR, FB_BLOCKED):
        post = fb(log_init, log_trans, log_emit, mask)
        assert float(post.log_likelihood) == -np.inf
        assert not np.any(np.isnan(np.asarray(post.log_gamma))) and not np.any(np.isnan(np.asarray(post.log_xi)))
    assert float(LL(log_init, log_trans, log_emit, mask)) == -np.inf


def _posterior_summary(fb, log_init, log_trans, log_emit, mask, weights):
    """A scalar of the posterior, as the option-usage constraint differentiates one."""
    post = fb(log_init, log_trans, log_emit, mask)
    return jnp.sum(weights[0] * jnp.exp(post.log_gamma)) + jnp.sum(weights[1] * jnp.exp(post.log_xi))


def test_gradients_through_the_scaled_pass_match_the_log_space_pass():
    rng = np.random.default_rng(9)
    log_init, log_trans, log_emit, mask = random_chain(rng, 10, 3, emit_scale=5.0, length=8)
    log_trans[:, 0, 2] = -np.inf  # structural zeros: their derivatives must be 0, not NaN
    weights = (rng.standard_normal((10, 3)), rng.standard_normal((10, 3, 3)))
    grads = {
        fb: jax.jit(jax.grad(functools.partial(_posterior_summary, fb), argnums=(0, 1, 2)))(
            log_init, log_trans, log_emit, mask, weights)
        for fb in (inference.forward_backward, inference.forward_backward_log)
    }
    for got, ref in zip(grads[inference.forward_backward], grads[inference.forward_backward_log]):
        assert np.all(np.isfinite(np.asarray(got)))
        np.testing.assert_allclose(np.asarray(got), np.asarray(ref), atol=2e-5)


def test_scaled_pass_over_a_long_horizon_with_large_emissions():
    """5000 steps, log-emissions spread over 100 nats per step: float32 against float64."""
    log_init, log_trans, _, mask = long_chain(5000, 6, seed=2)
    log_emit = -100.0 * jax.random.uniform(jax.random.PRNGKey(7), (5000, 6))
    post = FB(log_init, log_trans, log_emit, mask)
    ref_gamma, ref_log_lik = numpy_forward_backward(log_init, log_trans, log_emit)
    np.testing.assert_allclose(np.exp(np.asarray(post.log_gamma, np.float64)), ref_gamma, atol=1e-4)
    np.testing.assert_allclose(float(post.log_likelihood), ref_log_lik, rtol=1e-5)


def test_scaled_pass_gives_finite_log_posteriors_where_they_underflow():
    """3000 steps, K = 8, log-emissions of scale 50: many posteriors fall under float32's range.
    Their logs stay finite, as the log-space pass's do (an entropy's 0 * -inf is NaN), and the
    posteriors agree with it; log p(tau) is unchanged."""
    args = tuple(map(jnp.asarray, random_chain(np.random.default_rng(0), 3000, 8, emit_scale=50.0)))
    post, ref = FB(*args), FB_LOG(*args)
    log_gamma, log_xi = np.asarray(post.log_gamma), np.asarray(post.log_xi)
    assert np.isfinite(log_gamma).all() and np.isfinite(log_xi[1:]).all()
    gamma = np.exp(log_gamma)
    assert np.isfinite(np.sum(gamma * log_gamma))  # the entropy of the posterior
    np.testing.assert_allclose(gamma, np.exp(np.asarray(ref.log_gamma)), atol=1e-5)
    np.testing.assert_allclose(np.exp(log_xi), np.exp(np.asarray(ref.log_xi)), atol=1e-5)
    np.testing.assert_allclose(float(post.log_likelihood), float(ref.log_likelihood), rtol=1e-6)


# --------------------------------------------------------------------------- choice and large K


@pytest.mark.parametrize("backend,num_options,horizon,parallel", [
    ("cpu", 2, 1000, False),
    ("cpu", 4, 100_000, False),
    ("gpu", 2, 1000, True),
    ("gpu", 4, 10_000, True),
    ("gpu", 16, 1000, True),
    ("gpu", 17, 1000, False),
    ("gpu", 100, 10_000, False),
    ("gpu", 4, 1, False),
    ("tpu", 8, 500, True),
])
def test_choose_smoother(backend, num_options, horizon, parallel):
    chosen = inference.choose_smoother(num_options, horizon, backend=backend)
    assert chosen is (inference.forward_backward_parallel if parallel else inference.forward_backward)


def _jaxpr_shapes(jaxpr):
    """Every array shape in a jaxpr, its sub-jaxprs (scan bodies, associative-scan levels) included."""
    for eqn in jaxpr.eqns:
        for var in eqn.outvars:
            yield tuple(getattr(var.aval, "shape", ()))
        for sub in jax.core.jaxprs_in_params(eqn.params):
            yield from _jaxpr_shapes(sub)


def _large_k_chain(num_steps, num_options, seed=0):
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(seed), 3)
    log_init = jax.nn.log_softmax(jax.random.normal(k1, (num_options,)))
    log_trans = jax.nn.log_softmax(2.0 * jax.random.normal(k2, (num_steps, num_options, num_options)), axis=-1)
    log_emit = 100.0 * jax.random.normal(k3, (num_steps, num_options))  # log-likelihoods of scale 100
    return log_init, log_trans, log_emit, jnp.ones(num_steps, bool)


def test_parallel_pass_at_large_k_needs_no_cubic_array():
    """K = 100, T = 2000: nothing of T K^3 elements (8 GB in float32) is traced; the largest
    array is a few [T, K, K]."""
    num_steps, num_options = 2000, 100
    spec = [((num_options,), jnp.float32), ((num_steps, num_options, num_options), jnp.float32),
            ((num_steps, num_options), jnp.float32), ((num_steps,), bool)]
    jaxpr = jax.make_jaxpr(inference.forward_backward_parallel)(*(jax.ShapeDtypeStruct(*s) for s in spec))
    largest = max(int(np.prod(shape)) for shape in _jaxpr_shapes(jaxpr.jaxpr))
    assert largest <= 2 * num_steps * num_options**2, largest


def test_parallel_pass_at_large_k_agrees_with_the_sequential_pass():
    """The matrix-product form of the log-semiring product (K > 8) on log-likelihoods of scale 100,
    at the shapes compiled for the test above; K = 100 runs in the slow cousin below (compiling
    the parallel pass takes 10-20 s on 2 cores whatever the size)."""
    args = _large_k_chain(300, 12, seed=1)
    par, seq = FB_PAR(*args), FB(*args)
    assert np.isfinite(float(par.log_likelihood))
    np.testing.assert_allclose(np.exp(np.asarray(par.log_gamma)), np.exp(np.asarray(seq.log_gamma)), atol=1e-4)
    np.testing.assert_allclose(np.exp(np.asarray(par.log_xi)), np.exp(np.asarray(seq.log_xi)), atol=1e-4)
    np.testing.assert_allclose(float(par.log_likelihood), float(seq.log_likelihood), rtol=1e-5)


@pytest.mark.parametrize("num_options", [3, 20])
def test_scaled_pass_normalises_gamma_with_either_form_of_the_option_sum(num_options):
    """chain._option_sum writes the sum over options out term by term up to 16 options and calls
    jnp.sum above: both forms are the sum, and the scaled pass, padded, agrees with the log-space
    one through each (K = 20 is the jnp.sum branch)."""
    x = jax.random.uniform(jax.random.PRNGKey(3), (5, 7, num_options))
    np.testing.assert_allclose(np.asarray(chain._option_sum(x)), np.asarray(x).sum(-1, keepdims=True), rtol=1e-6)
    log_init, log_trans, log_emit, _ = _large_k_chain(40, num_options, seed=2)
    mask = jnp.arange(40) < 33
    seq, ref = FB(log_init, log_trans, log_emit, mask), FB_LOG(log_init, log_trans, log_emit, mask)
    np.testing.assert_allclose(np.exp(np.asarray(seq.log_gamma)), np.exp(np.asarray(ref.log_gamma)), atol=1e-5)
    np.testing.assert_allclose(np.exp(np.asarray(seq.log_xi)), np.exp(np.asarray(ref.log_xi)), atol=1e-5)
    np.testing.assert_allclose(np.exp(np.asarray(seq.log_gamma))[:33].sum(-1), 1.0, atol=1e-5)


@pytest.mark.slow
def test_parallel_pass_at_large_k_and_long_horizon():
    """The full size of the fast cousins above: K = 100, T = 2000 run end to end (~30 s on 2 cores)."""
    args = _large_k_chain(2000, 100, seed=3)
    compiled = jax.jit(inference.forward_backward_parallel).lower(*args).compile()
    stats = compiled.memory_analysis()
    if stats is not None:  # the T K^3 form needed 8 GB of temporaries here
        assert stats.temp_size_in_bytes < 2 * 2**30
    par, seq = compiled(*args), FB(*args)
    np.testing.assert_allclose(np.exp(np.asarray(par.log_gamma)), np.exp(np.asarray(seq.log_gamma)), atol=1e-4)
    np.testing.assert_allclose(float(par.log_likelihood), float(seq.log_likelihood), rtol=1e-5)


@pytest.mark.parametrize("num_options,num_steps,seed", [(1, 3, 0), (2, 5, 1), (3, 6, 2)])
def test_step_log_likelihoods_are_the_one_step_predictive_terms(num_options, num_steps, seed):
    """log p(a_t | a_{0:t-1}) = log p(a_{0:t}) - log p(a_{0:t-1}), each prefix's likelihood by
    brute force; the terms sum to log p(tau), and padded steps give 0."""
    rng = np.random.default_rng(seed)
    length = num_steps - 1
    args = random_chain(rng, num_steps, num_options, emit_scale=5.0, length=length)
    got = np.asarray(jax.jit(inference.step_log_likelihoods)(*map(jnp.asarray, args)))
    prefix = [brute_force(*args[:3], np.arange(num_steps) <= t)[2] for t in range(length)]
    np.testing.assert_allclose(got[:length], np.diff(prefix, prepend=0.0), rtol=1e-5, atol=1e-4)
    assert got[length:].tolist() == [0.0] * (num_steps - length)
    np.testing.assert_allclose(got.sum(), float(LL(*args)), rtol=1e-5, atol=1e-4)
