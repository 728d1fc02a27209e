"""Benchmark of the SPFFO E-step (full forward-backward: gamma AND xi) and of one EM train step.

    .venv/bin/python experiments/bench_inference.py --out results            # full grid
    .venv/bin/python experiments/bench_inference.py --out results --quick    # CPU smoke run
    .venv/bin/python experiments/bench_inference.py --out results --sizes 64x1000x4 1024x10000x8

Candidates, each computing gamma[T,K] and xi[T,K,K] of every trajectory (DESIGN.md 7):
  jax_seq        jit(vmap(spffo_jax.inference.forward_backward))            lax.scan over time
  jax_par        jit(vmap(spffo_jax.inference.forward_backward_parallel))   lax.associative_scan
  jax_par_reduce the same with the log-semiring product as a [..., K, K, K] reduction instead of
                 the unrolled elementwise form the library uses for K <= 8 (an implementation choice)
  jax_par_blkB   forward_backward_parallel(..., block_size=B) for B in 8, 16, 32, 64: B sequential
                 steps inside blocks, the associative scan over the T / B block totals only
  dynamax        jit(vmap(dynamax hmm_smoother, compute_trans_probs=True))   scaled probability space
  numpy_loop     per-trajectory python loop over t in log space (how reference code does it)
  torch_loop     per-trajectory python loop over t with torch ops and logsumexp, in the style of
                 Option-GAIL's model/option_policy.py log_alpha_beta (on the GPU when there is one)
  torch_batched  the same torch loop batched over the N trajectories (an extra, stronger anchor)

The python loops are slow, so they are timed on a few trajectories and extrapolated linearly
to N (their cost is per trajectory by construction); rows say "extrapolated from n".
Results go to OUT/bench_inference_<cpu|gpu>.json and .md, named by device so that a CPU run
and a GPU run do not overwrite each other.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import functools
import importlib.util
import json
import os
import platform
import statistics
import sys
import time
import traceback
from pathlib import Path

import numpy as np

import jax
import jax.numpy as jnp

# `python experiments/bench_inference.py` puts experiments/ on sys.path, not the repository root.
REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

FULL_SIZES = [(n, t, k) for n in (64, 1024) for t in (1000, 10000) for k in (2, 4, 8)]
# Small enough for a 2-core CPU in a few minutes, still covering K and a long horizon.
QUICK_SIZES = [(64, 1000, 2), (64, 1000, 4), (64, 1000, 8), (256, 1000, 4), (16, 10000, 4)]

BLOCK_SIZES = (8, 16, 32, 64)
JAX_CANDIDATES = ("jax_seq", "jax_par", "jax_par_reduce", *(f"jax_par_blk{b}" for b in BLOCK_SIZES))
CANDIDATES = (*JAX_CANDIDATES, "dynamax", "numpy_loop", "torch_loop", "torch_batched")
SLOW_LOOPS = ("numpy_loop", "torch_loop", "torch_batched")
LABELS = {
    "jax_seq": "JAX sequential",
    "jax_par": "JAX parallel",
    "jax_par_reduce": "JAX parallel (reduce form)",
    **{f"jax_par_blk{b}": f"JAX parallel, blocks of {b}" for b in BLOCK_SIZES},
    "dynamax": "dynamax hmm_smoother",
    "numpy_loop": "NumPy loop",
    "torch_loop": "PyTorch loop",
    "torch_batched": "PyTorch loop, batched",
}
GAMMA_TOL = 1e-3  # max abs difference of probabilities against jax_seq


def log(msg: str) -> None:
    print(msg, flush=True)


# --------------------------------------------------------------------------- machine


def device_tag() -> str:
    """'gpu' on CUDA/ROCm, else JAX's backend name ('cpu', 'tpu'): the suffix of the output files."""
    backend = jax.default_backend()
    return "gpu" if backend in ("gpu", "cuda", "rocm") else backend


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def available_memory_bytes() -> int | None:
    """Memory the benchmark may fill on JAX's device: the allocator's limit on an accelerator,
    MemAvailable on the host."""
    dev = jax.devices()[0]
    if dev.platform != "cpu":
        try:
            return int(dev.memory_stats()["bytes_limit"])
        except Exception:
            return None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def machine_info(torch_mod) -> dict:
    info = {
        "node": platform.node(),
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": getattr(jax.lib, "__version__", None) or _pkg_version("jaxlib"),
        "jax_backend": jax.default_backend(),
        "jax_devices": [d.device_kind for d in jax.devices()],
        "numpy": np.__version__,
        "torch": getattr(torch_mod, "__version__", None),
        "torch_device": None,
        "dynamax": _pkg_version("dynamax"),
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        # Other work on the machine skews CPU timings (2-core developer VMs are shared).
        "load_average_at_start": _load_average(),
    }
    if torch_mod is not None:
        dev = torch_device(torch_mod)
        info["torch_device"] = torch_mod.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu"
    return info


def _load_average():
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def _pkg_version(name: str) -> str | None:
    try:
        from importlib.metadata import version

        return version(name)
    except Exception:
        return None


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


# --------------------------------------------------------------------------- timing


def time_repeated(call, sync, min_repeats: int, max_repeats: int, budget_s: float) -> list[float]:
    """Wall times of `call()` (already warm), each ended by `sync(result)`: at least
    min_repeats, then more until budget_s is spent or max_repeats is reached. A row whose
    calls are very slow (a CPU run of the largest sizes) stops once 10 x budget_s is spent,
    after at least one call, so the full grid stays feasible on a small machine."""
    times: list[float] = []
    spent = 0.0
    while len(times) < max_repeats and (len(times) < min_repeats or spent < budget_s):
        if times and spent >= 10 * budget_s:
            break
        start = time.perf_counter()
        sync(call())
        elapsed = time.perf_counter() - start
        times.append(elapsed)
        spent += elapsed
    return times


def new_row(name: str, size, **extra) -> dict:
    num_traj, num_steps, num_options = size
    row = {
        "candidate": name,
        "label": LABELS.get(name, name),
        "N": num_traj,
        "T": num_steps,
        "K": num_options,
        "status": "ok",
        "ms_per_call": None,
        "steps_per_s": None,
        "compile_s": None,
        "repeats": 0,
        "timed_trajectories": num_traj,
        "extrapolated": False,
        "gamma_max_abs_diff": None,
        "xi_max_abs_diff": None,
        "gamma_max_abs_diff_f64": None,
        "note": "",
    }
    row.update(extra)
    return row


def finish_row(row: dict, seconds_for_all_n: float) -> dict:
    row["ms_per_call"] = 1e3 * seconds_for_all_n
    row["steps_per_s"] = row["N"] * row["T"] / seconds_for_all_n
    return row


# --------------------------------------------------------------------------- JAX candidates


def load_inference():
    """spffo_jax.inference's two E-steps, or None where the module is not there yet."""
    try:
        from spffo_jax import inference

        def reduce_form(*args):
            # Traced with the unrolled product switched off: the alternative implementation.
            saved, inference._UNROLL_MAX_OPTIONS = inference._UNROLL_MAX_OPTIONS, 0
            try:
                return inference.forward_backward_parallel(*args)
            finally:
                inference._UNROLL_MAX_OPTIONS = saved

        return {
            "jax_seq": inference.forward_backward,
            "jax_par": inference.forward_backward_parallel,
            "jax_par_reduce": reduce_form,
            **{f"jax_par_blk{b}": functools.partial(inference.forward_backward_parallel, block_size=b) for b in BLOCK_SIZES},
        }
    except (ImportError, AttributeError) as err:
        log(f"spffo_jax.inference not available: {err}")
        return None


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
        return module, f"dynamax {_pkg_version('dynamax')}"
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


# --------------------------------------------------------------------------- NumPy loop


def _np_logsumexp(x: np.ndarray, axis: int) -> np.ndarray:
    peak = np.max(x, axis=axis, keepdims=True)
    return np.squeeze(peak, axis) + np.log(np.sum(np.exp(x - peak), axis=axis))


def _np_softmax(x: np.ndarray, axis) -> np.ndarray:
    z = np.exp(x - np.max(x, axis=axis, keepdims=True))
    return z / np.sum(z, axis=axis, keepdims=True)


def numpy_forward_backward(log_init, log_trans, log_emit):
    """One trajectory, python loop over t in log space, as reference implementations do.

    Unnormalised log alpha / log beta (like Option-GAIL's log_alpha_beta); gamma and xi are
    normalised per step (softmax), which keeps them accurate where alpha+beta is large.
    Runs in the dtype of its inputs (float32 when timed, float64 for the accuracy reference).
    """
    num_steps, num_options = log_emit.shape
    log_alpha = np.empty((num_steps, num_options), log_emit.dtype)
    log_beta = np.zeros((num_steps, num_options), log_emit.dtype)
    log_alpha[0] = log_init + log_emit[0]
    for t in range(1, num_steps):
        log_alpha[t] = _np_logsumexp(log_alpha[t - 1][:, None] + log_trans[t], axis=0) + log_emit[t]
    for t in range(num_steps - 1, 0, -1):
        log_beta[t - 1] = _np_logsumexp(log_trans[t] + (log_emit[t] + log_beta[t])[None, :], axis=1)
    gamma = _np_softmax(log_alpha + log_beta, axis=-1)
    pair = log_alpha[:-1, :, None] + log_trans[1:] + (log_emit[1:] + log_beta[1:])[:, None, :]
    xi = _np_softmax(pair, axis=(1, 2))
    log_lik = _np_logsumexp(log_alpha[-1], axis=0)
    return gamma, xi, log_lik


# --------------------------------------------------------------------------- PyTorch loops


def load_torch():
    try:
        import torch

        return torch
    except Exception as err:
        log(f"torch not available: {type(err).__name__}: {err}")
        return None


def torch_device(torch):
    """The GPU when JAX runs on one (same device for the comparison), else the CPU."""
    if device_tag() == "gpu" and torch.cuda.is_available():
        return torch.device("cuda")
    return torch.device("cpu")


def torch_sync(torch, device):
    if device.type == "cuda":
        return lambda _=None: torch.cuda.synchronize(device)
    return lambda _=None: None


def torch_forward_backward(torch, log_init, log_trans, log_emit):
    """Option-GAIL style: python loop over t, torch ops per step, logsumexp, lists + stack.

    Time-major: log_init[..., K], log_trans[T, ..., K, K], log_emit[T, ..., K], where `...`
    is empty for one trajectory (Option-GAIL's case) and N for the batched variant.
    Returns gamma[T, ..., K], xi[T-1, ..., K, K] (pairs (t-1, t)) and log p(tau).
    """
    num_steps = log_emit.shape[0]
    alphas = [log_init + log_emit[0]]
    for t in range(1, num_steps):
        alphas.append((alphas[-1].unsqueeze(-1) + log_trans[t]).logsumexp(dim=-2) + log_emit[t])
    betas = [torch.zeros_like(log_init)]
    for t in range(num_steps - 1, 0, -1):
        betas.append(((betas[-1] + log_emit[t]).unsqueeze(-2) + log_trans[t]).logsumexp(dim=-1))
    betas.reverse()
    log_alpha = torch.stack(alphas)
    log_beta = torch.stack(betas)
    gamma = (log_alpha + log_beta).softmax(dim=-1)
    pair = log_alpha[:-1].unsqueeze(-1) + log_trans[1:] + (log_emit[1:] + log_beta[1:]).unsqueeze(-2)
    num_options = log_emit.shape[-1]
    xi = pair.flatten(-2).softmax(dim=-1).unflatten(-1, (num_options, num_options))
    return gamma, xi, log_alpha[-1].logsumexp(dim=-1)


def to_torch(torch, x, device):
    """A JAX array as a torch tensor on `device` (untimed). DLPack shares the buffer when
    both sit on the same device, which matters at 1024 x 10000 x 8 (2.6 GB of transitions)."""
    try:
        tensor = torch.from_dlpack(x)
        if tensor.device == device:
            return tensor
    except Exception:
        pass
    return torch.from_numpy(np.array(x)).to(device)


# --------------------------------------------------------------------------- loop benchmarks


def loop_subset(inputs, count: int):
    """The first `count` trajectories of the inputs as float32 NumPy arrays (untimed)."""
    log_init, log_trans, log_emit, _ = inputs
    return tuple(np.array(x[:count]) for x in (log_init, log_trans, log_emit))


def compare_with(row: dict, gamma: np.ndarray, xi: np.ndarray, reference, truth64) -> None:
    """Fill the diff columns from the first n trajectories of the reference posteriors."""
    n = gamma.shape[0]
    if reference is not None:
        ref_gamma = np.asarray(reference[0][:n])
        ref_xi = np.asarray(reference[1][:n, 1:])
        row["gamma_max_abs_diff"] = float(np.max(np.abs(gamma - ref_gamma)))
        row["xi_max_abs_diff"] = float(np.max(np.abs(xi - ref_xi)))
    if truth64 is not None:
        m = min(n, truth64.shape[0])
        row["gamma_max_abs_diff_f64"] = float(np.max(np.abs(gamma[:m] - truth64[:m])))


def per_trajectory(name, size, run_one, sync, subset) -> tuple[dict, tuple[np.ndarray, np.ndarray]]:
    """Time run_one(i) on each trajectory of the subset once (after a warm-up call on the
    first) and extrapolate the median per-trajectory time to all N trajectories."""
    count = subset[0].shape[0]
    row = new_row(name, size, timed_trajectories=count, extrapolated=count < size[0])
    start = time.perf_counter()
    sync(run_one(0))  # warm-up: allocator, CUDA kernels, caches
    row["compile_s"] = time.perf_counter() - start  # no compiler here: the first call's time
    times, gammas, xis = [], [], []
    for i in range(count):
        start = time.perf_counter()
        gamma, xi, _ = run_one(i)
        sync()
        times.append(time.perf_counter() - start)
        gammas.append(gamma)
        xis.append(xi)
    row["repeats"] = count
    finish_row(row, statistics.median(times) * size[0])
    if row["extrapolated"]:
        row["note"] = f"extrapolated from {count} trajectories"
    return row, (np.stack([to_numpy(g) for g in gammas]), np.stack([to_numpy(x) for x in xis]))


def to_numpy(x) -> np.ndarray:
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def bench_numpy_loop(size, subset):
    log_init, log_trans, log_emit = subset
    return per_trajectory(
        "numpy_loop", size,
        lambda i: numpy_forward_backward(log_init[i], log_trans[i], log_emit[i]),
        lambda _=None: None, subset,
    )


def bench_torch_loop(torch, size, subset):
    device = torch_device(torch)
    sync = torch_sync(torch, device)
    tensors = [torch.from_numpy(x).to(device) for x in subset]
    with torch.no_grad():
        row, out = per_trajectory(
            "torch_loop", size,
            lambda i: torch_forward_backward(torch, tensors[0][i], tensors[1][i], tensors[2][i]),
            sync, subset,
        )
    row["note"] = (row["note"] + f"; torch on {device.type}").lstrip("; ")
    return row, out


def bench_torch_batched(torch, size, inputs, opts):
    """All N trajectories in one loop over t; timed whole (no extrapolation).

    The inputs are laid out time-major and contiguous first (untimed), as a careful batched
    implementation would: each step then reads one contiguous [N,K,K] block, which on a
    CPU is 2-3x faster than a strided slice of the batch-major array.
    """
    device = torch_device(torch)
    sync = torch_sync(torch, device)
    log_init, log_trans, log_emit = (to_torch(torch, x, device) for x in inputs[:3])
    log_trans = log_trans.transpose(0, 1).contiguous()  # [T, N, K, K]
    log_emit = log_emit.transpose(0, 1).contiguous()  # [T, N, K]
    sync()
    row = new_row("torch_batched", size, note=f"torch on {device.type}")
    with torch.no_grad():
        run = lambda: torch_forward_backward(torch, log_init, log_trans, log_emit)  # noqa: E731
        start = time.perf_counter()
        out = run()
        sync()
        row["compile_s"] = time.perf_counter() - start
        # Slow rows get the minimum of repeats; each one is a full loop over T.
        times = time_repeated(run, sync, min(opts.min_repeats, 2), opts.repeats, opts.budget)
    row["repeats"] = len(times)
    finish_row(row, statistics.median(times))
    return row, out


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


# --------------------------------------------------------------------------- one size


def run_size(size, key, opts, deps, rows, deadline) -> None:
    """Every candidate on fresh inputs of one size; appends rows (one progress line each)."""
    num_traj, num_steps, num_options = size
    wanted = opts.candidates

    def emit(row):
        rows.append(row)
        log(format_progress(row, opts.start_time))

    limit = available_memory_bytes()
    need = estimated_peak_bytes(*size)
    if limit is not None and need > 0.8 * limit:
        for name in wanted:
            emit(new_row(name, size, status="skipped",
                         note=f"needs ~{need / 2**30:.1f} GiB, device has {limit / 2**30:.1f} GiB"))
        return

    inputs = make_inputs(key, *size)
    reference = None  # (gamma, xi) of jax_seq, or of the NumPy loop when spffo is absent
    truth64 = None

    # The float64 NumPy run of the loop subset: ground truth for the accuracy column (untimed).
    loop_n = min(num_traj, opts.loop_trajectories)
    subset = loop_subset(inputs, loop_n) if any(c in wanted for c in SLOW_LOOPS) or opts.f64_check else None
    if subset is not None and opts.f64_check:
        truth64 = np.stack([numpy_forward_backward(*(x[i].astype(np.float64) for x in subset))[0] for i in range(loop_n)])

    for name in JAX_CANDIDATES:
        if name not in wanted:
            continue
        if deps["inference"] is None:
            emit(new_row(name, size, status="not available", note="spffo_jax.inference missing"))
            continue
        row, out = guarded(name, size, lambda: bench_jax(name, size, seq_or_par(deps["inference"][name]), inputs, reference, opts))
        if out is not None:
            add_f64_diff(row, out[0], truth64)
            if name == "jax_seq":
                reference = out
            del out
        emit(row)

    if "dynamax" in wanted:
        if deps["dynamax"] is None:
            emit(new_row("dynamax", size, status="not available", note=deps["dynamax_note"]))
        else:
            def _dyn():
                dyn_args = dynamax_inputs(*inputs)
                return bench_jax("dynamax", size, dynamax_batched(deps["dynamax"]), dyn_args, reference, opts)

            row, out = guarded("dynamax", size, _dyn)
            if out is not None:
                add_f64_diff(row, out[0], truth64)
                del out
            emit(row)

    for name in SLOW_LOOPS:
        if name not in wanted:
            continue
        if time.perf_counter() > deadline:
            emit(new_row(name, size, status="skipped", note="--max-seconds exceeded"))
            continue
        if name.startswith("torch") and deps["torch"] is None:
            emit(new_row(name, size, status="not available", note="torch not installed"))
            continue
        if name == "numpy_loop":
            row, out = guarded(name, size, lambda: bench_numpy_loop(size, subset))
        elif name == "torch_loop":
            row, out = guarded(name, size, lambda: bench_torch_loop(deps["torch"], size, subset))
        else:
            row, out = guarded(name, size, lambda: torch_batched_checked(deps["torch"], size, inputs, opts, loop_n))
        if out is not None:
            gamma, xi = out
            compare_with(row, gamma, xi, reference, truth64)
            if reference is None and name == "numpy_loop":
                reference = (gamma, np.concatenate([np.zeros_like(xi[:, :1]), xi], axis=1))
                row["note"] = (row["note"] + "; reference for the diffs (spffo missing)").lstrip("; ")
        emit(row)
    del inputs, reference, subset


def torch_batched_checked(torch, size, inputs, opts, loop_n):
    """Run the batched torch loop and hand back the first loop_n trajectories for the diffs."""
    row, (gamma, xi, _) = bench_torch_batched(torch, size, inputs, opts)
    # Back to trajectory-major [n, T, ...] for the comparison.
    return row, (to_numpy(gamma[:, :loop_n].transpose(0, 1)), to_numpy(xi[:, :loop_n].transpose(0, 1)))


def add_f64_diff(row: dict, gamma, truth64) -> None:
    if truth64 is not None:
        row["gamma_max_abs_diff_f64"] = float(np.max(np.abs(np.asarray(gamma[: truth64.shape[0]]) - truth64)))


def guarded(name, size, fn):
    """Run one candidate; a failure (out of memory, an API change) becomes a 'failed' row so
    the remaining rows and the output files still get written."""
    try:
        return fn()
    except Exception as err:
        message = f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"[:300]
        traceback.print_exc(limit=3)
        return new_row(name, size, status="failed", note=message), None


# --------------------------------------------------------------------------- reporting


def format_progress(row: dict, t0: float) -> str:
    head = f"[{time.perf_counter() - t0:7.1f}s] {row['candidate']:<22} N={row['N']:<5} T={row['T']:<6} K={row['K']}"
    if row["status"] != "ok":
        return f"{head}: {row['status']} ({row['note']})"
    parts = [f"{row['ms_per_call']:10.2f} ms/call", f"{row['steps_per_s'] / 1e6:8.3f} M steps/s"]
    if row["compile_s"] is not None:
        parts.append(f"warm-up {row['compile_s']:.2f}s")
    if row["gamma_max_abs_diff"] is not None:
        parts.append(f"max|dgamma| {row['gamma_max_abs_diff']:.1e}")
    if row["note"]:
        parts.append(row["note"])
    return f"{head}: " + ", ".join(parts)


def fmt_rate(row: dict | None) -> str:
    if row is None:
        return ""
    if row["status"] != "ok":
        return row["status"]
    mark = "*" if row["extrapolated"] else ""
    return f"{row['steps_per_s'] / 1e6:.3g}M{mark}"


def fmt_num(x, spec: str) -> str:
    return "" if x is None else format(x, spec)


RATIOS = [  # (faster candidate, slower candidate): speed-up = time(slower) / time(faster)
    ("jax_par", "jax_seq"),
    ("jax_par", "jax_par_reduce"),
    *((f"jax_par_blk{b}", "jax_par") for b in BLOCK_SIZES),
    ("jax_seq", "dynamax"),
    ("jax_par", "dynamax"),
    ("jax_seq", "numpy_loop"),
    ("jax_seq", "torch_loop"),
    ("jax_seq", "torch_batched"),
]
SHORT = {"jax_seq": "seq", "jax_par": "parallel", "jax_par_reduce": "par-reduce", **{f"jax_par_blk{b}": f"par-blk{b}" for b in BLOCK_SIZES}, "dynamax": "dynamax", "numpy_loop": "numpy",
         "torch_loop": "torch", "torch_batched": "torch batched"}


def ratio(rows_by_name: dict, fast: str, slow: str) -> str:
    a, b = rows_by_name.get(fast), rows_by_name.get(slow)
    if not a or not b or a["status"] != "ok" or b["status"] != "ok":
        return ""
    return f"{b['ms_per_call'] / a['ms_per_call']:.2f}x"


def markdown(meta: dict, rows: list[dict], em_rows: list[dict]) -> str:
    devices = ", ".join(sorted(set(meta["machine"]["jax_devices"])))
    m = meta["machine"]
    lines = [
        f"# Forward-backward benchmark: {devices} ({m['jax_backend']}) on {m['node']}",
        "",
        f"- date {m['date']}; CPU {m['cpu_model']} ({m['cpu_count']} cores); load average "
        f"{m['load_average_at_start']} at start, {meta['load_average_at_end']} at end",
        f"- python {m['python']}, jax {m['jax']}, numpy {m['numpy']}, torch {m['torch']} "
        f"(device: {m['torch_device']}), dynamax {m['dynamax']}",
        f"- command: `{meta['command']}`; total {meta['total_s']:.0f} s",
        "- full E-step: every candidate returns gamma[T,K] and xi[T,K,K] of every trajectory; float32, all steps valid",
        "- steps/s = N*T / median wall time of one call (compile / warm-up excluded, reported apart)",
        "- `*` = python loop timed on a few trajectories and extrapolated linearly to N (see the notes column)",
        "- ratios: how many times faster the first is than the second, measured side by side in this run",
        "",
        "## Throughput (M steps/s) and ratios",
        "",
    ]
    present = [c for c in CANDIDATES if any(r["candidate"] == c for r in rows)]
    ratio_pairs = [p for p in RATIOS if p[0] in present and p[1] in present]
    header = ["N", "T", "K"] + [LABELS[c] for c in present] + [f"{SHORT[a]} vs {SHORT[b]}" for a, b in ratio_pairs]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for size in sizes_in_order(rows):
        by_name = {r["candidate"]: r for r in rows if (r["N"], r["T"], r["K"]) == size}
        cells = [str(size[0]), str(size[1]), str(size[2])]
        cells += [fmt_rate(by_name.get(c)) for c in present]
        cells += [ratio(by_name, a, b) for a, b in ratio_pairs]
        lines.append("| " + " | ".join(cells) + " |")

    lines += [
        "",
        "## All rows",
        "",
        f"max|dgamma|, max|dxi|: max abs difference of probabilities against JAX sequential (tolerance {GAMMA_TOL:g}); "
        "vs f64: against a float64 NumPy run of the first few trajectories.",
        "",
        "| candidate | N | T | K | status | ms/call | M steps/s | compile/warm-up s | repeats | max abs dgamma | max abs dxi | dgamma vs f64 | notes |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        flag = ""
        if r["gamma_max_abs_diff"] is not None and r["gamma_max_abs_diff"] > GAMMA_TOL:
            flag = " **over tolerance**"
        lines.append(
            "| " + " | ".join([
                LABELS.get(r["candidate"], r["candidate"]), str(r["N"]), str(r["T"]), str(r["K"]), r["status"],
                fmt_num(r["ms_per_call"], ".2f"), fmt_num(r["steps_per_s"] and r["steps_per_s"] / 1e6, ".3g"),
                fmt_num(r["compile_s"], ".2f"), str(r["repeats"]),
                fmt_num(r["gamma_max_abs_diff"], ".1e") + flag, fmt_num(r["xi_max_abs_diff"], ".1e"),
                fmt_num(r["gamma_max_abs_diff_f64"], ".1e"), r["note"],
            ]) + " |"
        )

    lines += ["", "## EM train step", ""]
    if not em_rows:
        lines.append("not run (--no-em)")
    for em_row in em_rows:
        if em_row["status"] != "ok":
            lines.append(f"- {em_row['label']}: {em_row['status']} ({em_row['note']})")
        else:
            lines.append(
                f"- {em_row['label']}: **{em_row['ms_per_call']:.2f} ms per step** (median of {em_row['repeats']}), "
                f"{em_row['steps_per_s'] / 1e6:.3g} M demonstration steps/s; first call (compile) {em_row['compile_s']:.1f} s"
            )
    if len(em_rows) == 2 and all(r["status"] == "ok" for r in em_rows):
        lines.append(f"- EM step with the parallel E-step vs the sequential one: "
                     f"{em_rows[0]['ms_per_call'] / em_rows[1]['ms_per_call']:.2f}x")
    lines += ["", "## Notes", ""] + [f"- {n}" for n in meta["notes"]]
    return "\n".join(lines) + "\n"


def sizes_in_order(rows):
    seen = []
    for r in rows:
        size = (r["N"], r["T"], r["K"])
        if size not in seen:
            seen.append(size)
    return seen


# --------------------------------------------------------------------------- main


def parse_size(text: str):
    try:
        n, t, k = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size {text!r} is not NxTxK, e.g. 64x1000x4")
    if min(n, t, k) < 1 or t < 2:
        raise argparse.ArgumentTypeError(f"size {text!r}: N, K >= 1 and T >= 2 required")
    return (n, t, k)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="results", help="output folder (default: results)")
    p.add_argument("--quick", action="store_true", help="a small grid for CPU smoke runs")
    p.add_argument("--sizes", nargs="+", type=parse_size, metavar="NxTxK", help="sizes to run, e.g. 64x1000x4")
    p.add_argument("--candidates", nargs="+", choices=CANDIDATES, default=list(CANDIDATES))
    p.add_argument("--repeats", type=int, default=20, help="most timed calls per row (default 20)")
    p.add_argument("--min-repeats", type=int, default=3, help="fewest timed calls per row (default 3)")
    p.add_argument("--budget", type=float, default=2.0, help="seconds of timed calls per row beyond the minimum")
    p.add_argument("--loop-trajectories", type=int, default=None,
                   help="trajectories the per-trajectory python loops are timed on (default 4, 2 with --quick)")
    p.add_argument("--max-seconds", type=float, default=3600.0,
                   help="after this many seconds the remaining slow-loop rows are skipped (default 3600)")
    p.add_argument("--no-em", action="store_true", help="skip the EM train step")
    p.add_argument("--no-f64-check", dest="f64_check", action="store_false",
                   help="skip the float64 NumPy accuracy reference")
    p.add_argument("--seed", type=int, default=0)
    opts = p.parse_args(argv)
    if opts.loop_trajectories is None:
        opts.loop_trajectories = 2 if opts.quick else 4
    opts.sizes = opts.sizes or (QUICK_SIZES if opts.quick else FULL_SIZES)
    return opts


def main(argv=None) -> int:
    opts = parse_args(argv)
    opts.start_time = time.perf_counter()
    deadline = opts.start_time + opts.max_seconds

    deps = {"inference": load_inference(), "torch": load_torch() if any(c.startswith("torch") for c in opts.candidates) else None}
    deps["dynamax"], deps["dynamax_note"] = load_dynamax() if "dynamax" in opts.candidates else (None, "not requested")
    log(deps["dynamax_note"] if deps["dynamax"] is None else f"using {deps['dynamax_note']}")
    info = machine_info(deps["torch"])
    log(f"device: {', '.join(info['jax_devices'])} ({info['jax_backend']}), torch on {info['torch_device']}, "
        f"sizes: {' '.join(f'{n}x{t}x{k}' for n, t, k in opts.sizes)}")

    # The EM step first: it is short, and a run cut off later still has it. Files are
    # rewritten after every size for the same reason.
    em_rows = []
    if not opts.no_em:
        for name in EM_VARIANTS:
            row = guarded(name, (64, 1000, 4), lambda: bench_em_step(opts, name))
            em_rows.append(row[0] if isinstance(row, tuple) else row)
            log(format_progress(em_rows[-1], opts.start_time))

    rows: list[dict] = []
    key = jax.random.PRNGKey(opts.seed)
    for i, size in enumerate(opts.sizes):
        key, sub = jax.random.split(key)
        run_size(size, sub, opts, deps, rows, deadline)
        paths = write_outputs(opts, argv, info, rows, em_rows, complete=i == len(opts.sizes) - 1)

    for r in over_tolerance(rows):
        log(f"WARNING: {r['candidate']} {r['N']}x{r['T']}x{r['K']}: max|dgamma| {r['gamma_max_abs_diff']:.1e} "
            f"against JAX sequential is over {GAMMA_TOL:g}")
    log(f"wrote {paths[0]} and {paths[1]} in {time.perf_counter() - opts.start_time:.0f} s")
    return 0


def over_tolerance(rows):
    return [r for r in rows if r["gamma_max_abs_diff"] is not None and r["gamma_max_abs_diff"] > GAMMA_TOL]


def write_outputs(opts, argv, info, rows, em_rows, complete: bool):
    """OUT/bench_inference_<tag>.json and .md with every row so far."""
    notes = [
        f"python loops (NumPy, per-trajectory PyTorch) are timed on {opts.loop_trajectories} trajectories per size "
        "and extrapolated linearly to N: they process trajectories one after another, so cost is linear in N",
        "the python loops keep unnormalised log alpha / log beta as the reference code does; |log alpha_t| grows by "
        "a few nats per step, so in float32 their gamma drifts from the float64 truth (about 2e-4 at T=1000, 3e-3 at "
        "T=10000: column 'dgamma vs f64'); that is the loops' precision, not a disagreement of the JAX E-steps",
        "dynamax gets probabilities (exp of our log-potentials) prepared outside the timed call; its "
        "transition_matrix[t] is our exp(log_trans[t+1]); trans_probs from hmm_smoother(compute_trans_probs=True) is xi",
        "dynamax is loaded from its inference module alone (no tensorflow-probability needed); it runs under "
        "jax_default_matmul_precision='float32', which its import sets; the other candidates run at JAX's default",
        "PyTorch loops follow Option-GAIL's log_alpha_beta (python loop over t, logsumexp per step, lists + stack); "
        "gamma/xi normalised per step by softmax; the batched one gets time-major contiguous inputs (untimed)",
        "inputs: log-softmax transitions (logits N(0, 2^2)), log-emissions uniform in [-10, -1], generated on the device per size",
    ]
    if not complete:
        notes.insert(0, "PARTIAL: the run had not finished when this file was written")
    bad = over_tolerance(rows)
    if bad:
        notes.append("over tolerance: " + ", ".join(f"{r['candidate']} {r['N']}x{r['T']}x{r['K']} "
                                                    f"({r['gamma_max_abs_diff']:.1e})" for r in bad))
    meta = {
        "machine": info,
        "command": " ".join([Path(sys.argv[0]).name] + (sys.argv[1:] if argv is None else list(argv))),
        "options": {k: v for k, v in vars(opts).items() if k not in ("start_time",)},
        "complete": complete,
        "total_s": time.perf_counter() - opts.start_time,
        "load_average_at_end": _load_average(),
        "gamma_tolerance": GAMMA_TOL,
        "notes": notes,
    }
    out_dir = Path(opts.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    tag = device_tag()
    json_path = out_dir / f"bench_inference_{tag}.json"
    md_path = out_dir / f"bench_inference_{tag}.md"
    json_path.write_text(json.dumps({**meta, "rows": rows, "em_train_step": em_rows}, indent=2, default=_json_default) + "\n")
    md_path.write_text(markdown(meta, rows, em_rows))
    return json_path, md_path


def _json_default(x):
    if isinstance(x, tuple):
        return list(x)
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return str(x)


if __name__ == "__main__":
    sys.exit(main())
