"""The option chain's E-step as one Pallas kernel (GPU: Triton), batched over trajectories.

`forward_backward_pallas` returns ``jax.vmap(chain.forward_backward)``'s result by the same scaled
recursions (chain.py's `_scaled_forward`, `_scaled_backward`) in one kernel: a program takes B
trajectories, walks their T steps in a `lax.fori_loop` with alpha_t[B, K] in registers (each
alpha_t also stored), then walks back with g_t[B, K] writing log gamma and log xi. HBM sees the
potentials on the way forward, log_trans again on the way back, the outputs once.

Layout. A step of a block is one load per array: ``ref[t]`` of a time-major [T, N, ...] array is
B contiguous rows (coalesced); ``ref[:, t]`` of the caller's [N, T, ...] array is B rows T*K*K
floats apart (each row whole, 64 bytes at K = 4; the next step's row is adjacent, so a cache line
serves several steps). ``time_major=True`` transposes inputs and outputs with XLA outside the
kernel: one more read and write of log_trans, log_emit and log_xi, ~330 MB at 1024 x 1000 x K=4
(~0.1 ms at an H100's ~3.3 TB/s, twice the floor), ~1.1 GB at K=8 (~0.33 ms). Which layout wins
is measured (experiments/bench_kernel_gpu.py); False is the default until then.

Latency. A step is a dependent chain (a K-term sum, log, max, exp): a program is bound by T
step latencies, and a load waited for every step would cost more than the arithmetic. So the
loops take `unroll` steps per iteration, all their loads issued first, and with ``prefetch`` the
next iteration's loads go out before this one's arithmetic (twice the registers).

Shapes. Triton wants power-of-two tensor sizes: B is one; a K that is not (1, 3, 5..7, ...) gets
phantom options, impossible everywhere (-inf start, transitions, emissions: exact zero messages,
the real options' arithmetic unchanged), at the cost of a padded copy of the inputs; K above
`KERNEL_MAX_OPTIONS` raises (a step's [B, K, K] block must fit in registers). A batch that is not
a multiple of B is padded with empty trajectories (a copy of the inputs). T is free: one step is
loaded at a time.

Differentiation: a `jax.custom_vjp` whose backward pass is the VJP of the sequential reference
``jax.vmap(chain.forward_backward)``, recomputed from the inputs: the forward pass is fast, the
backward one as slow as the reference's (its forward pass included).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl

try:  # the Triton backend's barrier and compiler parameters; absent, the kernel runs interpreted only
    from jax.experimental.pallas import triton as plgpu
except ImportError:  # pragma: no cover
    plgpu = None

from spffo_jax.inference import chain
from spffo_jax.inference.chain import Posterior

__all__ = ["KERNEL_MAX_OPTIONS", "forward_backward_pallas"]

#: the largest K the kernel takes (a step's [B, K, K] block lives in registers)
KERNEL_MAX_OPTIONS = 16
_NEG_INF = float("-inf")


class _Config(NamedTuple):  # static settings of one build (hashable: custom_vjp's nondiff argument)
    block: int
    unroll: int
    prefetch: bool
    time_major: bool
    num_warps: int | None
    num_stages: int | None
    interpret: bool


# --------------------------------------------------------------------------- kernel body
# Only elementwise ops, reductions over one small axis, broadcast_in_dim, select and loads /
# stores of one step (ref[t] or ref[:, t]) appear below: what the Triton lowering supports.


def _shift(s, tiny):
    """chain._max_shift on [B, K]: (exp(s - max) floored at tiny where possible, max), the max
    replaced by 0 where a whole row is -inf (an impossible step: zeros, which carry the -inf)."""
    peak = jnp.max(s, axis=-1)
    peak = jnp.where(peak > _NEG_INF, peak, 0.0)
    shifted = s - peak[:, None]
    return jnp.where(shifted > _NEG_INF, jnp.maximum(jnp.exp(shifted), tiny), 0.0), peak


def _log_normalised(g):
    """log(g / sum(g)) over K, as chain.forward_backward's log_gamma (an all-zero g stays -inf)."""
    total = jnp.sum(g, axis=-1)
    return jnp.log(g) - jnp.where(total > 0, jnp.log(total), 0.0)[:, None]


def _sweep(count, cfg, load, step, carry):
    """carry = step(i, load(i), carry) for i = 0 .. count-1 (count static).

    `cfg.unroll` steps per loop iteration, every load of the iteration traced (so issued)
    before its arithmetic; with cfg.prefetch the loads of iteration c + 1 go out during c
    (clamped at the last, a harmless repeat). The count % unroll steps left run one by one.
    """
    unroll = cfg.unroll
    full = count // unroll

    def loads(c):
        return [load(c * unroll + u) for u in range(unroll)]

    def compute(c, inputs, carry):
        for u in range(unroll):
            carry = step(c * unroll + u, inputs[u], carry)
        return carry

    if full and cfg.prefetch:
        def body(c, state):
            upcoming = loads(jnp.minimum(c + 1, full - 1))
            return compute(c, state[1], state[0]), upcoming

        carry, _ = lax.fori_loop(0, full, body, (carry, loads(0)))
    elif full:
        carry = lax.fori_loop(0, full, lambda c, carry: compute(c, loads(c), carry), carry)
    if count % unroll:
        carry = lax.fori_loop(full * unroll, count, lambda i, carry: step(i, load(i), carry), carry)
    return carry


def _make_kernel(cfg: _Config, num_steps: int, tiny: float):
    # Step t of a block: ref[t] (time-major) or ref[:, t] (batch-leading), B rows either way.
    def at(ref, t):
        return ref[(t,) if cfg.time_major else (slice(None), t)]

    def put(ref, t, value):
        ref[(t,) if cfg.time_major else (slice(None), t)] = value

    def kernel(init_ref, trans_ref, emit_ref, mask_ref, gamma_ref, xi_ref, ll_ref, alpha_ref):
        # Forward (chain._scaled_forward): alpha_t ∝ (alpha_{t-1} A_t) pi_L(a_t | .), shifted to a
        # largest entry of 1; an invalid step keeps alpha (an identity step). alpha_t goes to
        # alpha_ref for the way back.
        valid0 = at(mask_ref, 0) > 0
        alpha, ll = _shift(init_ref[...] + jnp.where(valid0[:, None], at(emit_ref, 0), 0.0), tiny)
        put(alpha_ref, 0, alpha)

        def forward_load(i):
            return at(trans_ref, i + 1), at(emit_ref, i + 1), at(mask_ref, i + 1)

        def forward_step(i, inputs, carry):
            log_trans, log_emit, valid = inputs[0], inputs[1], inputs[2] > 0
            alpha, ll = carry
            pred = jnp.sum(alpha[:, :, None] * jnp.exp(log_trans), axis=1)
            new, peak = _shift(jnp.log(pred) + log_emit, tiny)
            alpha = jnp.where(valid[:, None], new, alpha)
            put(alpha_ref, i + 1, alpha)
            return alpha, ll + jnp.where(valid, peak, 0.0)

        alpha, ll = _sweep(num_steps - 1, cfg, forward_load, forward_step, (alpha, ll))
        ll_ref[...] = ll + jnp.log(jnp.sum(alpha, axis=-1))
        if not cfg.interpret:
            # The way back reads alpha_ref rows that other threads of this program wrote:
            # __syncthreads makes those global writes visible to the whole block.
            getattr(plgpu, "debug_barrier", lambda: None)()

        # Backward (chain._scaled_backward, RTS form): g_{T-1} = alpha_{T-1} (still in
        # registers), g_{t-1}(i) = alpha_{t-1}(i) sum_j A_t[i, j] g_t(j) / pred_t(j), with
        # pred_t = alpha_{t-1} A_t recomputed from the stored alpha_{t-1} (cheaper than storing it).
        def backward_load(i):
            t = num_steps - 1 - i
            return at(trans_ref, t), at(alpha_ref, t - 1), at(mask_ref, t)

        def backward_step(i, inputs, g):
            t = num_steps - 1 - i
            log_trans, alpha_prev, valid = inputs[0], inputs[1], inputs[2] > 0
            trans = jnp.exp(log_trans)
            pred = jnp.maximum(jnp.sum(alpha_prev[:, :, None] * trans, axis=1), tiny)
            log_gamma = _log_normalised(g)
            put(gamma_ref, t, jnp.where(valid[:, None], log_gamma, _NEG_INF))
            # log xi_t(i, j) = log alpha_{t-1}(i) + log A_t(i, j) + log gamma_t(j) - log pred_t(j)
            log_xi = jnp.log(alpha_prev)[:, :, None] + log_trans + (log_gamma - jnp.log(pred))[:, None, :]
            put(xi_ref, t, jnp.where(valid[:, None, None], log_xi, _NEG_INF))
            back = jnp.sum(trans * (g / pred)[:, None, :], axis=2)
            new = jnp.where((alpha_prev > 0) & (back > 0), jnp.maximum(alpha_prev * back, tiny), 0.0)
            return jnp.where(valid[:, None], new, g)

        g = _sweep(num_steps - 1, cfg, backward_load, backward_step, alpha)
        put(gamma_ref, 0, jnp.where(valid0[:, None], _log_normalised(g), _NEG_INF))
        put(xi_ref, 0, jnp.full(g.shape + g.shape[-1:], _NEG_INF, xi_ref.dtype))

    return kernel


def _compiler_params(cfg: _Config):
    if cfg.interpret or plgpu is None:
        return None
    params = getattr(plgpu, "CompilerParams", None) or getattr(plgpu, "TritonCompilerParams")  # older jax's name
    return params(num_warps=cfg.num_warps, num_stages=cfg.num_stages)


# --------------------------------------------------------------------------- the call


def _next_power_of_two(n: int) -> int:
    return 1 << max(0, (n - 1).bit_length())


def _pad_options(log_init, log_trans, log_emit, num_options: int):
    """Add phantom options up to num_options: impossible at the start, never entered, never
    emitting, so their messages are exact zeros and the real options' arithmetic is unchanged."""
    extra = num_options - log_emit.shape[-1]
    if extra == 0:
        return log_init, log_trans, log_emit
    pad = functools.partial(jnp.pad, constant_values=_NEG_INF)
    return (pad(log_init, ((0, 0), (0, extra))), pad(log_trans, ((0, 0),) * 2 + ((0, extra),) * 2),
            pad(log_emit, ((0, 0), (0, 0), (0, extra))))


def _posterior(cfg: _Config, log_init, log_trans, log_emit, mask) -> Posterior:
    """The kernel on [N, T, K] inputs (checked), padded in K and N, and its outputs unpadded."""
    num_traj, num_steps, num_options = log_emit.shape
    dtype = log_emit.dtype
    padded_k = max(2, _next_power_of_two(num_options))
    log_init, log_trans, log_emit = _pad_options(log_init, log_trans, log_emit, padded_k)
    block = min(cfg.block, _next_power_of_two(num_traj))
    padded_n = -(-num_traj // block) * block
    if padded_n != num_traj:  # empty trajectories (mask all False): finite, then dropped
        extra = padded_n - num_traj
        log_init, log_trans, log_emit, mask = (
            jnp.pad(x, ((0, extra),) + ((0, 0),) * (x.ndim - 1)) for x in (log_init, log_trans, log_emit, mask))
    mask = mask.astype(jnp.int32)

    steps = (log_trans, log_emit, mask)
    if cfg.time_major:
        steps = tuple(jnp.moveaxis(x, 1, 0) for x in steps)

    def spec(shape):  # the block of one program: B trajectories, every step
        if cfg.time_major:
            return pl.BlockSpec((shape[0], block) + shape[2:], lambda i: (0, i) + (0,) * (len(shape) - 2))
        return pl.BlockSpec((block,) + shape[1:], lambda i: (i,) + (0,) * (len(shape) - 1))

    step_shape = steps[1].shape  # [T, N, K] or [N, T, K]
    out_shapes = (step_shape, step_shape + (padded_k,), (padded_n,), step_shape)  # gamma, xi, ll, alpha
    gamma, xi, log_lik, _ = pl.pallas_call(
        _make_kernel(cfg, num_steps, float(jnp.finfo(dtype).tiny)),
        grid=(padded_n // block,),
        in_specs=[pl.BlockSpec((block, padded_k), lambda i: (i, 0))] + [spec(x.shape) for x in steps],
        out_specs=[spec(s) if len(s) > 1 else pl.BlockSpec((block,), lambda i: (i,)) for s in out_shapes],
        out_shape=[jax.ShapeDtypeStruct(s, dtype) for s in out_shapes],
        interpret=cfg.interpret,
        compiler_params=_compiler_params(cfg),
        name="spffo_forward_backward",
    )(log_init, *steps)
    if cfg.time_major:
        gamma, xi = jnp.moveaxis(gamma, 0, 1), jnp.moveaxis(xi, 0, 1)
    k = num_options
    return Posterior(gamma[:num_traj, :, :k], xi[:num_traj, :, :k, :k], log_lik[:num_traj])


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _forward_backward(cfg, log_init, log_trans, log_emit, mask):
    return _posterior(cfg, log_init, log_trans, log_emit, mask)


def _forward_backward_fwd(cfg, log_init, log_trans, log_emit, mask):
    return _posterior(cfg, log_init, log_trans, log_emit, mask), (log_init, log_trans, log_emit, mask)


def _forward_backward_bwd(cfg, residuals, cotangent):
    # The sequential reference's VJP, recomputed from the inputs (the kernel stores no tape).
    log_init, log_trans, log_emit, mask = residuals
    reference = jax.vmap(chain.forward_backward)
    _, vjp = jax.vjp(lambda a, b, c: reference(a, b, c, mask), log_init, log_trans, log_emit)
    return (*vjp(Posterior(*cotangent)), None)


_forward_backward.defvjp(_forward_backward_fwd, _forward_backward_bwd)


def _check(log_init, log_trans, log_emit, mask) -> None:
    """Shape, K and dtype errors at trace time, naming the argument and what was expected."""
    if log_emit.ndim != 3:
        raise ValueError(f"log_emit must be [N, T, K] (a batch of trajectories); got shape {tuple(log_emit.shape)}")
    n, t, k = log_emit.shape
    if n < 1 or t < 1 or k < 1:
        raise ValueError(f"log_emit of shape {(n, t, k)}: N, T and K must be at least 1")
    expected = {"log_init": (n, k), "log_trans": (n, t, k, k), "mask": (n, t)}
    for name, arr in (("log_init", log_init), ("log_trans", log_trans), ("mask", mask)):
        if tuple(arr.shape) != expected[name]:
            raise ValueError(f"{name} has shape {tuple(arr.shape)}, expected {expected[name]} given log_emit "
                             f"of shape {(n, t, k)} (N={n}, T={t}, K={k})")
    if k > KERNEL_MAX_OPTIONS:
        raise ValueError(f"forward_backward_pallas supports K <= {KERNEL_MAX_OPTIONS} options (a step's [B, K, K] "
                         f"block lives in registers); got K={k}: use jax.vmap(chain.forward_backward)")
    for name, arr in (("log_init", log_init), ("log_trans", log_trans), ("log_emit", log_emit)):
        if not jnp.issubdtype(arr.dtype, jnp.floating):
            raise ValueError(f"{name} must be floating point, got {arr.dtype}")


def forward_backward_pallas(
    log_init, log_trans, log_emit, mask, *, block: int = 32, unroll: int = 4, prefetch: bool = False,
    time_major: bool = False, num_warps: int | None = None, num_stages: int | None = None,
    interpret: bool | None = None,
) -> Posterior:
    """The SPFFO E-step of a batch in one Pallas kernel: ``jax.vmap(chain.forward_backward)``'s result.

    log_init[N, K], log_trans[N, T, K, K] (row t = 0 ignored), log_emit[N, T, K], mask[N, T]
    (valid steps first): chain.py's conventions per trajectory. Returns a `Posterior` with
    batch-leading fields: log_gamma[N, T, K] and log_xi[N, T, K, K], -inf on padded steps and
    at xi's t = 0, log_likelihood[N]. Computed in the inputs' floating dtype.

    block: trajectories per program, a power of two (capped at N's next power of two).
    unroll: steps per loop iteration; prefetch: load the next iteration's steps during this one.
    time_major: transpose to [T, N, ...] outside the kernel (coalesced step loads) or not.
    num_warps, num_stages: Triton's (None: its defaults, 4 warps). interpret: run the kernel in
    Pallas' interpreter; None interprets unless JAX's default backend is a GPU (on a CPU the
    interpreter is a fallback, 0.7-1x the speed of jax.vmap(chain.forward_backward) there).

    Gradients: the VJP of ``jax.vmap(chain.forward_backward)``, recomputed in the backward pass,
    so only the forward pass is fast.
    """
    log_init, log_trans, log_emit, mask = (jnp.asarray(x) for x in (log_init, log_trans, log_emit, mask))
    _check(log_init, log_trans, log_emit, mask)
    if not (isinstance(block, int) and block >= 1 and block & (block - 1) == 0):
        raise ValueError(f"block must be a power of two >= 1 (Triton's tensor sizes are), got {block!r}")
    if not (isinstance(unroll, int) and unroll >= 1):
        raise ValueError(f"unroll must be a positive integer, got {unroll!r}")
    dtype = jnp.result_type(log_init.dtype, log_trans.dtype, log_emit.dtype)
    interpret = jax.default_backend() != "gpu" if interpret is None else bool(interpret)
    cfg = _Config(block, unroll, bool(prefetch), bool(time_major), num_warps, num_stages, interpret)
    return _forward_backward(cfg, log_init.astype(dtype), log_trans.astype(dtype), log_emit.astype(dtype),
                             mask.astype(bool))
