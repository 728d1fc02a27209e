"""The bars an expert must pass before its demonstrations make a Table 2 column, measured on its card.

    python experiments/expert_bars.py --tasks hopper ant       # writes card["bars"] in data/experts/
    python experiments/expert_bars.py --tasks swimmer --episodes 16 --experts /tmp/experts  # a quick look

- **No fall** (the tasks that end on a fall: hopper, walker2d, ant, humanoid): at least 95% of
  128 evaluation episodes run the full 1000 steps.
- **Command tracking** (the six speed-command tasks): for each commanded speed, the mean forward
  speed over the steps under that command is within 20% of it. Their reward is our own
  (``envs.commands.SpeedCommand``), so no public return applies to it.
- **The plain task's return** (pusher, humanoidstandup: a hidden work/rest stage, no command):
  mean and std over the episodes, beside a public run's number for that task and trainer where
  one is known (``PUBLIC_RETURN``, with its source), or a statement that none is.

The episodes run as the expert was trained, in ``commands.training_env`` (the command switching
on its semi-Markov schedule, in the expert's observation), with the deterministic action, so the
bars measure the policy that draws the demonstrations. The first ``SETTLE`` steps after each
switch (and after the reset) are left out of the tracking means: the robot is still changing
speed there, and the demos' settled gait is what the bar is about.
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
from pathlib import Path

import jax
import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

import envs  # noqa: E402
from envs import commands, experts  # noqa: E402
from spffo_jax import atomic  # noqa: E402
from spffo_jax.evaluation.summary import provenance  # noqa: E402

FALL_TASKS = ("hopper", "walker2d", "ant", "humanoid")
NO_FALL = 0.95
TRACKING = 0.20
SETTLE = 50
EPISODES = 128
#: Public returns of the plain tasks, where one is known for the same MJX task and trainer:
#: (return, source). None where we know of no stored number (the Brax training notebook shows
#: curves only).
PUBLIC_RETURN: dict[str, tuple[float, str] | None] = {"pusher": None, "humanoidstandup": None}


def steps_since_switch(command: np.ndarray) -> np.ndarray:
    """[E, T] steps since the command last changed (0 at the reset and at each switch)."""
    switched = np.ones(command.shape, bool)
    switched[:, 1:] = command[:, 1:] != command[:, :-1]
    index = np.broadcast_to(np.arange(command.shape[1]), command.shape)
    last = np.maximum.accumulate(np.where(switched, index, 0), axis=1)
    return index - last


def tracking(velocity: np.ndarray, command: np.ndarray, mask: np.ndarray, speeds, settle: int = SETTLE) -> dict:
    """Per commanded speed: the mean forward speed over its settled, live steps and the bar."""
    settled = mask & (steps_since_switch(command) >= settle)
    rows = {}
    for s in speeds:
        sel = settled & np.isclose(command, s)
        n = int(sel.sum())
        mean = float(velocity[sel].mean()) if n else float("nan")
        rel = abs(mean - s) / s if n else float("nan")
        rows[f"{s:g}"] = {"mean_speed": round(mean, 4), "relative_error": round(rel, 4), "steps": n,
                          "pass": bool(n and rel <= TRACKING)}
    return rows


def measure(task: str, experts_dir: Path, episodes: int = EPISODES, seed: int = 0) -> dict:
    """The bars of ``task``'s expert, measured in ``episodes`` episodes of 1000 steps."""
    expert = experts.load(task, experts_dir)
    env = commands.training_env(task, envs.make(task))
    length = envs.registry.EPISODE_LENGTH
    out = envs.rollout(env, expert.policy_fn, expert.params, jax.random.PRNGKey(seed), episodes, length,
                       return_trajectory=True)
    lengths, mask = np.asarray(out.lengths), np.asarray(out.mask)
    task_return = (np.asarray(out.info.get("task_reward", out.reward)) * mask).sum(1)
    bars = {"episodes": episodes, "seed": seed, "episode_length": length, "env_steps": expert.card.get("env_steps"),
            "trainer": expert.card.get("trainer", "ppo"),
            "task_return": {"mean": round(float(task_return.mean()), 1), "std": round(float(task_return.std()), 1),
                            "std_convention": "population (ddof 0) over episodes"},
            "mean_length": round(float(lengths.mean()), 1),
            "full_length_fraction": round(float((lengths == length).mean()), 4)}
    checks = []
    if task in FALL_TASKS:
        bars["no_fall"] = {"bar": f">= {NO_FALL:.0%} of episodes run {length} steps",
                           "pass": bars["full_length_fraction"] >= NO_FALL}
        checks.append(bars["no_fall"]["pass"])
    if task in commands.SPEEDS:
        rows = tracking(np.asarray(out.info["x_velocity"]), np.asarray(out.info["command_speed"]), mask,
                        commands.SPEEDS[task])
        bars["tracking"] = {"bar": f"mean forward speed within {TRACKING:.0%} of each commanded speed "
                                   f"(steps {SETTLE} or more after a switch)", "per_command": rows,
                            "pass": all(r["pass"] for r in rows.values())}
        checks.append(bars["tracking"]["pass"])
    if task in commands.STAGED:
        public = PUBLIC_RETURN.get(task)
        bars["public_return"] = ({"return": public[0], "source": public[1]} if public else
                                 "no public number known for this MJX task and trainer")
    bars["pass"] = all(checks) if checks else None  # None: no bar applies (the return is reported)
    bars["measured"] = {**provenance(), "date": datetime.date.today().isoformat()}
    return bars


def write_bars(task: str, experts_dir: Path, bars: dict) -> None:
    """card["bars"] = bars, the card rewritten atomically."""
    path = experts_dir / f"{task}.json"
    card = json.loads(path.read_text())
    card["bars"] = bars
    atomic.write_text(path, json.dumps(card, indent=2) + "\n")


def current(card: dict) -> dict | None:
    """The card's bars if they were measured on the parameters the card names now, else None: a
    run trained on after its bars were measured keeps the old ones on its card until they are
    measured again (a resumed run copies the card it continues)."""
    bars = card.get("bars")
    return bars if bars and bars.get("env_steps") == card.get("env_steps") else None


def verdict(bars: dict | None) -> str:
    """'pass', 'below its bar', 'no bar' (a plain task's return, reported) or 'not measured'."""
    if not bars:
        return "not measured"
    return {True: "pass", False: "below its bar", None: "no bar"}[bars["pass"]]


def summary_line(task: str, bars: dict) -> str:
    parts = [f"{task}: {verdict(bars)}", f"full-length {bars['full_length_fraction']:.0%}",
             f"return {bars['task_return']['mean']:.0f} ± {bars['task_return']['std']:.0f}"]
    for s, r in bars.get("tracking", {}).get("per_command", {}).items():
        parts.append(f"v@{s}={r['mean_speed']:.2f}")
    return ", ".join(parts)


def _piece_sps(card: dict) -> str:
    """Env steps/s per process of each GPU piece, from its env steps and its wall time after the
    first evaluation (the compile), with the device and how the GPU was shared."""
    out = []
    for piece in card.get("pieces", []):
        steps = piece.get("env_steps_end", piece.get("env_steps_start", 0)) - piece.get("env_steps_start", 0)
        train_s = piece.get("wall_s", 0) - piece.get("first_eval_wall_s", 0)
        if steps > 0 and train_s > 0 and "first_eval_wall_s" in piece:
            out.append(f"{steps / train_s / 1e3:.0f}k ({piece.get('device', '?')}, "
                       f"{piece.get('gpu_sharing', 'sharing not recorded')})")
    return "; ".join(out)


def write_report(experts_dir: Path, path: Path) -> None:
    """results/experts.md: one row per expert card, its bars and what its training measured."""
    lines = ["# Experts (data/experts)", "",
             "Generated by `experiments/expert_bars.py` from the cards `data/experts/<task>.json`. Bars: no fall "
             f"(>= {NO_FALL:.0%} of {EPISODES} episodes run 1000 steps; hopper, walker2d, ant, humanoid), command "
             f"tracking (mean forward speed within {TRACKING:.0%} of each command, steps {SETTLE}+ after a switch; "
             "the six speed-command tasks), or none (pusher, humanoidstandup: their return is reported; we know of "
             "no public number for these MJX tasks and trainers). Return: the task's own reward, mean ± population "
             "std (ddof 0) over the episodes. Env steps/s: per process, per training piece, after its compile. "
             "The biped's expert is model-based (`envs/biped_expert.py`), not trained.", "",
             "| task | trainer | env steps | verdict | full-length episodes | mean speed per command (m/s) | "
             "return | measured | env steps/s per process (device, sharing) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for card_path in sorted(Path(experts_dir).glob("*.json")):
        card = json.loads(card_path.read_text())
        bars, stale = current(card), card.get("bars")
        speeds = ", ".join(f"{s}: {r['mean_speed']:.2f}" for s, r in (bars or {}).get("tracking", {})
                           .get("per_command", {}).items())
        budget = card.get(card.get("trainer", "ppo"), {}).get("num_timesteps")
        done = f" of {budget / 1e6:.2f}M" if budget and card.get("env_steps", 0) < budget else ""
        full = f"{bars['full_length_fraction']:.0%}" if bars else ""
        ret = f"{bars['task_return']['mean']:.0f} ± {bars['task_return']['std']:.0f}" if bars else ""
        measured = " ".join(str((bars or {}).get("measured", {}).get(k, "")) for k in ("date", "device"))
        state = verdict(bars) if bars or not stale else \
            f"not measured at these steps ({verdict(stale)} at {stale.get('env_steps', 0) / 1e6:.2f}M)"
        lines.append(f"| {card['task']} | {card.get('trainer', 'ppo')} | {card.get('env_steps', 0) / 1e6:.2f}M{done} | "
                     f"{state} | {full} | {speeds} | {ret} | {measured} | {_piece_sps(card)} |")
    path.write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", default=[])
    p.add_argument("--experts", default=str(experts.EXPERTS_DIR))
    p.add_argument("--episodes", type=int, default=EPISODES)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-write", action="store_true", help="print the bars without writing the cards")
    p.add_argument("--report-only", action="store_true", help="measure nothing: rewrite results/experts.md")
    opts = p.parse_args(argv)
    if opts.report_only:
        write_report(Path(opts.experts), REPO_ROOT / "results" / "experts.md")
        return 0
    known = sorted(set(commands.SPEEDS) | set(commands.STAGED))
    bad = [t for t in opts.tasks if t not in known]
    if bad:
        p.error(f"no expert bars for {', '.join(bad)}; tasks with PPO/SAC experts: {', '.join(known)}")
    if opts.episodes < 1:
        p.error("--episodes must be positive")
    directory = Path(opts.experts)
    missing = [t for t in opts.tasks if not (directory / f"{t}.json").exists()]
    if missing:
        p.error(f"no expert card in {directory} for {', '.join(missing)}")
    for task in opts.tasks:
        bars = measure(task, directory, opts.episodes, opts.seed)
        if not opts.no_write:
            write_bars(task, directory, bars)
        print(summary_line(task, bars), flush=True)
    if not opts.no_write and directory.resolve() == experts.EXPERTS_DIR.resolve():
        write_report(directory, REPO_ROOT / "results" / "experts.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
