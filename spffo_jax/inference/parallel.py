"""The option chain's E-step by `lax.associative_scan` (O(log T) depth), and the choice of pass.

`forward_backward_parallel` has chain.py's signature and `Posterior` contract: the forward
messages are prefix products of per-step matrices in the log semiring, the backward ones
suffix products, both from one associative scan. It does O(T K^3) work against the sequential
passes' O(T K^2), which pays on parallel hardware for long T and small K; `choose_smoother`
picks between it and chain.forward_backward by backend, K and T.
"""

from __future__ import annotations

import math
from typing import Callable

import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float

from spffo_jax.inference.chain import (Posterior, _check_shapes, _log0, _lse, _normalize, _posterior_from_messages,
                                       forward_backward)

__all__ = ["PARALLEL_MAX_OPTIONS", "choose_smoother", "forward_backward_parallel"]

_UNROLL_MAX_OPTIONS = 8  # up to this K, products are unrolled elementwise terms; above, dots


def _log_matmul(a: Array, b: Array) -> Array:
    """log(exp(a) @ exp(b)) over the last two axes, in O([..., K, K]) memory.

    K <= 8: the inner sum unrolled into K elementwise terms, shifted by their maximum per entry
    (exact); XLA fuses them into one kernel. Larger K: the matrix product of exp(a - row max + c)
    and exp(b - column max + c) at full float32 precision, not a logsumexp over a [..., K, K, K]
    broadcast (40 GB at T = 10,000, K = 100). -inf (a structural zero) stays an exact zero. c puts
    the largest possible sum, K e^(2c), just under float's maximum, so a term is lost only ~87 + 2c
    nats (169 in float32 at K = 100) under its entry's bound, row max + column max.
    """
    num_options = a.shape[-1]
    if num_options > _UNROLL_MAX_OPTIONS:
        offset = 0.5 * (math.log(float(jnp.finfo(a.dtype).max)) - math.log(num_options)) - 1.0
        row = lax.stop_gradient(jnp.max(a, axis=-1, keepdims=True))
        col = lax.stop_gradient(jnp.max(b, axis=-2, keepdims=True))
        row, col = (jnp.where(m > -jnp.inf, m, 0.0) - offset for m in (row, col))
        prod = jnp.matmul(jnp.exp(a - row), jnp.exp(b - col), precision=lax.Precision.HIGHEST)
        return _log0(prod) + row + col
    terms = [a[..., :, k, None] + b[..., None, k, :] for k in range(num_options)]
    peak = terms[0]
    for term in terms[1:]:
        peak = jnp.maximum(peak, term)
    safe = jnp.where(jnp.isfinite(peak), peak, 0.0)
    return jnp.log(sum(jnp.exp(term - safe) for term in terms)) + safe


def _combine(earlier, later):
    """Associative product of (log-matrix, log-scale) pairs, renormalised to max 0: entries stay
    O(1) however many steps a product spans, and the scales add up to the log-likelihood (-inf
    where a whole product is, on impossible data)."""
    mat = _log_matmul(earlier[0], later[0])
    peak = jnp.max(mat, axis=(-2, -1))
    peak = jnp.where(jnp.isfinite(peak), peak, 0.0)
    return mat - peak[..., None, None], earlier[1] + later[1] + peak


def _step_matrices(log_init, log_trans, log_emit, mask) -> Float[Array, "T K K"]:
    """M_t[i, j] = log pi_H(j | s_t, i) + log pi_L(a_t | s_t, j); M_0's rows all start the chain.
    Padded steps are the log identity (0 on the diagonal, -inf off it): the product skips them."""
    num_options = log_emit.shape[-1]
    mats = (log_trans + log_emit[:, None, :]).at[0].set(jnp.broadcast_to(log_init + log_emit[0], (num_options,) * 2))
    return jnp.where(mask[:, None, None], mats, _log_identity(num_options, log_emit.dtype))


def _log_identity(num_options: int, dtype) -> Array:
    return jnp.where(jnp.eye(num_options, dtype=bool), 0.0, -jnp.inf).astype(dtype)


def _vec_matmul(log_v: Array, log_m: Array) -> Array:
    """log(exp(v) @ exp(m)) for a vector v[..., K] and matrices m[..., K, K]: O(K^2)."""
    return _lse(log_v[..., :, None] + log_m, axis=-2)


def _prefix_messages_scan(mats: Array, start: Array) -> tuple[Array, Array]:
    """start ⊗ M_0 ⊗ ... ⊗ M_t for every t by one associative scan over matrices: (messages[T, K],
    bounded, and log-scales[T]; the true message is messages + scales)."""
    prods, scales = lax.associative_scan(_combine, (mats, jnp.zeros(mats.shape[:1], mats.dtype)))
    return _vec_matmul(start, prods), scales


def _prefix_messages_blocked(mats: Array, start: Array, block_size: int) -> tuple[Array, Array]:
    """The same prefix messages with blocks of `block_size` steps: running products inside every
    block built step by step (all blocks at once), an associative scan over the T / block_size
    block totals, then each step's message from its block's entering vector. Fewer passes over
    memory than a scan over all T matrices, the same arithmetic."""
    num_steps, num_options, _ = mats.shape
    num_blocks = -(-num_steps // block_size)
    eye = jnp.broadcast_to(_log_identity(num_options, mats.dtype), (num_blocks * block_size - num_steps, num_options, num_options))
    blocks = jnp.concatenate([mats, eye]).reshape(num_blocks, block_size, num_options, num_options)
    no_scale = jnp.zeros((num_blocks,), mats.dtype)
    local = [(blocks[:, 0], no_scale)]
    for b in range(1, block_size):
        local.append(_combine(local[-1], (blocks[:, b], no_scale)))
    local_mats = jnp.stack([m for m, _ in local], axis=1)  # [C, B, K, K]
    local_scales = jnp.stack([sc for _, sc in local], axis=1)  # [C, B]
    totals, total_scales = lax.associative_scan(_combine, (local_mats[:, -1], local_scales[:, -1]))
    entering = jnp.concatenate([start[None], _vec_matmul(start, totals[:-1])])  # [C, K]
    scales = jnp.concatenate([jnp.zeros((1,), mats.dtype), total_scales[:-1]])[:, None] + local_scales
    messages = _vec_matmul(entering[:, None, :], local_mats)  # [C, B, K]
    return messages.reshape(-1, num_options)[:num_steps], scales.reshape(-1)[:num_steps]


def forward_backward_parallel(
    log_init: Float[Array, "K"],
    log_trans: Float[Array, "T K K"],
    log_emit: Float[Array, "T K"],
    mask: Bool[Array, "T"],
    block_size: int | None = None,
) -> Posterior:
    """The same E-step as `forward_backward` by `lax.associative_scan`: O(log T) depth.

    The forward message is row 0 of the prefix product M_0 ⊗ ... ⊗ M_t, the backward message
    the row sums of the suffix product S_{t+1} = M_{t+1} ⊗ ... ⊗ M_{T-1} (⊗ the log-semiring
    matrix product, `_log_matmul`). One scan does both: S_t^T is the prefix product of the
    reversed sequence of transposes, so the two are stacked and scanned together. O(T K^3) work
    instead of O(T K^2), O(T K^2) memory: it pays where T is long and K small, on parallel hardware.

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
    log_beta_head, _ = _normalize(backward[1:])
    log_beta = jnp.concatenate([log_beta_head, jnp.zeros((1, num_options), mats.dtype)])
    return _posterior_from_messages(log_alpha, log_beta, log_trans, log_emit, mask, log_z[-1] + scales[0, -1])


# --------------------------------------------------------------------------- choice

PARALLEL_MAX_OPTIONS = 16


def choose_smoother(num_options: int, horizon: int, backend: str | None = None) -> Callable[..., Posterior]:
    """The E-step for K = num_options options and T = horizon steps on `backend` (JAX's default
    backend if None): `forward_backward_parallel` or `forward_backward`, same signature.

    The parallel pass does O(T K^3) work in O(log T) depth, the sequential one O(T K^2) work in
    T steps. On a CPU the extra work always loses (5-7x slower at K = 2..8 and 1000 to 10,000
    steps, results/bench_inference_cpu.md). On a GPU the depth wins while K is small: on an H100
    (results/bench_inference_gpu.md, 1024 trajectories x 1000 steps) it is 31x faster at K = 2,
    11x at K = 4 and 3.7x at K = 8, the ratio falling ~3x per doubling of K, which puts the
    break-even near K = 18, so it is taken up to PARALLEL_MAX_OPTIONS = 16. The horizon counts
    only at the bottom: one step has nothing to parallelise (longer ones favour the parallel pass
    further: 13x at K = 4 and 10,000 steps).
    """
    backend = jax.default_backend() if backend is None else backend
    if backend == "cpu" or horizon < 2 or num_options > PARALLEL_MAX_OPTIONS:
        return forward_backward
    return forward_backward_parallel
