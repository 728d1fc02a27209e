"""The benchmark's output: progress lines, OUT/bench_inference_<cpu|gpu>.json and .md."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from bench.machine import device_tag, load_average
from bench.spec import CANDIDATES, GAMMA_TOL, LABELS, RATIOS, SHORT

NOTES = [
    "jax_seq is spffo_jax.inference.forward_backward, the default sequential E-step: scaled probability-space "
    "recursions (a matrix-vector product per step, rescaled to a largest entry of 1), posteriors assembled in log "
    "space; jax_seq_log is forward_backward_log, the same E-step with log-space messages (the reference)",
    "the python loops keep unnormalised log alpha / log beta as the reference code does; |log alpha_t| grows by "
    "a few nats per step, so in float32 their gamma drifts from the float64 truth (about 2e-4 at T=1000, 3e-3 at "
    "T=10000: column 'dgamma vs f64'); that is the loops' precision, not a disagreement of the JAX E-steps",
    "dynamax gets probabilities (exp of our log-potentials) prepared outside the timed call; its "
    "transition_matrix[t] is our exp(log_trans[t+1]); trans_probs from hmm_smoother(compute_trans_probs=True) is xi. "
    "The JAX E-steps take log-potentials and return log-posteriors, so their timed call includes an exp of the "
    "[N, T, K, K] transitions and an exp of log xi (the conversion to probabilities) that dynamax's does not",
    "dynamax is loaded from its inference module alone (no tensorflow-probability needed); it runs under "
    "jax_default_matmul_precision='float32', which its import sets; the other candidates run at JAX's default",
    "PyTorch loops follow Option-GAIL's log_alpha_beta (python loop over t, logsumexp per step, lists + stack); "
    "gamma/xi normalised per step by softmax; the batched one gets time-major contiguous inputs (untimed)",
    "inputs: log-softmax transitions (logits N(0, 2^2)), log-emissions uniform in [-10, -1], generated on the device per size",
]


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
        f"- commit {m.get('commit', 'unknown')} ('+': the E-step or the benchmark differed from it)",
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


def over_tolerance(rows):
    return [r for r in rows if r["gamma_max_abs_diff"] is not None and r["gamma_max_abs_diff"] > GAMMA_TOL]


def write_outputs(opts, argv, info, rows, em_rows, complete: bool):
    """OUT/bench_inference_<tag>.json and .md with every row so far."""
    notes = [
        f"python loops (NumPy, per-trajectory PyTorch) are timed on {opts.loop_trajectories} trajectories per size "
        "and extrapolated linearly to N: they process trajectories one after another, so cost is linear in N",
        *NOTES,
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
        "load_average_at_end": load_average(),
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
