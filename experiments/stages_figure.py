"""The staged tasks' figure: each method's first-seed paths, stored per invocation of
experiments/stages.py under OUT/stages_paths/, and one figure drawn from all of them
(OUT/stages_paths.png: one row per task, one column per method).

The paths are stored rather than the rollouts so that methods run in separate invocations, or
on another machine, join one figure.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np

import envs
from envs import patrol, pointmass

MAX_PATHS = 12
PATH_INFO = ("stage", "visits", "prefix", "success")  # the env bookkeeping the figure reads, where the task has it


def _paths_file(out: Path, name: str, task: str) -> Path:
    slug = "".join(c if c.isalnum() else "_" for c in name).strip("_").lower()
    return out / "stages_paths" / f"{task}__{slug}.npz"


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
