"""What experiments/stages.py writes from its run lines: the success table and per-seed list of
OUT/stages.md, and the figure, from each method's first-seed paths stored per invocation under
OUT/stages_paths/ (OUT/stages_paths.png: one row per task, one column per method).

Both are rebuilt from what is stored (the lines of OUT/stages_runs.jsonl, the paths' files)
rather than from one invocation's results, so that methods run in separate invocations, or on
another machine, join one table and one figure.
"""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace
from typing import NamedTuple

import numpy as np

import envs
from envs import patrol, pointmass


def _latest_lines(path: Path) -> dict:
    """{(method, task, seed): its last line in `path`}: a later line replaces an earlier one."""
    latest = {}
    if path.exists():
        for line in path.read_text().splitlines():
            if line.strip():
                r = json.loads(line)
                latest[(r["method"], r["task"], r["seed"])] = r
    return latest


def read_runs(path: Path, order) -> dict:
    """{method: {task: [success per seed]}} from every line of `path` (a later line for the same
    (task, method, seed) replaces an earlier one), methods in `order` (the table's rows)."""
    latest = _latest_lines(path)
    out = {}
    for name in order:
        for (m, task, _), r in sorted(latest.items(), key=lambda kv: kv[0][2]):
            if m == name:
                out.setdefault(name, {}).setdefault(task, []).append(r["success"])
    return out


class Settings(NamedTuple):
    """What the per-seed list says of one (method, task) besides its success."""

    betas: list  # sorted nll_beta values of its latest lines (lines before the field: 0.0)
    matches: list  # option matches in seed order, where recorded
    observability: list  # options_observability dicts in seed order, where recorded


def run_settings(path: Path) -> dict:
    """{(method, task): Settings} from the latest line of each seed."""
    betas, matches, observability = {}, {}, {}
    for (m, task, _), r in sorted(_latest_lines(path).items(), key=lambda kv: kv[0][2]):
        betas.setdefault((m, task), set()).add(r.get("nll_beta", 0.0 if m != "Expert" else None))
        if r.get("option_match") is not None:
            matches.setdefault((m, task), []).append(r["option_match"])
        if r.get("option_observability") is not None:
            observability.setdefault((m, task), []).append(r["option_observability"])
    return {k: Settings(sorted(v, key=lambda b: -1 if b is None else b), matches.get(k, []), observability.get(k, []))
            for k, v in betas.items()}


def table(results: dict, tasks) -> list[str]:
    lines = ["| method | " + " | ".join(tasks) + " |", "|---|" + "---|" * len(tasks)]
    for name, per_task in results.items():
        cells = [f"{100 * np.mean(per_task[t]):.1f} ± {100 * np.std(per_task[t]):.1f}" if t in per_task else ""
                 for t in tasks]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


class RowFacts(NamedTuple):
    """What the text of stages.md says of the rows stages.py configures beyond the defaults."""
    dwell_init: str  # the dwell row's warm start (stages.DWELL_INIT)
    floor_std: float  # the std-floor rows' floor on pi_L's std (stages.FLOOR_STD)
    gru: tuple[int, int]  # (units, Adam steps) of the GRU reference row (experiments/recurrent_bc.py)
    decision: tuple[int, int]  # (Adam steps its start holds, piece length) of the decision-point row


def write_markdown(path: Path, results: dict, tasks, opts, settings: dict | None, facts: RowFacts) -> None:
    settings = settings or {}

    none = Settings([], [], [])

    def beta(name, t):
        values = [b for b in settings.get((name, t), none).betas if b is not None]
        return f", nll_beta {' and '.join(f'{b:g}' for b in values)}" if values else ""

    def match(name, t):
        values = settings.get((name, t), none).matches
        return f"; options match the stage {', '.join(f'{m:.2f}' for m in values)}" if values else ""

    def observable(name, t):
        values = settings.get((name, t), none).observability
        if not values:
            return ""
        accuracy = ", ".join(f"{o['accuracy']:.2f}" for o in values)
        majority = ", ".join(f"{o['majority']:.2f}" for o in values)
        return f"; the observation predicts the options at {accuracy} (majority {majority})"

    per_seed = [f"- {name}, {t}: " + ", ".join(f"{100 * r:.1f}" for r in rates)
                + f" ({len(rates)} seeds{beta(name, t)}{match(name, t)}{observable(name, t)})"
                for name, per_task in results.items() for t, rates in per_task.items()]
    text = ["# Success on the staged memory tasks", "",
            "Written by `experiments/stages.py` from every run recorded in `stages_runs.jsonl` (one line per "
            "task, method and seed, with its commit, device and date). Success in percent of the MJX episodes "
            "of each seed, mean ± std over the seeds listed below. Patrol: the first 4 target visits are each the "
            "successor in the cycle of the one before (the first visit is free: no history decides it; "
            "`envs/patrol.py`); cue: the first goal reached is the cued one (`envs/cue.py`); patrol_signal: patrol's "
            "rule, on patrol with the expert's next target also written in two action entries that move nothing and "
            "are not observed (`envs/patrol_signal.py`). "
            "BC sees the observation only; the oracle is the same BC given the true stage as a one-hot, trained on "
            "the Markov control demos and acting with the env's own stage; the expert's seeds differ only in the "
            "episodes. BC and the oracle: `spffo_jax.baselines.bc` (policy (64, 64), Adam 3e-4) trained on "
            f"{opts.train_window or 'whole'}-step pieces. The methods with options (SPFFO, SPFFO plain EM, PFFO) "
            "have one option per stage (K = 3) and act with their deterministic policy (the filtered option's mean "
            "action); HIPS with its own segmentation. The diagnostic row is SPFFO's model fitted with its options "
            "given as labels (on patrol the env's next target: `envs.patrol.next_target_labels`; on cue the cue), acting without "
            "them as SPFFO does. The dwell row is SPFFO with a prior on how long the hidden variable lasts "
            "(`Config.min_dwell`: on cue 1000 steps, no switch within a trial) and the matching warm start "
            f"(`init = \"{facts.dwell_init}\"`), one initialisation per seed (`DWELL_PRIOR`, `dwell_spffo`). "
            f"The std-floor row is the dwell row with a floor of {facts.floor_std} on pi_L's std (`Config.min_std`, "
            "`floored_spffo`). "
            "The decision-point row is SPFFO, no dwell prior, with the same floor and a hindsight start "
            "(`init = \"decision_points\"`, `warm_start.decision_points`: each step labelled with the choice its "
            "demo makes at its next decision, a run of steps where the demos act differently from the same state), "
            f"the labels holding the posterior for the first {facts.decision[0]} Adam steps, then EM alone; trained on "
            f"{facts.decision[1]}-step pieces, so that a piece holds both the visit that sets an option and the wait it "
            "is carried over; one initialisation per seed (`decision_spffo`). "
            "The GRU row is a reference, not one of the paper's methods: BC whose policy carries a GRU state "
            f"({facts.gru[0]} units, squared error, {facts.gru[1]} Adam steps on whole demos; `experiments/recurrent_bc.py`), on the demos "
            "with the stage dropped, as BC sees them: what a policy that may remember learns without options. "
            "The per-seed list names the nll_beta of each fit (its training loss weighs each "
            "action dimension's log-density by its stop-gradient sigma^(2 beta), `spffo_jax.spffo.models."
            "beta_weighted_log_prob`; 0 is maximum likelihood) and, for the fits with options run since the field "
            "was recorded, how well their Viterbi options on the held-out demos match the stage success needs (the "
            "next target on patrol, the cue on cue; `metrics.option_recovery`, per seed), and how well one "
            "observation predicts those options (`stages.options_observability`: the held-out accuracy of a "
            "classifier of the current observation, `observability.mode_observability`, against the majority rate; "
            "near 1 for options the state already gives away, near the stage's own for options that carry it). "
            "Epochs and pieces per run are in `stages_runs.jsonl`.", "",
            *table(results, tasks), "", "Per seed:", "", *per_seed, ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(text))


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
