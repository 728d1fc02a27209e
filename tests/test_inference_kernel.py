"""The Pallas E-step (spffo_jax.inference.kernel) in interpret mode: brute force, the sequential
reference, padding, structural zeros, a long horizon, gradients, errors, and its Triton lowering."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from spffo_jax import inference
from spffo_jax.inference import chain
from tests.test_inference import _underflowing_chain, brute_force, long_chain, numpy_forward_backward, random_chain

jax.config.update("jax_enable_x64", False)

# The kernel's code paths: batch-leading or time-major step loads, unrolled chunks with a
# remainder loop (T - 1 = 4 steps in chunks of 3), prefetching, and blocks that do (4, 8 for
# N = 5 or 6) or do not (2 for N = 6) pad the batch.
VARIANTS = {
    "batch-major": dict(block=4, unroll=3),
    "time-major+prefetch": dict(block=2, unroll=2, prefetch=True, time_major=True),
    "prefetch-unroll1": dict(block=8, unroll=1, prefetch=True),
}
KERNELS = {name: jax.jit(functools.partial(inference.forward_backward_pallas, **kw)) for name, kw in VARIANTS.items()}
KERNEL = KERNELS["batch-major"]
REFERENCE = jax.jit(jax.vmap(chain.forward_backward))


def batch(chains):
    return tuple(np.stack(x) for x in zip(*chains))


def ragged_batch(seed, num_steps, num_options, lengths, emit_scale=5.0):
    rng = np.random.default_rng(seed)
    return batch([random_chain(rng, num_steps, num_options, emit_scale, length=L) for L in lengths])


def assert_same_posterior(got, ref, atol=1e-5):
    """Equal probabilities, -inf at exactly the same places, equal log-likelihoods."""
    for a, b in ((got.log_gamma, ref.log_gamma), (got.log_xi, ref.log_xi)):
        a, b = np.asarray(a), np.asarray(b)
        assert a.shape == b.shape and not np.isnan(a).any()
        np.testing.assert_array_equal(a == -np.inf, b == -np.inf)
        np.testing.assert_allclose(np.exp(a), np.exp(b), atol=atol)
    np.testing.assert_allclose(np.asarray(got.log_likelihood), np.asarray(ref.log_likelihood), rtol=1e-5, atol=1e-4)


def assert_matches_brute_force(post, args, atol=1e-5):
    for n in range(args[0].shape[0]):
        one = tuple(x[n] for x in args)
        gamma, xi, log_z, _ = brute_force(*one)
        length = int(one[3].sum())
        got_gamma, got_xi = np.exp(np.asarray(post.log_gamma[n])), np.exp(np.asarray(post.log_xi[n]))
        np.testing.assert_allclose(got_gamma[:length], gamma, atol=atol)
        np.testing.assert_allclose(got_xi[1:length], xi[1:], atol=atol)
        np.testing.assert_allclose(float(post.log_likelihood[n]), log_z, rtol=1e-5, atol=1e-4)
        # Padding and the unused row 0 of xi hold no mass: exactly -inf in log space.
        assert np.all(np.asarray(post.log_gamma[n, length:]) == -np.inf)
        assert np.all(np.asarray(post.log_xi[n, 0]) == -np.inf) and np.all(np.asarray(post.log_xi[n, length:]) == -np.inf)


# --------------------------------------------------------------------------- exactness


@pytest.mark.parametrize("num_options", [2, 3, 4])
def test_matches_brute_force_on_tiny_chains(num_options):
    """K = 3 goes through the phantom-option padding; lengths 1..5 in one batch of 5 (block 4)."""
    for scale, seed in ((1.0, num_options), (30.0, 10 + num_options)):
        args = ragged_batch(seed, 5, num_options, lengths=[5, 1, 3, 4, 2], emit_scale=scale)
        assert_matches_brute_force(KERNEL(*args), args)
    if num_options == 2:  # T = 1: neither loop over the steps runs
        args = ragged_batch(0, 1, 2, lengths=[1, 1, 1])
        assert_matches_brute_force(KERNEL(*args), args)


@pytest.mark.parametrize("name", [n for n in VARIANTS if n != "batch-major"])
def test_every_variant_matches_brute_force(name):
    args = ragged_batch(3, 5, 3, lengths=[5, 1, 3, 4, 2], emit_scale=5.0)
    assert_matches_brute_force(KERNELS[name](*args), args)


@pytest.mark.parametrize("num_options", [4, 8])
def test_matches_the_sequential_pass(num_options):
    """Ragged lengths (an empty trajectory and a single-step one included), every variant."""
    args = ragged_batch(num_options, 37, num_options, lengths=[37, 20, 1, 0, 36, 9], emit_scale=10.0)
    ref = REFERENCE(*args)
    for name, fb in KERNELS.items():
        assert_same_posterior(fb(*args), ref)


# --------------------------------------------------------------------------- padding and masks


def test_padded_steps_change_nothing_and_hold_minus_infinity():
    """Garbage (huge values, -inf) on padded steps must not leak into the valid ones."""
    args = ragged_batch(1, 37, 4, lengths=[37, 20, 1, 0, 36, 9])
    clean = KERNEL(*args)
    log_init, log_trans, log_emit, mask = (x.copy() for x in args)
    pad = ~mask
    log_trans[pad] = 1e4
    log_emit[pad, 0] = -np.inf
    log_emit[pad, 1] = 1e4
    dirty = KERNEL(log_init, log_trans, log_emit, mask)
    assert_same_posterior(dirty, clean, atol=0)
    assert np.all(np.asarray(dirty.log_gamma)[pad] == -np.inf) and np.all(np.asarray(dirty.log_xi)[pad] == -np.inf)
    assert np.all(np.asarray(dirty.log_xi)[:, 0] == -np.inf)


def test_single_step_and_empty_trajectories():
    """mask all False but the first step: gamma_0 is the normalised pi_H(. | start) pi_L, log p its
    normaliser, xi all -inf. mask all False: no posterior mass, log p = logsumexp(log_init)."""
    args = ragged_batch(2, 37, 4, lengths=[1, 0, 1, 37, 1, 0])
    post = KERNEL(*args)
    log_init, _, log_emit, _ = args
    for n in (0, 2, 4):
        joint = log_init[n].astype(np.float64) + log_emit[n, 0]
        log_z = np.logaddexp.reduce(joint)
        np.testing.assert_allclose(np.exp(np.asarray(post.log_gamma[n, 0])), np.exp(joint - log_z), atol=1e-6)
        np.testing.assert_allclose(float(post.log_likelihood[n]), log_z, rtol=1e-6)
        assert np.all(np.asarray(post.log_gamma[n, 1:]) == -np.inf) and np.all(np.asarray(post.log_xi[n]) == -np.inf)
    for n in (1, 5):
        assert np.all(np.asarray(post.log_gamma[n]) == -np.inf) and np.all(np.asarray(post.log_xi[n]) == -np.inf)
        np.testing.assert_allclose(float(post.log_likelihood[n]), np.logaddexp.reduce(log_init[n]), atol=1e-6)
    assert_same_posterior(post, REFERENCE(*args))


def test_batch_padding_does_not_depend_on_the_block():
    """N = 6 runs padded to 8 (blocks of 4 and 8) and unpadded (blocks of 2): the same numbers."""
    args = ragged_batch(5, 37, 4, lengths=[37, 11, 2, 30, 37, 5])
    posts = [fb(*args) for fb in KERNELS.values()]
    for post in posts[1:]:
        assert_same_posterior(post, posts[0], atol=1e-6)


# --------------------------------------------------------------------------- numerics


def test_structural_zeros_in_the_transitions():
    """-inf transitions (PFFO's chain has them) and an option that is never reachable, whose
    emission lies 110 nats over the reachable ones' (it underflows dynamax's scaling): no NaN,
    brute force's posteriors, exact -inf where the posterior is structurally zero."""
    rng = np.random.default_rng(11)
    chains = []
    for length in (5, 4, 5, 2, 5):
        log_init, log_trans, log_emit, mask = random_chain(rng, 5, 3, length=length)
        log_trans[:, 0, 2] = log_trans[:, 2, 0] = -np.inf
        chains.append((log_init, log_trans, log_emit, mask))
    chains[4] = _underflowing_chain(num_steps=5)[0]
    args = batch(chains)
    post = KERNEL(*args)
    assert_matches_brute_force(post, args, atol=3e-5)
    assert np.all(np.asarray(post.log_gamma[4, :, 2]) == -np.inf)
    xi = np.asarray(post.log_xi[:4, 1:])
    assert np.all(xi[:, :, 0, 2] == -np.inf) and np.all(xi[:, :, 2, 0] == -np.inf)
    assert_same_posterior(post, REFERENCE(*args), atol=3e-5)


def test_long_horizon_stays_finite_and_matches():
    """2000 steps of log-emissions of scale 50 (a few hundred nats of log p per trajectory,
    posteriors under float32's range): finite, and equal to the sequential pass and to float64."""
    chains = [long_chain(2000, 4, seed=s) for s in range(3)]
    args = [np.asarray(x) for x in batch(chains)]
    args[3] = np.arange(2000)[None, :] < np.array([2000, 1500, 1])[:, None]
    post = KERNEL(*args)
    log_gamma = np.asarray(post.log_gamma)
    assert np.all(np.isfinite(log_gamma[0])) and np.all(np.isfinite(np.asarray(post.log_xi[0, 1:])))
    assert np.all(np.isfinite(np.asarray(post.log_likelihood)))
    assert_same_posterior(post, REFERENCE(*args), atol=1e-4)
    ref_gamma, ref_log_lik = numpy_forward_backward(*(x[0] for x in args[:3]))
    np.testing.assert_allclose(np.exp(log_gamma[0].astype(np.float64)), ref_gamma, atol=1e-3)
    np.testing.assert_allclose(float(post.log_likelihood[0]), ref_log_lik, rtol=1e-5)


# --------------------------------------------------------------------------- gradients


def _summary(fb, log_init, log_trans, log_emit, mask, weights):
    post = fb(log_init, log_trans, log_emit, mask)
    return (jnp.sum(weights[0] * jnp.exp(post.log_gamma)) + jnp.sum(weights[1] * jnp.exp(post.log_xi))
            + jnp.sum(post.log_likelihood))


def test_gradients_match_the_reference():
    args = ragged_batch(9, 5, 3, lengths=[5, 1, 3, 4, 2])
    args[1][:, :, 0, 2] = -np.inf  # structural zeros: zero derivatives, not NaN
    rng = np.random.default_rng(0)
    weights = (rng.standard_normal(args[2].shape), rng.standard_normal(args[1].shape))
    grad = functools.partial(jax.grad, argnums=(0, 1, 2))
    got = jax.jit(grad(functools.partial(_summary, inference.forward_backward_pallas)))(*args, weights)
    ref = jax.jit(grad(functools.partial(_summary, jax.vmap(chain.forward_backward))))(*args, weights)
    for g, r in zip(got, ref):
        assert np.all(np.isfinite(np.asarray(g)))
        np.testing.assert_allclose(np.asarray(g), np.asarray(r), atol=1e-5)
    # Fisher's identity against the kernel's own forward pass: d sum_n log p_n / d log_emit = gamma.
    d_emit = jax.jit(jax.grad(lambda e: jnp.sum(inference.forward_backward_pallas(args[0], args[1], e, args[3]).log_likelihood)))
    np.testing.assert_allclose(np.asarray(d_emit(args[2])), np.exp(np.asarray(KERNEL(*args).log_gamma)), atol=1e-5)


# --------------------------------------------------------------------------- errors


def test_bad_inputs_say_what_is_wrong():
    log_init, log_trans, log_emit, mask = ragged_batch(0, 5, 4, lengths=[5, 3])
    fb = inference.forward_backward_pallas
    with pytest.raises(ValueError, match=r"log_trans has shape \(2, 5, 4, 3\), expected \(2, 5, 4, 4\)"):
        fb(log_init, log_trans[..., :3], log_emit, mask)
    with pytest.raises(ValueError, match="mask has shape"):
        fb(log_init, log_trans, log_emit, mask[:, :4])
    with pytest.raises(ValueError, match=r"log_init has shape \(1, 4\)"):
        fb(log_init[:1], log_trans, log_emit, mask)
    with pytest.raises(ValueError, match=r"log_emit must be \[N, T, K\]"):
        fb(log_init[0], log_trans[0], log_emit[0], mask[0])
    with pytest.raises(ValueError, match="K <= 16.*K=17"):
        fb(np.zeros((2, 17)), np.zeros((2, 5, 17, 17)), np.zeros((2, 5, 17)), mask)
    with pytest.raises(ValueError, match="block must be a power of two"):
        fb(log_init, log_trans, log_emit, mask, block=48)
    with pytest.raises(ValueError, match="unroll"):
        fb(log_init, log_trans, log_emit, mask, unroll=0)
    with pytest.raises(ValueError, match="log_emit must be floating point"):
        fb(log_init, log_trans, log_emit.astype(np.int32), mask)


# --------------------------------------------------------------------------- the GPU program


@pytest.mark.parametrize("num_options,options", [(4, {}), (8, dict(time_major=True, prefetch=True, unroll=2))])
def test_lowers_to_valid_triton_ir(num_options, options):
    """Lowered for CUDA from this CPU (no GPU, no Triton compile): every op has a Triton lowering
    rule, and the Triton module the kernel becomes passes MLIR's verifier."""
    lowering = pytest.importorskip("jax._src.pallas.triton.lowering")
    modules = []
    original = lowering.lower_jaxpr_to_triton_module

    def keep(*a, **kw):
        result = original(*a, **kw)
        modules.append(result.module)
        return result

    shapes = [((64, num_options), jnp.float32), ((64, 100, num_options, num_options), jnp.float32),
              ((64, 100, num_options), jnp.float32), ((64, 100), bool)]
    fb = functools.partial(inference.forward_backward_pallas, block=32, interpret=False, **options)
    lowering.lower_jaxpr_to_triton_module = keep
    try:
        text = jax.jit(fb).trace(*(jax.ShapeDtypeStruct(*s) for s in shapes)).lower(lowering_platforms=("cuda",)).as_text()
    finally:
        lowering.lower_jaxpr_to_triton_module = original
    assert "triton" in text and len(modules) == 1
    assert modules[0].operation.verify()
    asm = modules[0].operation.get_asm()
    assert "scf.for" in asm and "gpu.barrier" in asm  # the loops over T, and the barrier between them
