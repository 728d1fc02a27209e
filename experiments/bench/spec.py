"""Names, labels and sizes of the benchmark, its result rows and its timing loops."""

from __future__ import annotations

import time
import traceback

FULL_SIZES = [(n, t, k) for n in (64, 1024) for t in (1000, 10000) for k in (2, 4, 8)]
# Small enough for a 2-core CPU in a few minutes, still covering K and a long horizon.
QUICK_SIZES = [(64, 1000, 2), (64, 1000, 4), (64, 1000, 8), (256, 1000, 4), (16, 5000, 8), (16, 10000, 4)]

BLOCK_SIZES = (8, 16, 32, 64)
JAX_CANDIDATES = ("jax_seq", "jax_seq_log", "jax_par", "jax_par_reduce", *(f"jax_par_blk{b}" for b in BLOCK_SIZES))
# The batched Pallas kernel takes the whole batch (no vmap), so bench_inference times it in a loop
# of its own; on a CPU it runs in Pallas' interpreter and is left out unless named.
KERNEL_CANDIDATES = ("jax_pallas",)
DYNAMAX_CANDIDATES = ("dynamax", "dynamax_log")
CANDIDATES = (*JAX_CANDIDATES, *KERNEL_CANDIDATES, *DYNAMAX_CANDIDATES, "numpy_loop", "torch_loop", "torch_batched")
SLOW_LOOPS = ("numpy_loop", "torch_loop", "torch_batched")
LABELS = {
    "jax_seq": "JAX sequential (scaled)",
    "jax_seq_log": "JAX sequential, log space",
    "jax_par": "JAX parallel",
    "jax_par_reduce": "JAX parallel (matmul form)",
    **{f"jax_par_blk{b}": f"JAX parallel, blocks of {b}" for b in BLOCK_SIZES},
    "jax_pallas": "JAX Pallas kernel",
    "dynamax": "dynamax hmm_smoother",
    "dynamax_log": "dynamax, log-potential inputs",
    "numpy_loop": "NumPy loop",
    "torch_loop": "PyTorch loop",
    "torch_batched": "PyTorch loop, batched",
}
SHORT = {
    "jax_seq": "seq", "jax_seq_log": "seq-log", "jax_par": "parallel", "jax_par_reduce": "par-matmul",
    **{f"jax_par_blk{b}": f"par-blk{b}" for b in BLOCK_SIZES}, "jax_pallas": "pallas",
    "dynamax": "dynamax", "dynamax_log": "dynamax-log", "numpy_loop": "numpy", "torch_loop": "torch", "torch_batched": "torch batched",
}
RATIOS = [  # (faster candidate, slower candidate): speed-up = time(slower) / time(faster)
    ("jax_seq", "dynamax"),
    ("jax_seq", "dynamax_log"),
    ("jax_seq", "jax_seq_log"),
    ("jax_par", "jax_seq"),
    ("jax_par", "jax_par_reduce"),
    *((f"jax_par_blk{b}", "jax_par") for b in BLOCK_SIZES),
    ("jax_pallas", "jax_seq"),
    ("jax_pallas", "jax_par_blk32"),
    ("jax_par", "dynamax"),
    ("jax_seq", "numpy_loop"),
    ("jax_seq", "torch_loop"),
    ("jax_seq", "torch_batched"),
]
GAMMA_TOL = 1e-3  # max abs difference of probabilities against jax_seq


def log(msg: str) -> None:
    print(msg, flush=True)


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


def guarded(name, size, fn):
    """Run one candidate; a failure (out of memory, an API change) becomes a 'failed' row so
    the remaining rows and the output files still get written."""
    try:
        return fn()
    except Exception as err:
        message = f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"[:300]
        traceback.print_exc(limit=3)
        return new_row(name, size, status="failed", note=message), None
