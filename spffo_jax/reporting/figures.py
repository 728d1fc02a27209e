"""Figures from the runs: learning curves per task (Fig.2), the biped's curves (Fig.3), options.

Drawn by `spffo table` (`make table`, tables.py) after the tables.

Draws from Table 2's cells (tables.py: a stored row keeps its run's return curve, so it survives
a machine without the run) and from the runs here (the SPFFO biped run's metrics.jsonl and
pictures), and writes, under OUT:
  fig2_curves.png         one panel per task that has runs: deterministic-policy return against
                          EM/training epoch, mean over seeds with a band of +-1 std, per method;
                          dashed lines at the expert's and a random policy's return
  fig3_biped_curves.png   the biped: return (every method with a curve), held-out log-likelihood
                          per step and the Table 1 constraint violation rates (SPFFO, from its
                          run's metrics.jsonl; left as it was where that cell's run is elsewhere)
  fig4_biped_walk.png     a copy of the SPFFO biped run's filmstrip and gait plots (spffo_jax.pipeline.experiment)
  biped_walk.gif          a copy of its animation of seed 0's first episode (stick figures)
  fig_options_<task>.png  a copy of the SPFFO run's options.png (Viterbi options against the
                          hidden mode on held-out demos), for every task with an SPFFO run
Only measured data is drawn: a task without runs gets no panel; nothing is interpolated.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from spffo_jax.reporting.cells import METHODS, TASKS, load_eval  # noqa: F401 (load_eval: the eval.jsonl reader)

COLORS = {m: f"C{i}" for i, m in enumerate(METHODS)}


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
            if k in ("epoch", "seed", "restart") or v is None or isinstance(v, list):
                continue
            by_name.setdefault(k, {}).setdefault(int(r["epoch"]), []).append(float(v))
    return {k: (np.array(sorted(d)), np.array([np.mean(d[e]) for e in sorted(d)])) for k, d in by_name.items()}


def _band(ax, epochs, returns, method):
    mean, std = returns.mean(1), returns.std(1)
    ax.plot(epochs, mean, color=COLORS.get(method), label=f"{method} ({returns.shape[1]} seeds)")
    if returns.shape[1] > 1:
        ax.fill_between(epochs, mean - std, mean + std, color=COLORS.get(method), alpha=0.2, linewidth=0)


def _references(ax, cell):
    for key, style, name in (("expert_return", "k--", "expert"), ("random_return", "k:", "random")):
        if cell.get(key) is not None:
            ax.axhline(cell[key], color="k", linestyle=style[1:], linewidth=0.8, label=name)


def _curve(cell) -> tuple[np.ndarray, np.ndarray] | None:
    c = cell.get("curve")
    return None if c is None else (np.asarray(c["epochs"]), np.asarray(c["per_seed"], dtype=float))


def _return_panel(ax, cells: dict, task: str) -> None:
    """Every method's evaluation curve on `task` (cells' stored curves), with the expert and
    random references."""
    ref = None
    for method in METHODS:
        cell = cells.get(f"{method}|{task}")
        curve = None if cell is None else _curve(cell)
        if curve is not None:
            _band(ax, *curve, method)
            ref = ref or cell
    if ref is not None:
        _references(ax, ref)
    if ax.lines:
        ax.legend(fontsize=7)


def fig2(cells: dict, path: Path) -> list[str]:
    import matplotlib.pyplot as plt

    tasks = [t for t in TASKS if any(c["task"] == t and _curve(c) is not None for c in cells.values())]
    if not tasks:
        return []
    cols = min(3, len(tasks))
    rows = -(-len(tasks) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
    for ax, task in zip(axes.flat, tasks):
        _return_panel(ax, cells, task)
        ax.set(title=task, xlabel="epoch", ylabel="return (deterministic)")
    for ax in list(axes.flat)[len(tasks):]:
        ax.axis("off")
    fig.suptitle("Learning curves: return of the learned policy in MJX (mean ± std over seeds)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return tasks


def fig3(cells: dict, spffo_run: Path | None, path: Path, title: str = "Biped: training curves") -> bool:
    """Return curves of the biped cells; likelihood and violation rates from the SPFFO run's metrics.jsonl."""
    import matplotlib.pyplot as plt

    biped = {k: c for k, c in cells.items() if c["task"] == "biped"}
    if not biped:
        return False
    fig, (ax_r, ax_l, ax_v) = plt.subplots(1, 3, figsize=(14, 3.6))
    _return_panel(ax_r, biped, "biped")
    ax_r.set(title="return (deterministic policy)", xlabel="epoch")
    if spffo_run is not None:
        metrics = load_metrics(spffo_run)
        for key, label in (("log_likelihood", "train (expected complete-data)"), ("selection_score", "validation (selection score)")):
            if key in metrics:
                ax_l.plot(*metrics[key], label=label)
        for key in sorted(k for k in metrics if k.startswith("violation/")):
            ax_v.plot(*metrics[key], label=key.split("/", 1)[1])
    ax_l.set(title="SPFFO log-likelihood per step", xlabel="epoch")
    ax_v.set(title="SPFFO: fraction of constraint components violated", xlabel="epoch", ylim=(-0.02, 1.02))
    for ax in (ax_l, ax_v):
        if ax.lines:
            ax.legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def write_all(cells: dict, here: dict, out: Path) -> list[str]:
    """Every figure the Table 2 cells allow: `cells` ({"row|task": {"method", "task", "curve",
    "expert_return", "random_return"}}, tables._figure_cells) and `here` ({(row, task): run
    directory} of the cells whose run is on this machine); returns what was written. Where a cell
    has no stored curve (rows migrated from a table that kept none), redrawing fig2 would drop
    its line, so fig2 stays as it was. fig3 is redrawn where the SPFFO biped run is here (its
    likelihood and violation panels need it), naming the biped methods whose curve is missing."""
    import matplotlib

    matplotlib.use("Agg")
    blind = {k for k, c in cells.items() if "curve" not in c}
    wrote = []
    if blind:
        print(f"fig2_curves.png left as it was: {len(blind)} cells have no stored curve")
    elif tasks := fig2(cells, out / "fig2_curves.png"):
        wrote.append(f"fig2_curves.png ({', '.join(tasks)})")
    spffo_run = here.get(("SPFFO", "biped"))
    if spffo_run is not None:
        missing = sorted(k.split("|")[0] for k in blind if k.endswith("|biped"))
        note = f" (no stored return curve: {', '.join(missing)})" if missing else ""
        if fig3(cells, spffo_run, out / "fig3_biped_curves.png", title="Biped: training curves" + note):
            wrote.append("fig3_biped_curves.png" + note)
        for name in ("fig4_biped_walk.png", "biped_walk.gif"):
            if (spffo_run / name).exists():
                shutil.copyfile(spffo_run / name, out / name)
                wrote.append(name)
    else:
        print("fig3_biped_curves.png left as it was: the SPFFO biped run is not here")
    for (method, task), where in sorted(here.items()):
        src = Path(where) / "options.png"
        if method == "SPFFO" and src.exists():
            shutil.copyfile(src, out / f"fig_options_{task}.png")
            wrote.append(f"fig_options_{task}.png")
    return wrote
