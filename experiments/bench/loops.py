"""The per-step python loops the JAX E-steps are compared with: NumPy and PyTorch in log space,
as reference implementations (Option-GAIL's `log_alpha_beta`) do. They are timed on a few
trajectories and extrapolated linearly to N (their cost is per trajectory by construction),
except the batched PyTorch loop, which is timed whole.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from bench.machine import torch_device
from bench.spec import finish_row, log, new_row, time_repeated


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


# --------------------------------------------------------------------------- timing the loops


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


def torch_batched_checked(torch, size, inputs, opts, loop_n):
    """Run the batched torch loop and hand back the first loop_n trajectories for the diffs."""
    row, (gamma, xi, _) = bench_torch_batched(torch, size, inputs, opts)
    # Back to trajectory-major [n, T, ...] for the comparison.
    return row, (to_numpy(gamma[:, :loop_n].transpose(0, 1)), to_numpy(xi[:, :loop_n].transpose(0, 1)))
