"""What experiments/stages.py writes from its run lines: the success table and per-seed list of
OUT/stages.md, and the figure, from each method's first-seed paths stored per invocation under
OUT/stages_paths/ (OUT/stages_paths.png: one row per task, one column per method).

Both are rebuilt from what is stored (the run store's rows in OUT/stages_runs.jsonl, of which a
cell takes only those whose settings and demos are its own, stages.SPEC; the paths' files)
rather than from one invocation's results, so that methods run in separate invocations, or on
another machine, join one table and one figure.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np

import envs
from envs import patrol, pointmass
from spffo_jax.reporting import render, store


def table(sel: dict, spec: dict) -> list[str]:
    """Success in percent, mean ± std over seeds, per row of `spec` with any cell measured; a cell
    with other seeds or episodes than the spec's shows them."""
    tasks = [c["column"] for c in store.columns_of(spec)]
    lines = ["| method | " + " | ".join(tasks) + " |", "|---|" + "---|" * len(tasks)]
    for r in spec["rows"]:
        mine = [sel.get((r["row"], t)) for t in tasks]
        if any(s is not None and s.members for s in mine):
            cells = ["" if s is None else render.marked(s, render.fmt(s.stat("success"), 1, scale=100)) for s in mine]
            lines.append(f"| {r['row']} | " + " | ".join(cells) + " |")
    return lines


def per_seed(sel: dict) -> list[str]:
    """One line per measured cell: each seed's success, the nll_beta of its fit, and, for fits
    with options run since the fields were recorded, how well their options match the stage and
    how well one observation predicts them."""
    lines = []
    for (name, task), s in sel.items():
        if not s.members:
            continue
        facts = [f"{len(s.members)} seeds" + ("" if s.complete else f" x {s.episodes} episodes")]
        if s.cell.settings.get("nll_beta") is not None:
            facts[0] += f", nll_beta {s.cell.settings['nll_beta']:g}"
        lines.append(f"- {name}, {task}: " + ", ".join(f"{100 * r:.1f}" for r in s.values("success"))
                     + f" ({'; '.join(facts + fit_facts(s))})")
    return lines


def fit_facts(s) -> list[str]:
    """What a cell's rows recorded of its fits beside success, per seed: how well the options
    match the stage and how well one observation predicts them (fits with options), and what the
    selection chose: the configuration of a reference that tunes (BC-RNN), SPFFO's restart with
    every restart's score."""
    facts = []
    matches = [m for m in s.values("option_match") if m is not None]
    if matches:
        facts.append("options match the stage " + ", ".join(f"{m:.2f}" for m in matches))
    obs = [o for o in s.values("option_observability") if o is not None]
    if obs:
        facts.append("the observation predicts the options at " + ", ".join(f"{o['accuracy']:.2f}" for o in obs)
                     + " (majority " + ", ".join(f"{o['majority']:.2f}" for o in obs) + ")")
    chosen = [c for c in s.values("chosen") if c is not None]
    tuned = [c for c in chosen if "heldout_nll" in c]
    if tuned:
        facts.append("tuning chose " + ", ".join(
            f"horizon {c.get('rnn_horizon') or 'episode'} lr {c['lr']:g} (held-out NLL {c['heldout_nll']:.3f})"
            for c in tuned))
    restarts = [c for c in chosen if "restart_scores" in c]
    if restarts:
        facts.append("restart scores " + ", ".join(
            "/".join(("*" if r == c["restart"] else "") + f"{x:.4f}" for r, x in enumerate(c["restart_scores"]))
            for c in restarts) + " (* kept)")
    return facts


def write_markdown(path: Path, spec: dict, cells: list, rows: list[dict]) -> list[str]:
    """OUT/stages.md from the run store's rows: the row definitions, the success table, a few
    lines on what the rows are, each seed, and the rows no cell uses; returns the table."""
    sel = store.select_all(rows, cells)
    lines = table(sel, spec)
    rest = store.unmatched(rows, sel.values())
    text = ["# Success on the staged memory tasks", "", *render.definitions(spec, cells), "", *lines, "",
            "Success in percent of the MJX episodes of each seed, mean ± std over seeds; written by "
            "`experiments/stages.py` from the rows of `stages_runs.jsonl` whose settings and demos are a cell's "
            "(the definitions above: each row's Config fields that differ from its method's defaults). Patrol: the "
            "first 4 target visits each follow the one before in the cycle (`envs/patrol.py`); cue: the first goal "
            "reached is the cued one (`envs/cue.py`); patrol_signal: patrol with the expert's next target also in "
            "two action entries that move nothing (`envs/patrol_signal.py`). BC sees the observation only; the oracle "
            "is BC on the Markov control demos, acting with the env's true stage; the expert's seeds differ only in "
            "the episodes; the diagnostic row is SPFFO fitted on the option labels it names, acting without them; "
            "the GRU row is a reference, not one of the paper's methods (`experiments/recurrent_bc.py`). Why each "
            "variant row is set as it is: the docstrings of `experiments/stages.py` and `results/README.md`.", "",
            "Per seed:", "", *per_seed(sel), "",
            "Other rows in the store (not in the table):", "",
            *(render.others(rest, cells, lambda r: f"{r['method']}, {r['task']}") or ["- none"]), ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(text))
    return lines


MAX_PATHS = 12
PATH_INFO = ("stage", "visits", "prefix", "success")  # the env bookkeeping the figure reads, where the task has it


def paths_name(name: str, task: str) -> str:
    """stages_paths/<file> of one method's first-seed paths on one task."""
    slug = "".join(c if c.isalnum() else "_" for c in name).strip("_").lower()
    return f"stages_paths/{task}__{slug}.npz"


def _paths_file(out: Path, name: str, task: str) -> Path:
    return out / paths_name(name, task)


def save_paths(out: Path, name: str, task: str, rollout) -> None:
    """The first MAX_PATHS episodes of one method's first seed (positions, mask and the env's
    bookkeeping the figure reads), so that a figure can join methods run in separate invocations."""
    path = _paths_file(out, name, task)
    path.parent.mkdir(parents=True, exist_ok=True)
    keep = {k: np.asarray(rollout.info[k])[:MAX_PATHS] for k in PATH_INFO if k in rollout.info}  # cue counts no visits
    np.savez_compressed(path, xy=np.asarray(rollout.obs)[:MAX_PATHS, :, :2].astype(np.float32),
                        mask=np.asarray(rollout.mask)[:MAX_PATHS], **keep)


def load_paths(out: Path, tasks, order) -> dict:
    """{(method, task): rollout-like namespace} of every method with stored paths, methods in `order`
    (the table's rows)."""
    found = {}
    for task in tasks:
        for name in order:
            path = _paths_file(out, name, task)
            if path.exists():
                z = np.load(path)
                found[(name, task)] = SimpleNamespace(obs=z["xy"], mask=z["mask"], info={k: z[k] for k in PATH_INFO if k in z})
    return found


def figure(path: Path, rollouts: dict, tasks, order, max_paths: int = MAX_PATHS) -> None:
    """One row per task, one column per method with stored paths (in `order`): recorded paths over
    the maze."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = ["tab:blue", "tab:orange", "tab:green"]
    methods = [m for m in order if any((m, t) in rollouts for t in tasks)]
    fig, axes = plt.subplots(len(tasks), len(methods), figsize=(3.2 * len(methods), 3.6 * len(tasks)),
                             squeeze=False)
    for r, task in enumerate(tasks):
        env = envs.make(task)
        maze, cyclic = env.maze, isinstance(env, patrol.Patrol)  # patrol and its variants: targets in a cycle
        for c, name in enumerate(methods):
            ax = axes[r, c]
            if (name, task) not in rollouts:  # no stored paths: say so rather than draw an empty maze
                ax.text(0.5, 0.5, f"{name}\nno stored paths", ha="center", va="center", fontsize=8, color="0.5",
                        transform=ax.transAxes)
                ax.set_axis_off()
                continue
            for k, end in enumerate(maze.ends):
                ax.plot([maze.junction[0], end[0]], [maze.junction[1], end[1]], color="0.85", lw=6, zorder=0)
                ax.add_patch(plt.Circle(end, 0.1, color=colours[k], alpha=0.25))
                ax.annotate(("T" if cyclic else "G") + str(k), end + [0.0, 0.13], ha="center")
            ax.plot([0, 0], [0, maze.junction[1]], color="0.85", lw=6, zorder=0)
            out = rollouts[(name, task)]
            stage = out.info["stage"]
            if cyclic:  # one episode, coloured by the stage it is in
                xy, m = out.obs[0, :, :2], out.mask[0]
                for t in range(int(m.sum()) - 1):
                    ax.plot(xy[t:t + 2, 0], xy[t:t + 2, 1], color=colours[int(stage[0, t])], lw=1)
                ax.set_title(f"{name}\nvisits {out.info['visits'][0, -1]}, in order {out.info['prefix'][0, -1]}",
                             fontsize=8)
            else:  # several trials, each coloured by its cue
                for e in range(min(max_paths, len(stage))):
                    n = int(out.mask[e].sum())
                    ax.plot(out.obs[e, :n, 0], out.obs[e, :n, 1], color=colours[int(stage[e, 0])], lw=0.8)
                ok = pointmass.episode_success(out.info, out.mask)
                ax.set_title(f"{name}\n{int(ok.sum())}/{len(ok)} reached the cued goal", fontsize=8)
            ax.set_aspect("equal")
            ax.set_xlim(-0.6, 0.6)
            ax.set_ylim(-0.2, 2.05)
            ax.set_xticks([])
            ax.set_yticks([])
        axes[r, 0].set_ylabel(f"{task} (colour: true stage)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
