"""Exact inference over the option chain of SPFFO: forward-backward and Viterbi.

The model (DESIGN.md section 2, the SPFFO E-step): options o_t in {0..K-1}, no termination
variables, so the latent chain is a plain HMM whose transition matrix varies with time
through the state s_t:

    p(a_{0:L-1}, o_{0:L-1} | s) = pi_H(o_0 | s_0, start) prod_{t>=1} pi_H(o_t | s_t, o_{t-1})
                                  prod_t pi_L(a_t | s_t, o_t).

Every function here takes the chain's log-potentials for ONE trajectory (vmap over a batch):

    log_init[K]      log pi_H(o_0 = k | s_0, start)
    log_trans[T,K,K] log pi_H(o_t = j | s_t, o_{t-1} = i) at [t, i, j]; row t = 0 is ignored
    log_emit[T,K]    log pi_L(a_t | s_t, o_t = k)
    mask[T]          True on valid steps; valid steps first, padding after

Padded steps are identity steps of the chain, so they change nothing on the valid ones.
All recursions normalise per step (filtered messages, not joint probabilities), so they stay
finite over tens of thousands of steps in float32; the log-likelihood is the sum of the
per-step log-normalisers. Log space throughout: transitions may hold -inf (structural
zeros, as in PFFO's (option, termination) chain).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float, Int

__all__ = [
    "Posterior",
    "forward_backward",
    "forward_backward_parallel",
    "forward_filter",
    "log_likelihood",
    "viterbi",
]


class Posterior(NamedTuple):
    """Posterior over options of one trajectory tau with L valid steps.

    log_gamma[t, k]    = log p(o_t = k | tau) for t < L; -inf on padded steps.
    log_xi[t, i, j]    = log p(o_{t-1} = i, o_t = j | tau) for 1 <= t < L; -inf at t = 0
                         and on padded steps, so exp(log_xi).sum(0) are expected transition
                         counts over valid steps only.
    log_likelihood     = log p(a_{0:L-1} | s_{0:L-1}) = logsumexp_o log alpha_{L-1}(o).
    """

    log_gamma: Float[Array, "T K"]
    log_xi: Float[Array, "T K K"]
    log_likelihood: Float[Array, ""]


# --------------------------------------------------------------------------- numerics


def _lse(x: Array, axis=-1) -> Array:
    return jax.nn.logsumexp(x, axis=axis)


def _normalize(log_x: Array, axis=-1) -> tuple[Array, Array]:
    """Return (log_x - logsumexp(log_x), logsumexp(log_x)) over `axis`.

    A vector that is all -inf (an impossible observation) is returned unchanged rather than
    turned into NaN; its normaliser is -inf, which makes the log-likelihood -inf.
    """
    log_z = _lse(log_x, axis=axis)
    safe = jnp.where(jnp.isfinite(log_z), log_z, 0.0)
    return log_x - jnp.expand_dims(safe, axis), log_z


def _check_shapes(log_init, log_trans, log_emit, mask) -> None:
    """Shape errors at trace time, with the offending argument named."""
    if log_emit.ndim != 2:
        raise ValueError(f"log_emit must be [T, K] for one trajectory (vmap for a batch); got {log_emit.shape}")
    num_steps, num_options = log_emit.shape
    expected = {
        "log_init": (num_options,),
        "log_trans": (num_steps, num_options, num_options),
        "mask": (num_steps,),
    }
    for name, arr in (("log_init", log_init), ("log_trans", log_trans), ("mask", mask)):
        if tuple(arr.shape) != expected[name]:
            raise ValueError(
                f"{name} has shape {tuple(arr.shape)}, expected {expected[name]} "
                f"given log_emit of shape {tuple(log_emit.shape)} (T={num_steps}, K={num_options})"
            )


def _posterior_from_messages(log_alpha, log_beta, log_trans, log_emit, mask, log_lik) -> Posterior:
    """gamma_t ∝ alpha_t beta_t and xi_t ∝ alpha_{t-1} pi_H pi_L beta_t, each normalised per step.

    Normalising each step locally is exact (gamma_t and xi_t each sum to one) and needs no
    subtraction of the global log-likelihood, which loses all precision in float32 at large T.
    """
    log_gamma, _ = _normalize(log_alpha + log_beta, axis=-1)
    pair = log_alpha[:-1, :, None] + log_trans[1:] + (log_emit[1:] + log_beta[1:])[:, None, :]
    num_options = log_emit.shape[-1]
    log_xi, _ = _normalize(pair.reshape(pair.shape[0], num_options * num_options), axis=-1)
    log_xi = log_xi.reshape(pair.shape)
    log_xi = jnp.concatenate([jnp.full((1, num_options, num_options), -jnp.inf, log_xi.dtype), log_xi])
    log_gamma = jnp.where(mask[:, None], log_gamma, -jnp.inf)
    log_xi = jnp.where(mask[:, None, None] & (jnp.arange(mask.shape[0]) > 0)[:, None, None], log_xi, -jnp.inf)
    return Posterior(log_gamma, log_xi, log_lik)


# --------------------------------------------------------------------------- sequential


def forward_filter(
    log_init: Float[Array, "K"],
    log_trans: Float[Array, "T K K"],
    log_emit: Float[Array, "T K"],
    mask: Bool[Array, "T"],
) -> tuple[Float[Array, "T K"], Float[Array, ""]]:
    """Filtered messages log alpha_hat_t(o) = log p(o_t = o | a_{0:t}, s_{0:t}) and log p(tau).

    The SPFFO forward recursion (DESIGN.md 2, E-step):
        alpha_0(o) = pi_H(o | s_0, start) pi_L(a_0 | s_0, o)
        alpha_t(o) = pi_L(a_t | s_t, o) sum_{o'} alpha_{t-1}(o') pi_H(o | s_t, o')
    normalised each step; the log-normalisers c_t sum to log p(tau). A padded step repeats
    the previous message and adds nothing to the likelihood.
    """
    _check_shapes(log_init, log_trans, log_emit, mask)
    mask = jnp.asarray(mask, bool)
    log_alpha0, log_c0 = _normalize(log_init + log_emit[0])

    def _step(carry, inputs):
        log_alpha_prev, log_lik = carry
        trans_t, emit_t, valid = inputs
        pred = _lse(log_alpha_prev[:, None] + trans_t, axis=0)
        log_alpha, log_c = _normalize(pred + emit_t)
        log_alpha = jnp.where(valid, log_alpha, log_alpha_prev)
        log_lik = log_lik + jnp.where(valid, log_c, 0.0)
        return (log_alpha, log_lik), log_alpha

    (_, log_lik), log_alphas = lax.scan(_step, (log_alpha0, log_c0), (log_trans[1:], log_emit[1:], mask[1:]))
    return jnp.concatenate([log_alpha0[None], log_alphas]), log_lik


def _backward_messages(log_trans, log_emit, mask) -> Float[Array, "T K"]:
    """log beta_hat_t(o') ∝ log p(a_{t+1:L-1} | s, o_t = o'), normalised per step.

        beta_{L-1} = 1,  beta_{t-1}(o') = sum_o pi_H(o | s_t, o') pi_L(a_t | s_t, o) beta_t(o).
    Padded steps keep beta = 1 (log 0), so the recursion starts at the last valid step.
    """
    num_options = log_emit.shape[-1]

    def _step(log_beta, inputs):
        trans_t, emit_t, valid = inputs
        log_beta_prev, _ = _normalize(_lse(trans_t + (emit_t + log_beta)[None, :], axis=1))
        log_beta_prev = jnp.where(valid, log_beta_prev, log_beta)
        return log_beta_prev, log_beta_prev

    zero = jnp.zeros((num_options,), log_emit.dtype)
    _, log_betas = lax.scan(_step, zero, (log_trans[1:], log_emit[1:], mask[1:]), reverse=True)
    return jnp.concatenate([log_betas, zero[None]])


def forward_backward(
    log_init: Float[Array, "K"],
    log_trans: Float[Array, "T K K"],
    log_emit: Float[Array, "T K"],
    mask: Bool[Array, "T"],
) -> Posterior:
    """The SPFFO E-step for one trajectory: gamma, xi and log p(tau), sequential `lax.scan`.

    O(T K^2) time, O(T K) memory (plus the O(T K^2) xi it returns). See `Posterior`.
    """
    mask = jnp.asarray(mask, bool)
    log_alpha, log_lik = forward_filter(log_init, log_trans, log_emit, mask)
    log_beta = _backward_messages(log_trans, log_emit, mask)
    return _posterior_from_messages(log_alpha, log_beta, log_trans, log_emit, mask, log_lik)


def log_likelihood(
    log_init: Float[Array, "K"],
    log_trans: Float[Array, "T K K"],
    log_emit: Float[Array, "T K"],
    mask: Bool[Array, "T"],
) -> Float[Array, ""]:
    """log p(a_{0:L-1} | s) by the forward pass alone: O(K) memory when not differentiated.

    Its gradient with respect to (log_init, log_trans, log_emit) is the posterior
    (gamma_0, xi, gamma): the Fisher identity that makes EM's Q and the marginal likelihood
    share a gradient at the current parameters.
    """
    # The stacked messages are dead code here and XLA drops them, leaving an O(K) carry.
    return forward_filter(log_init, log_trans, log_emit, mask)[1]


# --------------------------------------------------------------------------- parallel


_UNROLL_MAX_OPTIONS = 8


def _log_matmul(a: Array, b: Array) -> Array:
    """log(exp(a) @ exp(b)) over the last two axes, exactly (no underflow of small terms).

    For small K the sum over the inner index is unrolled into K elementwise terms: XLA then
    fuses the whole product into one elementwise kernel instead of materialising a
    [..., K, K, K] tensor and reducing it twice (max, then sum), the costly part on a GPU.
    """
    num_options = a.shape[-1]
    if num_options > _UNROLL_MAX_OPTIONS:
        return _lse(a[..., :, :, None] + b[..., None, :, :], axis=-2)
    terms = [a[..., :, k, None] + b[..., None, k, :] for k in range(num_options)]
    peak = terms[0]
    for term in terms[1:]:
        peak = jnp.maximum(peak, term)
    safe = jnp.where(jnp.isfinite(peak), peak, 0.0)
    total = sum(jnp.exp(term - safe) for term in terms)
    return jnp.log(total) + safe


def _combine(earlier, later):
    """Associative product of (log-matrix, log-scale) pairs, renormalised to max 0.

    Renormalising keeps entries O(1) however many steps a product spans; the scales add up
    to the log-likelihood. Where a whole product is -inf (impossible data) the scale is -inf.
    """
    mat_a, scale_a = earlier
    mat_b, scale_b = later
    mat = _log_matmul(mat_a, mat_b)
    peak = jnp.max(mat, axis=(-2, -1))
    peak = jnp.where(jnp.isfinite(peak), peak, 0.0)
    return mat - peak[..., None, None], scale_a + scale_b + peak


def _step_matrices(log_init, log_trans, log_emit, mask) -> Float[Array, "T K K"]:
    """M_t[i, j] = log pi_H(j | s_t, i) + log pi_L(a_t | s_t, j); M_0's rows all start the chain.

    Padded steps are the log identity (0 on the diagonal, -inf off it): the product skips them.
    """
    num_options = log_emit.shape[-1]
    mats = log_trans + log_emit[:, None, :]
    first = jnp.broadcast_to(log_init + log_emit[0], (num_options, num_options))
    mats = mats.at[0].set(first)
    return jnp.where(mask[:, None, None], mats, _log_identity(num_options, log_emit.dtype))


def _log_identity(num_options: int, dtype) -> Array:
    return jnp.where(jnp.eye(num_options, dtype=bool), 0.0, -jnp.inf).astype(dtype)


def _vec_matmul(log_v: Array, log_m: Array) -> Array:
    """log(exp(v) @ exp(m)) for a vector v[..., K] and matrices m[..., K, K]: O(K^2)."""
    return _lse(log_v[..., :, None] + log_m, axis=-2)


def _prefix_messages_scan(mats: Array, start: Array) -> tuple[Array, Array]:
    """start ⊗ M_0 ⊗ ... ⊗ M_t for every t by one associative scan over matrices.

    Returns (messages[T, K] unnormalised but bounded, log-scales[T]); the true message is
    messages + scales.
    """
    prods, scales = lax.associative_scan(_combine, (mats, jnp.zeros(mats.shape[:1], mats.dtype)))
    return _vec_matmul(start, prods), scales


def _prefix_messages_blocked(mats: Array, start: Array, block_size: int) -> tuple[Array, Array]:
    """The same prefix messages with blocks of `block_size` steps.

    Inside each block the running products are built step by step, all blocks at once; an
    associative scan runs over the T / block_size block totals only; each step's message is
    then its block's entering vector times its local product, a vector-matrix product.
    Fewer passes over memory than a scan over all T matrices, the same exact arithmetic.
    """
    num_steps, num_options, _ = mats.shape
    num_blocks = -(-num_steps // block_size)
    pad = num_blocks * block_size - num_steps
    eye = jnp.broadcast_to(_log_identity(num_options, mats.dtype), (pad, num_options, num_options))
    blocks = jnp.concatenate([mats, eye]).reshape(num_blocks, block_size, num_options, num_options)

    run = (blocks[:, 0], jnp.zeros((num_blocks,), mats.dtype))
    local = [run]
    for b in range(1, block_size):
        run = _combine(run, (blocks[:, b], jnp.zeros((num_blocks,), mats.dtype)))
        local.append(run)
    local_mats = jnp.stack([m for m, _ in local], axis=1)  # [C, B, K, K]
    local_scales = jnp.stack([sc for _, sc in local], axis=1)  # [C, B]

    totals, total_scales = lax.associative_scan(_combine, (local_mats[:, -1], local_scales[:, -1]))
    entering = jnp.concatenate([start[None], _vec_matmul(start, totals[:-1])])  # [C, K]
    entering_scales = jnp.concatenate([jnp.zeros((1,), mats.dtype), total_scales[:-1]])
    messages = _vec_matmul(entering[:, None, :], local_mats)  # [C, B, K]
    scales = entering_scales[:, None] + local_scales
    return (
        messages.reshape(-1, num_options)[:num_steps],
        scales.reshape(-1)[:num_steps],
    )


def forward_backward_parallel(
    log_init: Float[Array, "K"],
    log_trans: Float[Array, "T K K"],
    log_emit: Float[Array, "T K"],
    mask: Bool[Array, "T"],
    block_size: int | None = None,
) -> Posterior:
    """The same E-step as `forward_backward` by `lax.associative_scan`: O(log T) depth.

    The forward message is row 0 of the prefix product M_0 ⊗ ... ⊗ M_t, the backward message
    the row sums of the suffix product S_{t+1} = M_{t+1} ⊗ ... ⊗ M_{T-1} (⊗ is the log-semiring
    matrix product, exact in float32 however wide the range of the terms). One scan does both:
    S_t^T is the prefix product of the reversed sequence of transposes, so the two sequences
    are stacked and scanned together, halving the sequential steps. O(T K^3) work instead of
    O(T K^2): it pays where T is long and K small, on parallel hardware.

    `block_size`: None scans all T step matrices; an integer B runs B sequential steps inside
    blocks and the associative scan over the T / B block totals (depth B + log(T / B)).
    """
    _check_shapes(log_init, log_trans, log_emit, mask)
    if block_size is not None and block_size < 1:
        raise ValueError(f"block_size must be a positive integer or None, got {block_size}")
    mask = jnp.asarray(mask, bool)
    num_options = log_emit.shape[-1]
    mats = _step_matrices(log_init, log_trans, log_emit, mask)
    both = jnp.stack([mats, jnp.swapaxes(mats, -1, -2)[::-1]])
    # Row 0 of the forward products (all rows of M_0 are equal); row sums of the suffixes.
    first = jnp.full((num_options,), -jnp.inf, mats.dtype).at[0].set(0.0)
    starts = jnp.stack([first, jnp.zeros((num_options,), mats.dtype)])
    if block_size is None:
        messages, scales = jax.vmap(_prefix_messages_scan)(both, starts)
    else:
        messages, scales = jax.vmap(lambda m, v: _prefix_messages_blocked(m, v, block_size))(both, starts)
    forward, backward = messages[0], messages[1, ::-1]  # backward[t] ∝ beta_{t-1}

    log_alpha, log_z = _normalize(forward)
    log_lik = log_z[-1] + scales[0, -1]
    log_beta_head, _ = _normalize(backward[1:])
    log_beta = jnp.concatenate([log_beta_head, jnp.zeros((1, num_options), mats.dtype)])
    return _posterior_from_messages(log_alpha, log_beta, log_trans, log_emit, mask, log_lik)


# --------------------------------------------------------------------------- Viterbi


def viterbi(
    log_init: Float[Array, "K"],
    log_trans: Float[Array, "T K K"],
    log_emit: Float[Array, "T K"],
    mask: Bool[Array, "T"],
) -> Int[Array, "T"]:
    """argmax_o p(o_{0:L-1} | tau): the most probable option path, -1 on padded steps.

    Max-product forward pass with back-pointers, then backtracking, both `lax.scan`.
    Ties go to the lower option index.
    """
    _check_shapes(log_init, log_trans, log_emit, mask)
    mask = jnp.asarray(mask, bool)
    num_options = log_emit.shape[-1]
    delta0 = log_init + log_emit[0]

    def _forward(delta_prev, inputs):
        trans_t, emit_t, valid = inputs
        scores = delta_prev[:, None] + trans_t
        pointer = jnp.argmax(scores, axis=0)
        delta = jnp.max(scores, axis=0) + emit_t
        # Keep the running maximum near 0: over 20,000 steps raw scores lose float32 precision.
        peak = jnp.max(delta)
        delta = delta - jnp.where(jnp.isfinite(peak), peak, 0.0)
        delta = jnp.where(valid, delta, delta_prev)
        pointer = jnp.where(valid, pointer, jnp.arange(num_options))
        return delta, pointer

    delta_last, pointers = lax.scan(_forward, delta0, (log_trans[1:], log_emit[1:], mask[1:]))
    last = jnp.argmax(delta_last)

    def _backtrack(option, inputs):
        pointer_t, valid = inputs
        return pointer_t[option], jnp.where(valid, option, -1)

    first, path_tail = lax.scan(_backtrack, last, (pointers, mask[1:]), reverse=True)
    path = jnp.concatenate([first[None], path_tail])
    return jnp.where(mask, path, -1).astype(jnp.int32)
