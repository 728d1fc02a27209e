"""What is timed: the inputs, the JAX E-steps, dynamax's smoother and one SPFFO EM train step.

Every E-step candidate is timed as jit(vmap(per-trajectory function)) returning gamma[N, T, K]
and xi[N, T, K, K] as probabilities, xi[:, t] for the pair (t - 1, t).
"""

from __future__ import annotations

import contextlib
import functools
import importlib.util
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from bench.machine import pkg_version
from bench.spec import BLOCK_SIZES, finish_row, log, new_row, time_repeated


# --------------------------------------------------------------------------- inputs


def make_inputs(key, num_traj: int, num_steps: int, num_options: int):
    """Random but valid chain potentials, float32, generated on JAX's device (not timed).

    Transitions and the start distribution are log-softmax normalised; emissions are
    log-likelihoods of magnitude 1..10, as a diagonal Gaussian over a few action dims gives.
    """

    @jax.jit
    def _make(key):
        k_init, k_trans, k_emit = jax.random.split(key, 3)
        shape = (num_traj, num_steps, num_options)
        log_init = jax.nn.log_softmax(jax.random.normal(k_init, (num_traj, num_options)), axis=-1)
        log_trans = jax.nn.log_softmax(2.0 * jax.random.normal(k_trans, shape + (num_options,)), axis=-1)
        log_emit = -jax.random.uniform(k_emit, shape, minval=1.0, maxval=10.0)
        mask = jnp.ones((num_traj, num_steps), bool)
        return log_init, log_trans, log_emit, mask

    return jax.block_until_ready(_make(key))


def estimated_peak_bytes(num_traj: int, num_steps: int, num_options: int) -> int:
    """Rough peak memory of one row: inputs, xi of the candidate and of the reference, and
    XLA's time-major copies of the transitions (about six [N,T,K,K] float32 arrays)."""
    return 6 * num_traj * num_steps * num_options * num_options * 4


# --------------------------------------------------------------------------- JAX E-steps


def load_inference():
    """spffo_jax.inference's E-steps by candidate name, or None where the module is not there.
    A name whose function this checkout lacks (an older one) is left out."""
    try:
        from spffo_jax.inference import chain as inference
    except ImportError as err:
        log(f"spffo_jax.inference not available: {err}")
        return None
    try:  # the associative scan's own module (since 2026-12-24; chain.py held it before)
        from spffo_jax.inference import parallel
    except ImportError:
        parallel = inference

    def matmul_form(*args):
        # Traced with the unrolled product switched off: the matrix-product form at every K.
        saved, parallel._UNROLL_MAX_OPTIONS = parallel._UNROLL_MAX_OPTIONS, 0
        try:
            return parallel.forward_backward_parallel(*args)
        finally:
            parallel._UNROLL_MAX_OPTIONS = saved

    found = {
        "jax_seq": inference.forward_backward,
        "jax_seq_log": getattr(inference, "forward_backward_log", None),
        "jax_par": parallel.forward_backward_parallel,
        "jax_par_reduce": matmul_form,
        **{f"jax_par_blk{b}": functools.partial(parallel.forward_backward_parallel, block_size=b) for b in BLOCK_SIZES},
    }
    return {name: fn for name, fn in found.items() if fn is not None}


def posterior_probs(post):
    """(gamma[N,T,K], xi[N,T,K,K]) as probabilities from a spffo Posterior."""
    return jnp.exp(post.log_gamma), jnp.exp(post.log_xi)


def bench_jax(name: str, size, batched_fn, args, reference, opts) -> tuple[dict, tuple | None]:
    """Compile (timed apart), warm up, time; compare gamma/xi with the reference posterior.

    batched_fn(*args) -> (gamma, xi) as probabilities, xi[:, t] for the pair (t-1, t), t >= 1.
    """
    row = new_row(name, size)
    jitted = jax.jit(batched_fn)
    start = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    row["compile_s"] = time.perf_counter() - start
    out = jax.block_until_ready(compiled(*args))  # first run: allocations, autotuning
    times = time_repeated(lambda: compiled(*args), jax.block_until_ready, opts.min_repeats, opts.repeats, opts.budget)
    row["repeats"] = len(times)
    finish_row(row, statistics.median(times))
    if reference is not None:
        ref_gamma, ref_xi = reference
        row["gamma_max_abs_diff"] = float(jnp.max(jnp.abs(out[0] - ref_gamma)))
        row["xi_max_abs_diff"] = float(jnp.max(jnp.abs(out[1][:, 1:] - ref_xi[:, 1:])))
    return row, out


def seq_or_par(fb):
    """jax.vmap of a spffo E-step, returning probabilities so every candidate outputs the same."""

    def batched(log_init, log_trans, log_emit, mask):
        return posterior_probs(jax.vmap(fb)(log_init, log_trans, log_emit, mask))

    return batched


# --------------------------------------------------------------------------- dynamax


def load_dynamax():
    """dynamax's HMM inference module, without importing the rest of dynamax.

    `import dynamax.hidden_markov_model` imports every HMM model class, which need
    tensorflow-probability (tfp-nightly, dm-tree, ...). The inference functions need only
    jax and jaxtyping, so the module file is loaded on its own: the code that runs is the
    same. dynamax's package __init__ also sets jax_default_matmul_precision='float32' for the
    whole process; that is undone here so it does not slow the other candidates (the MLP of
    the EM step in particular), and re-applied around dynamax's own calls.
    Returns (module, note) or (None, why).
    """
    before = getattr(jax.config, "jax_default_matmul_precision", None)
    try:
        import dynamax  # noqa: F401  (the package root: version and warning filters only)

        path = Path(dynamax.__path__[0]) / "hidden_markov_model" / "inference.py"
        if path.is_file():
            spec = importlib.util.spec_from_file_location("_dynamax_hmm_inference", path)
            module = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(module)
        else:  # another layout: the ordinary import (needs tensorflow-probability)
            from dynamax.hidden_markov_model import inference as module
        return module, f"dynamax {pkg_version('dynamax')}"
    except Exception as err:  # not installed, or its imports fail on this jax
        return None, f"dynamax not available: {type(err).__name__}: {err}"
    finally:
        if getattr(jax.config, "jax_default_matmul_precision", None) != before:
            jax.config.update("jax_default_matmul_precision", before)


def dynamax_inputs(log_init, log_trans, log_emit, mask):
    """dynamax works in probability space: initial_probs[K], transition_matrix[T-1,K,K] with
    transition_matrix[t][i, j] = p(z_{t+1}=j | z_t=i), i.e. our exp(log_trans[t+1]), and
    log_likelihoods[T,K]. The exp is done once here, untimed: a softmax policy head hands out
    probabilities as cheaply as log-probabilities, so this favours dynamax if anything."""
    probs = jax.jit(lambda a, b: (jnp.exp(a), jnp.exp(b[:, 1:])))(log_init, log_trans)
    return jax.block_until_ready((probs[0], probs[1], log_emit))


def _matmul_precision(name: str):
    ctx = getattr(jax, "default_matmul_precision", None)
    return ctx(name) if ctx is not None else contextlib.nullcontext()


def dynamax_batched(module):
    def one(init_probs, trans_probs, log_lik):
        # compute_trans_probs defaults to True; passing it would trace it (dynamax 1.0.3 does not mark it static).
        post = module.hmm_smoother(init_probs, trans_probs, log_lik)
        return post.smoothed_probs, post.trans_probs  # trans_probs[t] = p(z_t, z_{t+1} | data)

    def batched(init_probs, trans_probs, log_lik):
        # dynamax runs under the precision its import asks for, as in a program that uses it.
        with _matmul_precision("float32"):
            gamma, xi_pairs = jax.vmap(one)(init_probs, trans_probs, log_lik)
        # Align with spffo: xi[:, t] is the pair (t-1, t); row 0 unused.
        xi = jnp.concatenate([jnp.zeros_like(xi_pairs[:, :1]), xi_pairs], axis=1)
        return gamma, xi

    return batched


def dynamax_log_batched(module):
    """dynamax's smoother handed the JAX E-steps' inputs: log-potentials, exponentiated inside
    the timed call (the same contract as `jax_seq`'s, less the log of xi it returns)."""
    inner = dynamax_batched(module)

    def batched(log_init, log_trans, log_emit, mask):
        del mask  # every step is valid in the benchmark's inputs
        return inner(jnp.exp(log_init), jnp.exp(log_trans[:, 1:]), log_emit)

    return batched


# --------------------------------------------------------------------------- EM train step


EM_VARIANTS = {  # row name -> Config overrides
    "em_train_step": {"parallel_inference": False},
    "em_train_step_parallel": {"parallel_inference": True},
    "em_train_step_parallel_no_usage": {"parallel_inference": True, "min_usage": None},
}


def bench_em_step(opts, name: str) -> dict:
    """One full SPFFO EM train step (E-step, M-step update, dual update) at 64 x 1000,
    obs 17, act 6, K=4, MLP 2x256: compile (first call) and median ms per step, with the
    sequential or the associative-scan E-step, and with the option-usage constraint (on by
    default; it differentiates a second E-step) or without it."""
    size = (64, 1000, 4)
    extra = EM_VARIANTS[name]
    label = "SPFFO EM train step (64 traj x 1000 steps, K=4, MLP 2x256), " + ", ".join(f"{k}={v}" for k, v in extra.items())
    row = new_row(name, size, label=label)
    try:
        from spffo_jax import spffo
        from spffo_jax.data import Demonstrations

        cfg = spffo.Config(num_options=4, hidden_sizes=(256, 256), batch_size=64, **extra)
        rng = np.random.default_rng(0)
        num_traj, num_steps, _ = size
        ds = Demonstrations(
            obs=rng.standard_normal((num_traj, num_steps, 17)).astype(np.float32),
            act=np.tanh(rng.standard_normal((num_traj, num_steps, 6))).astype(np.float32),
            mask=np.ones((num_traj, num_steps), bool),
            mode=None,
            reward=None,
            meta={},
        )
        state = spffo.init_state(cfg, ds, jax.random.PRNGKey(0))
        train_step = spffo.make_train_step(cfg)
        batch = spffo.make_batch(ds, np.arange(num_traj))
    except (ImportError, AttributeError, TypeError) as err:  # TypeError: Config lacks a field
        row.update(status="not available", note=f"{type(err).__name__}: {err}")
        return row

    # The step may donate its state, so each call consumes the previous call's output.
    holder = {"state": state}

    def one_step():
        holder["state"], metrics = train_step(holder["state"], batch)
        return holder["state"], metrics

    start = time.perf_counter()
    jax.block_until_ready(one_step())
    row["compile_s"] = time.perf_counter() - start  # first call: trace + compile + one step
    jax.block_until_ready(one_step())
    times = time_repeated(one_step, jax.block_until_ready, opts.min_repeats, max(opts.repeats, 10), opts.budget)
    row["repeats"] = len(times)
    finish_row(row, statistics.median(times))
    row["note"] = "compile_s is the first call (trace + compile + one step)"
    return row
