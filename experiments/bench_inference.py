"""Benchmark of the SPFFO E-step (full forward-backward: gamma AND xi) and of one EM train step.

    .venv/bin/python experiments/bench_inference.py --out results            # full grid
    .venv/bin/python experiments/bench_inference.py --out results --quick    # CPU smoke run
    .venv/bin/python experiments/bench_inference.py --out results --sizes 64x1000x4 1024x10000x8

Candidates, each computing gamma[T,K] and xi[T,K,K] of every trajectory:
  jax_seq        jit(vmap(spffo_jax.inference.forward_backward))            scaled probability space
  jax_seq_log    jit(vmap(spffo_jax.inference.forward_backward_log))        log space (the reference)
  jax_par        jit(vmap(spffo_jax.inference.forward_backward_parallel))   lax.associative_scan
  jax_par_reduce the same with the log-semiring product as a shifted matrix product at every K,
                 not only above K = 8 (below it the library unrolls the product elementwise)
  jax_par_blkB   forward_backward_parallel(..., block_size=B) for B in 8, 16, 32, 64: B sequential
                 steps inside blocks, the associative scan over the T / B block totals only
  jax_pallas     jit(spffo_jax.inference.forward_backward_pallas)          one Pallas (Triton) kernel, batched;
                 on a CPU it runs in Pallas' interpreter (0.7-1x jax_seq there), which says nothing
                 of the GPU program, so a CPU run skips it unless --candidates names it
                 (experiments/bench_kernel_gpu.py tunes it on a GPU)
  dynamax        jit(vmap(dynamax hmm_smoother, compute_trans_probs=True))   scaled probability space
  dynamax_log    the same handed log-potentials, exponentiated inside the timed call
  numpy_loop     per-trajectory python loop over t in log space (how reference code does it)
  torch_loop     per-trajectory python loop over t with torch ops and logsumexp, in the style of
                 Option-GAIL's model/option_policy.py log_alpha_beta (on the GPU when there is one)
  torch_batched  the same torch loop batched over the N trajectories (an extra, stronger anchor)

The python loops are slow, so they are timed on a few trajectories and extrapolated linearly
to N (their cost is per trajectory by construction); rows say "extrapolated from n".
Results go to OUT/bench_inference_<cpu|gpu>.json and .md, named by device so that a CPU run
and a GPU run do not overwrite each other. The pieces live in experiments/bench/ (what is
timed, the machine, the report); this file runs them size by size.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import jax

# `python experiments/bench_inference.py` puts experiments/ on sys.path (so `bench` imports), not
# the repository root (spffo_jax).
REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from bench.candidates import (  # noqa: E402
    EM_VARIANTS, bench_em_step, bench_jax, dynamax_batched, dynamax_inputs, dynamax_log_batched, estimated_peak_bytes,
    load_dynamax, load_inference, make_inputs, posterior_probs, seq_or_par,
)
from bench.loops import (  # noqa: E402
    bench_numpy_loop, bench_torch_loop, compare_with, load_torch, loop_subset, numpy_forward_backward,
    torch_batched_checked,
)
from bench.machine import available_memory_bytes, machine_info  # noqa: E402
from bench.report import format_progress, over_tolerance, write_outputs  # noqa: E402
from bench.spec import (  # noqa: E402
    CANDIDATES, DYNAMAX_CANDIDATES, FULL_SIZES, GAMMA_TOL, JAX_CANDIDATES, KERNEL_CANDIDATES, QUICK_SIZES, SLOW_LOOPS,
    guarded, log, new_row,
)


def load_kernel():
    """forward_backward_pallas as a batched (gamma, xi) function, or (None, why) where this checkout
    or this jax lacks it."""
    try:
        from spffo_jax.inference.kernel import forward_backward_pallas
    except ImportError as err:
        return None, f"not available: {type(err).__name__}: {err}"
    return (lambda *args: posterior_probs(forward_backward_pallas(*args))), ""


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
        if deps["inference"] is None or name not in deps["inference"]:
            emit(new_row(name, size, status="not available", note="not in this checkout's spffo_jax.inference"))
            continue
        row, out = guarded(name, size, lambda: bench_jax(name, size, seq_or_par(deps["inference"][name]), inputs, reference, opts))
        if out is not None:
            add_f64_diff(row, out[0], truth64)
            if name == "jax_seq":
                reference = out
            del out
        emit(row)

    for name in KERNEL_CANDIDATES:
        if name not in wanted:
            continue
        batched, why = load_kernel()
        if batched is None:
            emit(new_row(name, size, status="not available", note=why))
            continue
        row, out = guarded(name, size, lambda: bench_jax(name, size, batched, inputs, reference, opts))
        if out is not None:
            add_f64_diff(row, out[0], truth64)
            del out
        emit(row)

    for name in DYNAMAX_CANDIDATES:
        if name not in wanted:
            continue
        if deps["dynamax"] is None:
            emit(new_row(name, size, status="not available", note=deps["dynamax_note"]))
            continue

        def _dyn(name=name):
            if name == "dynamax":  # probabilities prepared outside the timed call
                return bench_jax(name, size, dynamax_batched(deps["dynamax"]), dynamax_inputs(*inputs), reference, opts)
            return bench_jax(name, size, dynamax_log_batched(deps["dynamax"]), inputs, reference, opts)

        row, out = guarded(name, size, _dyn)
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


def add_f64_diff(row: dict, gamma, truth64) -> None:
    if truth64 is not None:
        row["gamma_max_abs_diff_f64"] = float(np.max(np.abs(np.asarray(gamma[: truth64.shape[0]]) - truth64)))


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
    p.add_argument("--candidates", nargs="+", choices=CANDIDATES, default=None,
                   help="default: all, less jax_pallas on a CPU (interpreted there: slow)")
    p.add_argument("--repeats", type=int, default=20, help="most timed calls per row (default 20)")
    p.add_argument("--min-repeats", type=int, default=3, help="fewest timed calls per row (default 3)")
    p.add_argument("--budget", type=float, default=2.0, help="seconds of timed calls per row beyond the minimum")
    p.add_argument("--loop-trajectories", type=int, default=None,
                   help="trajectories the per-trajectory python loops are timed on (default 4, 2 with --quick)")
    p.add_argument("--max-seconds", type=float, default=420.0,
                   help="after this many seconds the remaining slow-loop rows are skipped (default 420, so that "
                        "make bench ends within 10 minutes on one GPU)")
    p.add_argument("--no-em", action="store_true", help="skip the EM train step")
    p.add_argument("--no-f64-check", dest="f64_check", action="store_false",
                   help="skip the float64 NumPy accuracy reference")
    p.add_argument("--seed", type=int, default=0)
    opts = p.parse_args(argv)
    if opts.loop_trajectories is None:
        opts.loop_trajectories = 2 if opts.quick else 4
    opts.sizes = opts.sizes or (QUICK_SIZES if opts.quick else FULL_SIZES)
    if opts.candidates is None:
        opts.candidates = list(CANDIDATES)
        if jax.default_backend() == "cpu":
            opts.candidates = [c for c in CANDIDATES if c not in KERNEL_CANDIDATES]
            log("jax_pallas skipped: on a CPU the Pallas kernel runs in its interpreter, which times the "
                "interpreter, not the GPU program (name it in --candidates to time it anyway)")
    return opts


def main(argv=None) -> int:
    opts = parse_args(argv)
    opts.start_time = time.perf_counter()
    deadline = opts.start_time + opts.max_seconds

    deps = {"inference": load_inference(), "torch": load_torch() if any(c.startswith("torch") for c in opts.candidates) else None}
    wants_dynamax = any(c in opts.candidates for c in DYNAMAX_CANDIDATES)
    deps["dynamax"], deps["dynamax_note"] = load_dynamax() if wants_dynamax else (None, "not requested")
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


if __name__ == "__main__":
    sys.exit(main())
