#!/usr/bin/env python3
"""Correctness and timing of the Pallas E-step kernel (spffo_jax.inference.kernel) on one GPU.

    python3 experiments/bench_kernel_gpu.py OUTFILE.md [--budget-s 420]   # from the repository root
    python3 experiments/bench_kernel_gpu.py /tmp/smoke.md --smoke           # tiny sizes, any backend

1. check: each kernel code path against jax.vmap(chain.forward_backward) at N=64, T=200, K=4, 8
   (ragged lengths, -inf transitions): max abs differences of gamma / xi probabilities and log p.
2. time 1024x1000 and T=10000 at K=4, 8 (N=1024 at T=10000 if ~30 bytes x N T K^2 fit in 60% of GPU
   memory, else less): the sequential pass (the differences' reference), the blocked parallel pass
   (block_size 32, 64), dynamax if importable, the kernel at block 32, 64, 128, 16, 8, then, while
   the budget lasts, one setting at a time around the best. Rows return the Posterior; the best
   kernel and blocked pass are also timed returning probabilities, as bench_inference.py times them
   (its 1.3 ms). 3 warm-up calls, then the median of >= 20 calls each ended by block_until_ready.
3. one JSON line per measurement on stdout; OUTFILE.md rewritten after every phase.

Each phase (environment, check, each size) runs in a child process with a share of the budget (a
sticky CUDA error or a hang costs one phase; the parent holds no GPU memory); each configuration
runs under try/except (a Triton lowering error is printed and tabled). Needs only jax and numpy.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import hashlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import traceback
import types
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

GOAL_MS = {4: 0.5, 8: 1.5}  # at 1024 x 1000
HBM_BYTES_PER_S = 3.35e12  # H100 SXM (HBM3): the memory floor's bandwidth
TOL = 1e-3  # max abs difference of probabilities for a row to count
DEFAULT = dict(block=32, unroll=4, prefetch=False, time_major=False, num_warps=None, num_stages=None)
TUNING = [("unroll", [1, 2, 8]), ("prefetch", [True]), ("time_major", [True]), ("num_warps", [1, 2, 8]),
          ("num_stages", [1])]
# Tried at block 32 if no block size ran: Triton's loop pipelining (num_stages) and the unrolled
# chunks are the likeliest to trip its compiler.
FALLBACKS = [dict(num_stages=1), dict(unroll=1), dict(unroll=1, num_stages=1), dict(unroll=1, num_stages=1, num_warps=1)]
RECORDS = []  # in a child: the file its records also go to


def say(**record) -> None:
    line = json.dumps(record, default=str)
    print(line, flush=True)
    for path in RECORDS:
        with open(path, "a") as sink:
            sink.write(line + "\n")


def _jaxtyping_stand_in() -> None:
    try:
        import jaxtyping  # noqa: F401
    except ImportError:
        class _Name:  # Float[Array, "T K"] and the like, never evaluated (postponed annotations)
            __class_getitem__ = classmethod(lambda cls, item: cls)

        shim = types.ModuleType("jaxtyping")
        shim.__getattr__ = lambda name: _Name
        sys.modules["jaxtyping"] = shim
        say(event="note", note="jaxtyping not installed: a stand-in module supplies its names (annotations only)")


def label(cfg: dict) -> str:
    return " ".join(f"{k}={v}" for k, v in cfg.items() if k in DEFAULT and v != DEFAULT[k] or k == "block")


def make_inputs(jax, jnp, key, n, t, k, ragged=False):
    """bench_inference's inputs (bench.candidates.make_inputs); ragged: lengths 1..T (one full, one
    single-step) and -inf at 0 -> K-1."""
    from bench.candidates import make_inputs as bench_inputs

    log_init, log_trans, log_emit, mask = bench_inputs(key, n, t, k)
    if ragged:
        lengths = jax.random.randint(jax.random.fold_in(key, 1), (n,), 1, t + 1).at[0].set(t).at[1].set(1)
        mask = jnp.arange(t)[None, :] < lengths[:, None]
        log_trans = log_trans.at[:, :, 0, k - 1].set(-jnp.inf)
    return jax.block_until_ready((log_init, log_trans, log_emit, mask))


def time_calls(jax, fn, args, min_repeats=20, max_repeats=100, budget_s=1.5):
    from bench.spec import time_repeated

    for _ in range(3):
        jax.block_until_ready(fn(*args))
    times = time_repeated(lambda: fn(*args), jax.block_until_ready, min_repeats, max_repeats, budget_s)
    start = time.perf_counter()
    for _ in range(20):  # one stream: the last call ends after the others; dropped outputs are freed
        out = fn(*args)
    jax.block_until_ready(out)
    pipelined = (time.perf_counter() - start) / 20
    return 1e3 * statistics.median(times), 1e3 * min(times), 1e3 * pipelined, len(times)


@functools.lru_cache(maxsize=None)
def _diffs(jax, jnp):
    @jax.jit
    def diffs(g, r):
        same_inf = jnp.all(jnp.isneginf(g.log_gamma) == jnp.isneginf(r.log_gamma)) & jnp.all(
            jnp.isneginf(g.log_xi) == jnp.isneginf(r.log_xi))
        return (jnp.max(jnp.abs(jnp.exp(g.log_gamma) - jnp.exp(r.log_gamma))),
                jnp.max(jnp.abs(jnp.exp(g.log_xi[:, 1:]) - jnp.exp(r.log_xi[:, 1:]))),
                jnp.max(jnp.abs(g.log_likelihood - r.log_likelihood)), jnp.max(jnp.abs(r.log_likelihood)), same_inf,
                jnp.any(jnp.isnan(g.log_gamma)) | jnp.any(jnp.isnan(g.log_xi)) | jnp.any(jnp.isnan(g.log_likelihood)))
    return diffs


def compare(jax, jnp, got, ref):
    """Max abs differences of gamma / xi probabilities (xi from t = 1) and of log p, on the device."""
    dg, dx, dl, scale, same, nan = (v.item() for v in _diffs(jax, jnp)(got, ref))
    ok = dg <= TOL and dx <= TOL and dl <= 1e-5 * scale + 1e-3 and same and not nan
    return dict(dgamma=dg, dxi=dx, dll=dl, same_inf=bool(same), nan=bool(nan), agrees=bool(ok))


def measure(jax, jnp, what, size, cfg, fn, args, ref=None, timed=True, repeats=20, keep=False):
    """Compile, run, compare with ref, time: one JSON line, a failed row on any error. -> (row, output if keep)"""
    row = dict(event="measure", what=what, N=size[0], T=size[1], K=size[2], config=cfg, status="ok")
    try:
        start = time.perf_counter()
        compiled = jax.jit(fn).lower(*args).compile()
        row["compile_s"] = round(time.perf_counter() - start, 2)
        out = jax.block_until_ready(compiled(*args))
        if ref is not None:
            row.update(compare(jax, jnp, out, ref))
        out = out if keep else None  # dropped before timing: the largest outputs are GBs
        if timed:
            row["ms_median"], row["ms_min"], row["ms_pipelined"], row["repeats"] = time_calls(
                jax, compiled, args, min_repeats=repeats)
        say(**row)
        return row, out
    except Exception as err:  # a Triton lowering / compile error, out of memory, a CUDA error
        traceback.print_exc(limit=4)
        row.update(status="failed", error=" ".join(f"{type(err).__name__}: {err}".split())[:600])
        say(**row)
        return row, None


def run_check(jax, jnp, inference, deadline, smoke):
    """Every kernel code path against the sequential pass on ragged inputs with -inf transitions."""
    n, t = (8, 30) if smoke else (64, 200)
    variants = [{}, dict(time_major=True), dict(prefetch=True), dict(unroll=1), dict(num_stages=1), dict(unroll=8),
                dict(block=128), dict(block=8), dict(num_warps=1), dict(time_major=True, prefetch=True, unroll=2)]
    cases = {}
    for k in (4, 8):
        args = make_inputs(jax, jnp, jax.random.PRNGKey(k), n, t, k, ragged=True)
        cases[k] = args, jax.block_until_ready(jax.jit(jax.vmap(inference.forward_backward))(*args))
    for extra in variants[:3] if smoke else variants:  # the commonest code paths first, both K each
        if time.time() > deadline and extra:
            say(event="note", note=f"check: {extra} and the variants after it skipped (time budget)")
            break
        for k, (args, ref) in cases.items():
            cfg = {**DEFAULT, **extra}
            measure(jax, jnp, "check", (n, t, k), cfg, _kernel(inference, cfg), args, ref=ref, timed=False)


def _kernel(inference, cfg, probs=False):
    fb = functools.partial(inference.forward_backward_pallas, **cfg)
    return _as_probs(fb) if probs else fb


def _as_probs(fb):  # (gamma, xi) probabilities, as bench_inference times every candidate
    from bench.candidates import posterior_probs

    return lambda *args: posterior_probs(fb(*args))


def run_size(jax, jnp, inference, size, deadline, smoke):
    args = make_inputs(jax, jnp, jax.random.PRNGKey(sum(size)), *size)
    reps = 3 if smoke else 20
    _, ref = measure(jax, jnp, "sequential", size, {}, jax.vmap(inference.forward_backward), args,
                     repeats=3 if smoke else 5, keep=True)
    par_rows = []
    for bs in (32, 64):
        fn = jax.vmap(functools.partial(inference.forward_backward_parallel, block_size=bs))
        par_rows.append(measure(jax, jnp, "parallel_blocked", size, dict(block_size=bs), fn, args, ref=ref, repeats=reps)[0])
    dynamax_row(jax, jnp, size, args, reps)
    rows = {}  # kernel rows by config

    def try_kernel(cfg):
        key = tuple(sorted(cfg.items()))
        if key not in rows and (time.time() < deadline or best() is None):
            rows[key] = measure(jax, jnp, "kernel", size, cfg, _kernel(inference, cfg), args, ref=ref, repeats=reps)[0]
        return rows.get(key)

    def best():  # the fastest kernel row that agrees with the sequential pass (if that ran)
        good = [r for r in rows.values() if r["status"] == "ok" and (r.get("agrees") or ref is None)]
        return min(good, key=lambda r: r["ms_median"]) if good else None

    for block in ((32, 8) if smoke else (32, 64, 128, 16, 8)):
        try_kernel({**DEFAULT, "block": block})
    for extra in FALLBACKS if best() is None else []:
        try_kernel({**DEFAULT, **extra})
    top = best()
    if top is not None:  # the probabilities form, as bench_inference times it
        measure(jax, jnp, "kernel_probs", size, top["config"], _kernel(inference, top["config"], probs=True), args, repeats=reps)
    good_par = [r for r in par_rows if r["status"] == "ok"]
    if good_par:
        bs = min(good_par, key=lambda r: r["ms_median"])["config"]["block_size"]
        fn = _as_probs(jax.vmap(functools.partial(inference.forward_backward_parallel, block_size=bs)))
        measure(jax, jnp, "parallel_blocked_probs", size, dict(block_size=bs), fn, args, repeats=reps)
    for name, values in TUNING[:1] if smoke else TUNING:  # one setting at a time around the best
        for value in values:
            if time.time() > deadline or best() is None:
                break
            try_kernel({**best()["config"], name: value})
    say(event="best", N=size[0], T=size[1], K=size[2], kernel=best(), budget_left_s=round(deadline - time.time(), 1))


def dynamax_row(jax, jnp, size, args, reps):
    from bench.candidates import dynamax_batched, dynamax_inputs, load_dynamax

    module, note = load_dynamax()
    if module is None:  # not installed (expected on the GPU machine), or its imports fail
        say(event="measure", what="dynamax", N=size[0], T=size[1], K=size[2], config={}, status="not available",
            error=note[:200])
        return
    measure(jax, jnp, "dynamax", size, {}, dynamax_batched(module), dynamax_inputs(*args), repeats=reps)


def timing_sizes(jax, smoke):
    if smoke:
        return [(8, 50, 4), (8, 50, 8)]
    try:
        limit = int(jax.devices()[0].memory_stats()["bytes_limit"])
    except Exception:  # no memory_stats: assume half an H100
        limit = 40 * 2**30
    sizes = [(1024, 1000, 4), (1024, 1000, 8)]
    fits = lambda n, k: 30 * n * 10000 * (k * k + 2 * k) <= 0.6 * limit  # noqa: E731
    return sizes + [(next((n for n in (1024, 512, 256, 128) if fits(n, k)), 64), 10000, k) for k in (4, 8)]


def child(phase: str, deadline: float, smoke: bool) -> int:
    _jaxtyping_stand_in()
    import jax
    import jax.numpy as jnp

    if phase == "env":
        return say(**environment(jax, smoke)) or 0
    from spffo_jax import inference

    size = None if phase == "check" else tuple(int(v) for v in phase.split("x"))
    return (run_check(jax, jnp, inference, deadline, smoke) if size is None else
            run_size(jax, jnp, inference, size, deadline, smoke)) or 0


def environment(jax, smoke: bool) -> dict:
    """The machine, the versions, the code (commit, kernel.py's hash) and the sizes to time."""
    import jaxlib.version

    kernel_py = REPO_ROOT / "spffo_jax" / "inference" / "kernel.py"
    try:  # a copy of the tree without .git: BENCH_COMMIT, else kernel.py's hash alone says which code ran
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True,
                                timeout=10).stdout.strip()
    except Exception:
        commit = ""
    dev = jax.devices()[0]
    return dict(event="env", jax=jax.__version__, jaxlib=getattr(jaxlib.version, "__version__", "?"), python=sys.version.split()[0],
                backend=jax.default_backend(), device=getattr(dev, "device_kind", str(dev)), device_count=jax.device_count(),
                commit=os.environ.get("BENCH_COMMIT") or commit or "unknown",
                kernel_sha=hashlib.sha256(kernel_py.read_bytes()).hexdigest()[:12] if kernel_py.exists() else "missing",
                date=datetime.datetime.now().isoformat(timespec="seconds"),
                sizes=["x".join(map(str, s)) for s in timing_sizes(jax, smoke)])


def run_phase(phase: str, deadline: float, smoke: bool, records: list) -> None:
    """The phase in a child process (its stdout is ours; its records also go to a file, read
    back here); killed 30 s past its deadline."""
    with tempfile.NamedTemporaryFile("r", suffix=".jsonl") as sink:
        cmd = [sys.executable, str(Path(__file__).resolve()), "--phase", phase, "--deadline", str(deadline),
               "--records", sink.name] + (["--smoke"] if smoke else [])
        try:
            rc = subprocess.run(cmd, timeout=max(1.0, deadline + 30 - time.time())).returncode
            error = None if rc == 0 else f"child exited with {rc} (see stderr)"
        except subprocess.TimeoutExpired:
            error = "killed: past its deadline (a hang?)"
        records += [json.loads(line) for line in sink.read().splitlines() if line.startswith("{")]
    if error:
        records.append(dict(event="phase_failed", phase=phase, error=error))
        say(**records[-1])


def fmt(x, spec=".3f"):
    return "" if x is None else format(x, spec)


def floor_ms(n, t, k):
    """Bytes in (log_trans, log_emit, mask) and out (log_xi, log_gamma) at HBM_BYTES_PER_S, in ms."""
    return 1e3 * n * t * (4 * (2 * k * k + 2 * k) + 1) / HBM_BYTES_PER_S


def table(header, rows) -> list:
    cells = lambda row: "| " + " | ".join(str(c).replace("|", "/") for c in row) + " |"  # noqa: E731
    return [cells(header), "|" + "---|" * len(header)] + [cells(row) for row in rows] + [""]


def markdown(env: dict, records: list, command: str) -> str:
    rows = [r for r in records if r.get("event") == "measure"]
    lines = [f"# Pallas E-step kernel: {env['device']} ({env['backend']}), jax {env['jax']}, jaxlib {env['jaxlib']}", "",
             f"- date {env['date']}; commit {env['commit']}; kernel.py sha256 {env['kernel_sha']}; python "
             f"{env['python']}; command `{command}`",
             "- ms: median of >= 20 calls, each ended by block_until_ready, after 3 warm-up calls; pipelined: 20 calls "
             f"back to back, one sync. Goal at 1024 x 1000: K=4 <= {GOAL_MS[4]} ms, K=8 <= {GOAL_MS[8]} ms; floor: "
             f"potentials in, gamma and xi out at {HBM_BYTES_PER_S / 1e12:.2f} TB/s",
             f"- a kernel row counts if its gamma and xi probabilities are within {TOL:g} of the sequential pass's, "
             "-inf at the same places, no NaN"]
    lines += [f"- {note}" for note in dict.fromkeys(r.get("note") or f"{r['phase']}: {r['error']}" for r in records
                                                      if r.get("event") in ("note", "phase_failed"))] + [""]

    def status(r, width=300):
        return r["status"] + (f": {r['error'][:width]}" if r.get("error") else "")

    def diffs(r):
        return [fmt(r.get("dgamma"), ".1e"), fmt(r.get("dxi"), ".1e"), fmt(r.get("dll"), ".1e"), r.get("same_inf", ""),
                r.get("agrees", "")]

    lines += ["## Check against the sequential pass (ragged lengths, -inf transitions)", ""] + table(
        ["K", "config", "status", "max abs dgamma", "max abs dxi", "max abs dlogp", "-inf same", "agrees"],
        [[r["K"], label(r["config"]), status(r, 200), *diffs(r)] for r in rows if r["what"] == "check"])
    best_rows = []
    for size in dict.fromkeys((r["N"], r["T"], r["K"]) for r in rows if r["what"] != "check"):
        at = [r for r in rows if (r["N"], r["T"], r["K"]) == size and r["status"] == "ok" and "ms_median" in r]
        kern = min((r for r in at if r["what"] == "kernel" and r.get("agrees") is not False), key=lambda r: r["ms_median"],
                   default=None)
        par = min((r for r in at if r["what"] == "parallel_blocked"), key=lambda r: r["ms_median"], default=None)
        seq = next((r for r in at if r["what"] == "sequential"), None)
        (n, t, k), ms = size, kern and kern["ms_median"]
        best_rows.append([n, t, k, fmt(ms), label(kern["config"]) if kern else "none agreed or ran",
                          f"{par['ms_median']:.3f} (block_size {par['config']['block_size']})" if par else "",
                          fmt(seq and seq["ms_median"]), fmt(par and ms and par["ms_median"] / ms, ".2f"),
                          GOAL_MS.get(k, "") if (n, t) == (1024, 1000) else "", f"{floor_ms(n, t, k):.3f}",
                          fmt(ms and floor_ms(n, t, k) * HBM_BYTES_PER_S / 1e9 / ms, ".0f")])
    lines += ["## Best per size (ms per call, median)", ""] + table(
        ["N", "T", "K", "kernel best", "its config", "parallel, blocked best", "sequential", "kernel vs blocked", "goal",
         "floor", "kernel GB/s"], best_rows)
    lines += ["## All measurements", ""] + table(
        ["what", "N", "T", "K", "config", "status", "median ms", "min ms", "pipelined ms", "compile s", "repeats",
         "dgamma", "dxi", "dlogp", "-inf same", "agrees"],
        [[r["what"], r["N"], r["T"], r["K"], label(r["config"]) if r["what"].startswith("kernel")
          else " ".join(f"{a}={b}" for a, b in r["config"].items()), status(r), fmt(r.get("ms_median")),
          fmt(r.get("ms_min")), fmt(r.get("ms_pipelined")), fmt(r.get("compile_s"), ".1f"), r.get("repeats", ""),
          *diffs(r)] for r in rows if r["what"] != "check"])
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("outfile", nargs="?", help="markdown file to write")
    p.add_argument("--budget-s", type=float, default=420.0, help="seconds for the whole run (default 420)")
    p.add_argument("--smoke", action="store_true", help="tiny sizes and few configurations: checks the script")
    p.add_argument("--phase", help=argparse.SUPPRESS)
    p.add_argument("--deadline", type=float, help=argparse.SUPPRESS)
    p.add_argument("--records", help=argparse.SUPPRESS)
    opts = p.parse_args(argv)
    if opts.phase:
        RECORDS.append(opts.records)
        return child(opts.phase, opts.deadline, opts.smoke)
    if not opts.outfile:
        p.error("OUTFILE.md is required")
    start, out = time.time(), Path(opts.outfile)
    command = " ".join(["python3", "experiments/bench_kernel_gpu.py"] + sys.argv[1:])
    out.parent.mkdir(parents=True, exist_ok=True)
    # The parent never initialises the GPU (JAX would preallocate most of its memory): even the
    # environment comes from a child.
    records: list = []
    run_phase("env", time.time() + 90, opts.smoke, records)
    env = next((r for r in records if r.get("event") == "env"), None)
    if env is None:
        out.write_text("# Pallas E-step kernel: the environment probe failed (jax import or device), see the log\n"
                       + "".join(f"- {json.dumps(r)}\n" for r in records))
        return 1
    if env["backend"] != "gpu":
        records.append(dict(event="note", note=f"backend {env['backend']}, not gpu: the kernel ran in Pallas' interpreter"))
        say(**records[-1])
    phases = ["check"] + env["sizes"]
    for i, phase in enumerate(phases):
        share = (start + opts.budget_s - time.time()) * (0.15 if phase == "check" else 1.0 / (len(phases) - i))
        run_phase(phase, time.time() + max(share, 20.0), opts.smoke, records)
        out.write_text(markdown(env, records, command))
    say(event="done", outfile=str(out), total_s=round(time.time() - start, 1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
