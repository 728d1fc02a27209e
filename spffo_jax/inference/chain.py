"""Exact inference over the option chain of SPFFO: forward-backward and Viterbi.

The model (the SPFFO E-step): options o_t in {0..K-1}, no termination variables, so the latent
chain is a plain HMM whose transition matrix varies with time through the state s_t:

    p(a_{0:L-1}, o_{0:L-1} | s) = pi_H(o_0 | s_0, start) prod_{t>=1} pi_H(o_t | s_t, o_{t-1})
                                  prod_t pi_L(a_t | s_t, o_t).

Every function takes the chain's log-potentials for ONE trajectory (vmap over a batch):

    log_init[K]      log pi_H(o_0 = k | s_0, start)
    log_trans[T,K,K] log pi_H(o_t = j | s_t, o_{t-1} = i) at [t, i, j]; row t = 0 is ignored
    log_emit[T,K]    log pi_L(a_t | s_t, o_t = k)
    mask[T]          True on valid steps; valid steps first, padding after

Padded steps are identity steps of the chain, so they change nothing on the valid ones.
Transitions may hold -inf (structural zeros, as in PFFO's (option, termination) chain). Every
recursion normalises per step, so it stays finite over tens of thousands of steps in float32.
Three E-steps share the `Posterior` contract: forward_backward (sequential, scaled probability
space: the default) and forward_backward_log (sequential, log space: the reference) here, and
forward_backward_parallel (associative scan) in parallel.py, whose `choose_smoother` picks one
for a backend.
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
    "forward_backward_log",
    "forward_filter",
    "log_likelihood",
    "step_log_likelihoods",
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
    """(log_x - logsumexp(log_x), logsumexp(log_x)) over `axis`; an all -inf vector (an
    impossible observation) stays as it is, with normaliser -inf, instead of becoming NaN."""
    log_z = _lse(log_x, axis=axis)
    safe = jnp.where(jnp.isfinite(log_z), log_z, 0.0)
    return log_x - jnp.expand_dims(safe, axis), log_z


@jax.custom_jvp
def _log0(x: Array) -> Array:
    """log(x) for x >= 0 with a zero derivative at 0: jnp.log's is inf there, and inf times
    the zero cotangent that exp(-inf) sends back would be NaN."""
    return jnp.log(x)


@_log0.defjvp
def _log0_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    positive = x > 0
    return jnp.log(x), jnp.where(positive, dx / jnp.where(positive, x, 1.0), 0.0)


def _max_shift(s: Array) -> tuple[Array, Array]:
    """(exp(s - m), m) with m = max(s) over the last axis: the largest entry is exactly 1, and
    a finite entry under float's tiny (~1e-38 in float32) is raised to tiny (`_floor`).

    m carries no gradient: what is built from the pair does not depend on the shift, so the
    gradient with m held fixed is the true one. An all -inf s (an impossible step) gives zeros
    and m = 0; the zeros carry the -inf on.
    """
    peak = lax.stop_gradient(jnp.max(s, axis=-1))
    peak = jnp.where(peak > -jnp.inf, peak, 0.0)
    shifted = s - peak[..., None]
    return _floor(jnp.exp(shifted), shifted > -jnp.inf), peak


def _floor(x: Array, possible: Array) -> Array:
    """x raised to float's tiny where `possible`, exactly 0 elsewhere.

    Why: the scaled pass's messages are probabilities relative to the step's largest, and with
    emissions spread over hundreds of nats many underflow to 0, whose log (-inf) is not the
    log-space pass's finite value; an entropy's 0 * -inf is then NaN. A floor at tiny keeps
    every possible option's log finite (>= -87 nats in float32) and changes the posteriors
    and the likelihood by at most K x tiny relative to the leading option. Structural zeros
    (-inf potentials) stay exact zeros, so their logs stay -inf.
    """
    return jnp.where(possible, jnp.maximum(x, jnp.finfo(x.dtype).tiny), 0.0)


def _vecmat(v: Array, m: Array) -> Array:
    """v @ m for v[K], m[K, K] as a dot. Inside a scan over a batch, a broadcast-and-sum is
    ~15% faster for a small batch but is handed to YNNPACK from ~4096 elements per step
    ([64, 8, 8], [256, 4, 4]), which is 2-3x slower there; a dot is fast at every size."""
    return jnp.dot(v, m, precision=lax.Precision.HIGHEST)


def _matvec(m: Array, v: Array) -> Array:
    """m @ v for m[K, K], v[K]: a dot, for the reason `_vecmat` gives."""
    return jnp.dot(m, v, precision=lax.Precision.HIGHEST)


def _option_sum(x: Array) -> Array:
    """x.sum(-1, keepdims=True), term by term up to 16 options: XLA's CPU runs a reduction over
    [N, T, K] as a YNNPACK pass of its own, where K additions fuse into the passes that use it."""
    if x.shape[-1] > 16:
        return jnp.sum(x, axis=-1, keepdims=True)
    return sum((x[..., k:k + 1] for k in range(1, x.shape[-1])), x[..., :1])


def _check_shapes(log_init, log_trans, log_emit, mask) -> None:
    """Shape errors at trace time, with the offending argument named."""
    if log_emit.ndim != 2:
        raise ValueError(f"log_emit must be [T, K] for one trajectory (vmap for a batch); got {log_emit.shape}")
    num_steps, num_options = log_emit.shape
    expected = {"log_init": (num_options,), "log_trans": (num_steps, num_options, num_options), "mask": (num_steps,)}
    for name, arr in (("log_init", log_init), ("log_trans", log_trans), ("mask", mask)):
        if tuple(arr.shape) != expected[name]:
            raise ValueError(
                f"{name} has shape {tuple(arr.shape)}, expected {expected[name]} "
                f"given log_emit of shape {tuple(log_emit.shape)} (T={num_steps}, K={num_options})"
            )


def _posterior_from_messages(log_alpha, log_beta, log_trans, log_emit, mask, log_lik) -> Posterior:
    """gamma_t ∝ alpha_t beta_t and xi_t ∝ alpha_{t-1} pi_H pi_L beta_t from log messages, each
    normalised locally: exact, and no subtraction of the global log-likelihood (which loses all
    precision in float32 at large T)."""
    log_gamma, _ = _normalize(log_alpha + log_beta, axis=-1)
    pair = log_alpha[:-1, :, None] + log_trans[1:] + (log_emit[1:] + log_beta[1:])[:, None, :]
    num_options = log_emit.shape[-1]
    log_xi, _ = _normalize(pair.reshape(pair.shape[0], num_options * num_options), axis=-1)
    log_xi = log_xi.reshape(pair.shape)
    log_xi = jnp.concatenate([jnp.full((1, num_options, num_options), -jnp.inf, log_xi.dtype), log_xi])
    log_gamma = jnp.where(mask[:, None], log_gamma, -jnp.inf)
    log_xi = jnp.where(mask[:, None, None] & (jnp.arange(mask.shape[0]) > 0)[:, None, None], log_xi, -jnp.inf)
    return Posterior(log_gamma, log_xi, log_lik)


# --------------------------------------------------------------------------- sequential, scaled


def _identity_padding(log_trans, log_emit, mask) -> tuple[Array, Array]:
    """Transition probabilities A_t and log-emissions, padded steps made identity steps (A_t = I,
    emission 1): the recursions then carry their messages through the padding with no select."""
    eye = jnp.eye(log_emit.shape[-1], dtype=log_emit.dtype)
    return jnp.where(mask[:, None, None], jnp.exp(log_trans), eye), jnp.where(mask[:, None], log_emit, 0.0)


def _scaled_forward(log_init, trans, emit) -> tuple[Array, Array, Array]:
    """Filtered messages in probability space, pred_t = alpha_{t-1} A_t, alpha_t ∝ pred_t pi_L(a_t | .),
    each shifted by m_t = max_k (log pred_t(k) + log_emit_t(k)) to a largest entry of exactly 1.

    log p(tau) = sum_t m_t + log sum(alpha_{T-1}). Shifting by the max over the product, not over
    the emissions alone (as dynamax's filter does), keeps a reachable option whose emission lies
    100 nats under an unreachable one's, which exp(log_emit - max log_emit) underflows to an
    all-zero (then NaN) message. What is lost: entries under ~1e-38 of the largest.
    Returns (alphas[T, K], preds[T-1, K] with preds[t - 1] = pred_t, log p(tau)).
    """
    num_options = emit.shape[-1]
    alpha0, log_c0 = _max_shift(log_init + emit[0])

    def _step(carry, t):
        alpha_prev, log_lik = carry
        pred = _vecmat(alpha_prev, trans[t])
        alpha, log_c = _max_shift(_log0(pred) + emit[t])
        # One output per step: on XLA's CPU runtime every scan output costs a kernel per step.
        return (alpha, log_lik + log_c), jnp.concatenate([alpha, pred])

    (alpha_last, log_lik), packed = lax.scan(_step, (alpha0, log_c0), jnp.arange(1, emit.shape[0]))
    alphas = jnp.concatenate([alpha0[None], packed[:, :num_options]])
    return alphas, packed[:, num_options:], log_lik + _log0(jnp.sum(alpha_last))


def _scaled_backward(alphas, preds, trans) -> Float[Array, "T K"]:
    """g_t ∝ gamma_t in the smoother's (RTS) form, from g_{L-1} = alpha_{L-1} backwards:

        g_{t-1}(i) = alpha_{t-1}(i) sum_j A_t[i, j] g_t(j) / pred_t(j).

    alpha_{t-1}(i) A_t[i, j] / pred_t(j) = p(o_{t-1} = i | o_t = j, a_{0:t-1}) is column-stochastic,
    so g keeps its sum (no normaliser per step) and the emissions are not needed again. `preds`
    comes floored at float's tiny: pred_t(j) = 0 only where g_t(j) = 0. Like the filtered
    messages, g is floored at tiny where both factors are possible (`_floor`), so an option's
    underflowing smoothed probability keeps a finite log.
    """
    if alphas.shape[0] == 1:  # nothing to smooth, and no pred_t to index
        return alphas

    def _step(g, inputs):
        t, alpha, pred = inputs
        # Rows of A_t sum to 1 and g_t(j) / pred_t(j) <= g_t(j) / tiny: A_t (g_t / pred_t) stays finite.
        back = _matvec(trans[t], g / pred)
        g_prev = _floor(alpha * back, (alpha > 0) & (back > 0))
        return g_prev, g_prev

    # alpha_{t-1}, pred_t scanned, not indexed: the forward scan stacks them time-major, and an index
    # under vmap makes XLA copy both batch-major first (two more passes over [N, T, K]).
    steps = jnp.arange(1, alphas.shape[0])
    _, gs = lax.scan(_step, alphas[-1], (steps, alphas[:-1], preds), reverse=True)
    return jnp.concatenate([gs, alphas[-1:]])


def forward_backward(
    log_init: Float[Array, "K"],
    log_trans: Float[Array, "T K K"],
    log_emit: Float[Array, "T K"],
    mask: Bool[Array, "T"],
) -> Posterior:
    """The SPFFO E-step for one trajectory: gamma, xi and log p(tau), sequential `lax.scan`.

    Matrix-vector products in probability space, rescaled every step (`_scaled_forward`,
    `_scaled_backward`), then the posteriors in log space by additions only, -inf exactly at
    structural zeros:
        log xi_t(i, j) = log alpha_{t-1}(i) + log_trans_t(i, j) + log gamma_t(j) - log pred_t(j).
    Agrees with `forward_backward_log` to float32 rounding unless an option path whose filtered
    probability falls under ~1e-38 of the leading one's later dominates. Posteriors under
    ~1e-38 come out at about that (log >= -87 nats in float32, where the log-space pass gives
    their exact, lower, finite logs): finite, never -inf, except at structural zeros. O(T K^2) time.
    """
    _check_shapes(log_init, log_trans, log_emit, mask)
    mask = jnp.asarray(mask, bool)
    num_steps, num_options = log_emit.shape
    trans, emit = _identity_padding(log_trans, log_emit, mask)
    alphas, preds, log_lik = _scaled_forward(log_init, trans, emit)
    preds = jnp.maximum(preds, jnp.finfo(preds.dtype).tiny)
    gs = _scaled_backward(alphas, preds, trans)
    total = _option_sum(gs)
    log_gamma = _log0(gs) - jnp.where(total > 0, _log0(total), 0.0)
    # The t = 0 row goes on the [T, K] factors: a concatenated [T, K, K] is slow on XLA's CPU.
    zero = jnp.zeros((1, num_options), log_emit.dtype)
    row = jnp.concatenate([zero, _log0(alphas[:-1])])
    col = jnp.concatenate([zero, log_gamma[1:] - _log0(preds)])
    keep = mask & (jnp.arange(num_steps) > 0)
    log_xi = jnp.where(keep[:, None, None], row[:, :, None] + log_trans + col[:, None, :], -jnp.inf)
    return Posterior(jnp.where(mask[:, None], log_gamma, -jnp.inf), log_xi, log_lik)


def log_likelihood(
    log_init: Float[Array, "K"],
    log_trans: Float[Array, "T K K"],
    log_emit: Float[Array, "T K"],
    mask: Bool[Array, "T"],
) -> Float[Array, ""]:
    """log p(a_{0:L-1} | s) by the scaled forward pass alone: O(K) memory when not differentiated.

    Its gradient with respect to (log_init, log_trans, log_emit) is the posterior
    (gamma_0, xi, gamma): the Fisher identity that makes EM's Q and the marginal likelihood
    share a gradient at the current parameters.
    """
    _check_shapes(log_init, log_trans, log_emit, mask)
    trans, emit = _identity_padding(log_trans, log_emit, jnp.asarray(mask, bool))
    return _scaled_forward(log_init, trans, emit)[2]  # XLA drops the unused stacked messages


# --------------------------------------------------------------------------- sequential, log space


def forward_filter(
    log_init: Float[Array, "K"],
    log_trans: Float[Array, "T K K"],
    log_emit: Float[Array, "T K"],
    mask: Bool[Array, "T"],
) -> tuple[Float[Array, "T K"], Float[Array, ""]]:
    """Filtered messages log alpha_hat_t(o) = log p(o_t = o | a_{0:t}, s_{0:t}) and log p(tau), in
    log space: alpha_0 = pi_H(. | s_0, start) pi_L(a_0 | s_0, .) and
    alpha_t(o) = pi_L(a_t | s_t, o) sum_{o'} alpha_{t-1}(o') pi_H(o | s_t, o'), normalised each
    step; the log-normalisers sum to log p(tau). A padded step repeats the previous message."""
    log_alphas, log_cs = _log_filter(log_init, log_trans, log_emit, mask)
    return log_alphas, jnp.sum(log_cs)


def step_log_likelihoods(
    log_init: Float[Array, "K"],
    log_trans: Float[Array, "T K K"],
    log_emit: Float[Array, "T K"],
    mask: Bool[Array, "T"],
) -> Float[Array, "T"]:
    """log p(a_t | a_{0:t-1}, s_{0:t}) of every step, 0 on padded steps: the one-step predictive
    log-likelihoods, which sum to log p(tau). A score can then weigh steps unequally (the held-out
    score's decision steps, spffo.objective.heldout_score) and stay a sum of exact terms."""
    return _log_filter(log_init, log_trans, log_emit, mask)[1]


def _log_filter(log_init, log_trans, log_emit, mask) -> tuple[Array, Array]:
    """(normalised log alpha_t [T, K], log-normaliser of each step [T], 0 on padding)."""
    _check_shapes(log_init, log_trans, log_emit, mask)
    mask = jnp.asarray(mask, bool)
    log_alpha0, log_c0 = _normalize(log_init + log_emit[0])

    def _step(log_alpha_prev, inputs):
        trans_t, emit_t, valid = inputs
        log_alpha, log_c = _normalize(_lse(log_alpha_prev[:, None] + trans_t, axis=0) + emit_t)
        log_alpha = jnp.where(valid, log_alpha, log_alpha_prev)
        return log_alpha, (log_alpha, jnp.where(valid, log_c, 0.0))

    _, (log_alphas, log_cs) = lax.scan(_step, log_alpha0, (log_trans[1:], log_emit[1:], mask[1:]))
    first = jnp.where(mask[0], log_c0, 0.0)
    return jnp.concatenate([log_alpha0[None], log_alphas]), jnp.concatenate([first[None], log_cs])


def _backward_messages(log_trans, log_emit, mask) -> Float[Array, "T K"]:
    """log beta_hat_t(o') ∝ log p(a_{t+1:L-1} | s, o_t = o'), normalised per step: beta_{L-1} = 1,
    beta_{t-1}(o') = sum_o pi_H(o | s_t, o') pi_L(a_t | s_t, o) beta_t(o); padding keeps beta = 1."""
    num_options = log_emit.shape[-1]

    def _step(log_beta, inputs):
        trans_t, emit_t, valid = inputs
        log_beta_prev, _ = _normalize(_lse(trans_t + (emit_t + log_beta)[None, :], axis=1))
        log_beta_prev = jnp.where(valid, log_beta_prev, log_beta)
        return log_beta_prev, log_beta_prev

    zero = jnp.zeros((num_options,), log_emit.dtype)
    _, log_betas = lax.scan(_step, zero, (log_trans[1:], log_emit[1:], mask[1:]), reverse=True)
    return jnp.concatenate([log_betas, zero[None]])


def forward_backward_log(
    log_init: Float[Array, "K"],
    log_trans: Float[Array, "T K K"],
    log_emit: Float[Array, "T K"],
    mask: Bool[Array, "T"],
) -> Posterior:
    """The same E-step as `forward_backward` with log-space messages (a logsumexp per step).

    Exact to float32 rounding however wide the range of the terms, paths whose probability
    drops under float's range for a while included; 2-3x slower on a CPU (K^2 exponentials per
    step against K). The reference for the other two E-steps.
    """
    mask = jnp.asarray(mask, bool)
    log_alpha, log_lik = forward_filter(log_init, log_trans, log_emit, mask)
    log_beta = _backward_messages(log_trans, log_emit, mask)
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
