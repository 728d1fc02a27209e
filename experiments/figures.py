"""Figures from the runs: learning curves per task (Fig.2), the biped's curves (Fig.3), options.

Drawn by experiments/make_table.py (`make table`) after the tables.

Reads the same runs as experiments/make_table.py (`collect`: per (method, task) the run with the
most seeds, then the latest) and writes, under OUT:
  fig2_curves.png         one panel per task that has runs: deterministic-policy return against
                          EM/training epoch, mean over seeds with a band of +-1 std, per method;
                          dashed lines at the expert's and a random policy's return
  fig3_biped_curves.png   the biped: return (every method), held-out log-likelihood per step and
                          the Table 1 constraint violation rates (SPFFO, from metrics.jsonl)
  fig4_biped_walk.png     a copy of the SPFFO biped run's filmstrip and gait plots (spffo_jax.experiment)
  biped_walk.gif          a copy of its animation of seed 0's first episode (stick figures)
  fig_options_<task>.png  a copy of the SPFFO run's options.png (Viterbi options against the
                          hidden mode on held-out demos), for every task with an SPFFO run
Only measured data is drawn: a task without runs gets no panel; nothing is interpolated.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_table import METHODS, TASKS

COLORS = {m: f"C{i}" for i, m in enumerate(METHODS)}


def load_eval(run: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """(epochs [E], deterministic returns [E, S]) from run/eval.jsonl, or None."""
    path = run / "eval.jsonl"
    if not path.exists():
        return None
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    rows = [r for r in rows if "deterministic_return_per_seed" in r]
    if not rows:
        return None
    return (np.array([r["epoch"] for r in rows]),
            np.array([r["deterministic_return_per_seed"] for r in rows], dtype=float))


def load_metrics(run: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{name: (epochs, mean over seeds)} of the scalar series in run/metrics.jsonl."""
    path = run / "metrics.jsonl"
    if not path.exists():
        return {}
    by_name: dict[str, dict[int, list[float]]] = {}
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        r = json.loads(line)
        for k, v in r.items():
            if k in ("epoch", "seed") or v is None or isinstance(v, list):
                continue
            by_name.setdefault(k, {}).setdefault(int(r["epoch"]), []).append(float(v))
    return {k: (np.array(sorted(d)), np.array([np.mean(d[e]) for e in sorted(d)])) for k, d in by_name.items()}


def _band(ax, epochs, returns, method):
    mean, std = returns.mean(1), returns.std(1)
    ax.plot(epochs, mean, color=COLORS.get(method), label=f"{method} ({returns.shape[1]} seeds)")
    if returns.shape[1] > 1:
        ax.fill_between(epochs, mean - std, mean + std, color=COLORS.get(method), alpha=0.2, linewidth=0)


def _references(ax, summary):
    for key, style, name in (("expert_return", "k--", "expert"), ("random_return", "k:", "random")):
        if summary.get(key) is not None:
            ax.axhline(summary[key], color="k", linestyle=style[1:], linewidth=0.8, label=name)


def _return_panel(ax, found: dict, task: str) -> None:
    """Every method's evaluation curve on `task`, with the expert and random references."""
    ref = None
    for method in METHODS:
        if (method, task) not in found:
            continue
        summary, where = found[(method, task)]
        curve = load_eval(Path(where))
        if curve is not None:
            _band(ax, *curve, method)
            ref = ref or summary
    if ref is not None:
        _references(ax, ref)
    if ax.lines:
        ax.legend(fontsize=7)


def fig2(found: dict, path: Path) -> list[str]:
    import matplotlib.pyplot as plt

    tasks = [t for t in TASKS if any(k[1] == t and load_eval(Path(w)) is not None for k, (_, w) in found.items())]
    if not tasks:
        return []
    cols = min(3, len(tasks))
    rows = -(-len(tasks) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
    for ax, task in zip(axes.flat, tasks):
        _return_panel(ax, found, task)
        ax.set(title=task, xlabel="epoch", ylabel="return (deterministic)")
    for ax in list(axes.flat)[len(tasks):]:
        ax.axis("off")
    fig.suptitle("Learning curves: return of the learned policy in MJX (mean ± std over seeds)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return tasks


def fig3(found: dict, path: Path) -> bool:
    import matplotlib.pyplot as plt

    runs = {m: found[(m, "biped")] for m in METHODS if (m, "biped") in found}
    if not runs:
        return False
    fig, (ax_r, ax_l, ax_v) = plt.subplots(1, 3, figsize=(14, 3.6))
    _return_panel(ax_r, found, "biped")
    ax_r.set(title="return (deterministic policy)", xlabel="epoch")
    if "SPFFO" in runs:
        metrics = load_metrics(Path(runs["SPFFO"][1]))
        for key, label in (("log_likelihood", "train (expected complete-data)"), ("heldout_ll", "held-out")):
            if key in metrics:
                ax_l.plot(*metrics[key], label=label)
        for key in sorted(k for k in metrics if k.startswith("violation/")):
            ax_v.plot(*metrics[key], label=key.split("/", 1)[1])
    ax_l.set(title="SPFFO log-likelihood per step", xlabel="epoch")
    ax_v.set(title="SPFFO: fraction of constraint components violated", xlabel="epoch", ylim=(-0.02, 1.02))
    for ax in (ax_l, ax_v):
        if ax.lines:
            ax.legend(fontsize=7)
    fig.suptitle("Biped: training curves")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def write_all(found: dict, out: Path, curves: bool = True) -> list[str]:
    """Every figure that the runs in `found` (make_table.collect) allow; returns what was written.
    curves=False leaves fig2_curves.png alone."""
    import matplotlib

    matplotlib.use("Agg")
    tasks = fig2(found, out / "fig2_curves.png") if curves else []
    wrote = [f"fig2_curves.png ({', '.join(tasks)})"] if tasks else []
    if fig3(found, out / "fig3_biped_curves.png"):
        wrote.append("fig3_biped_curves.png")
    if ("SPFFO", "biped") in found:
        run = Path(found[("SPFFO", "biped")][1])
        for name in ("fig4_biped_walk.png", "biped_walk.gif"):
            if (run / name).exists():
                shutil.copyfile(run / name, out / name)
                wrote.append(name)
    for (method, task), (_, where) in sorted(found.items()):
        src = Path(where) / "options.png"
        if method == "SPFFO" and src.exists():
            shutil.copyfile(src, out / f"fig_options_{task}.png")
            wrote.append(f"fig_options_{task}.png")
    return wrote
