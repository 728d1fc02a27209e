"""An expert run's card (experiments/train_experts.py): opened or continued for a new training
piece, and written atomically after each evaluation with its rows."""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

import jax
import numpy as np

from envs import commands
from spffo_jax import atomic


def _scalar(x):
    return float(np.asarray(x))


def open_card(task: str, out: Path, trainer: str, cfg, seed: int, resume: bool, env, log):
    """(card, its new piece, env steps done, the previous card or None) for a run of ``trainer``.

    The piece is None when the previous card has all of ``cfg.num_timesteps`` already.

    ``resume`` continues the card in ``out`` when it was trained with the same trainer and
    ``num_envs`` (another ``num_envs`` is refused: the run's batches would change); a card of
    another trainer is left to be replaced, since its networks cannot be continued.
    """
    card_path = out / f"{task}.json"
    previous = json.loads(card_path.read_text()) if resume and card_path.exists() else None
    if previous is not None and previous.get("trainer", "ppo") != trainer:
        log(f"[{task}] {card_path.name} was trained with {previous.get('trainer', 'ppo')}; "
            f"starting a {trainer} run from scratch (its files are replaced at the first evaluation)")
        previous = None
    if previous is not None and previous.get(trainer, {}).get("num_envs") != cfg.num_envs:
        raise SystemExit(f"--resume: {card_path} was trained with num_envs={previous[trainer]['num_envs']}, "
                         f"not {cfg.num_envs}; resume with the same settings or start a new --out")
    done = int(previous.get("env_steps", 0)) if previous else 0
    if previous is not None and done >= cfg.num_timesteps:
        log(f"[{task}] already trained {done} of {cfg.num_timesteps} env steps; nothing to do")
        return previous, None, done, previous
    if previous is not None and "pieces" not in previous:
        previous["pieces"] = [{"index": 0, "env_steps_start": 0, "env_steps_end": done,
                               "wall_s": previous.get("wall_s", 0.0), "device": previous.get("device")}]
    index = len(previous["pieces"]) if previous else 0
    piece = {"index": index, "env_steps_start": done, "device": jax.devices()[0].device_kind,
             "jax": jax.__version__, "seed": seed + index,
             "gpu_sharing": os.environ.get("SPFFO_GPU_SHARING", "none")}
    card = previous or {
        "task": task,
        "trainer": trainer,
        "mechanism": commands.describe(task),
        trainer: {k: v for k, v in dataclasses.asdict(cfg).items() if k not in ("source", "policy_hidden")},
        f"{trainer}_source": cfg.source,
        "seed": seed,
        "device": jax.devices()[0].device_kind,
        "jax": jax.__version__,
        "network": {"observation_size": int(env.observation_size), "action_size": int(env.action_size),
                    "policy_hidden": list(cfg.policy_hidden)},
        "evals": [],
        "pieces": [],
        "env_steps": 0,
        "complete": False,
    }
    # The notebook's plot ranges were once stored here as a "reference_return": the top of a
    # training plot's y axis, not a result of any run, so it is dropped.
    card.pop("reference_return", None)
    card.pop("reference_source", None)
    card[trainer]["num_timesteps"] = cfg.num_timesteps
    card["complete"] = False
    card["pieces"].append(piece)
    return card, piece, done, previous


class CardWriter:
    """Writes the card atomically after each evaluation and appends the evaluation rows."""

    def __init__(self, card: dict, piece: dict, path: Path, done: int, task: str, log):
        self.card, self.piece, self.path, self.done, self.task, self.log = card, piece, path, done, task, log
        self.start = time.perf_counter()
        self.wall_before = sum(p.get("wall_s", 0.0) for p in card["pieces"][:-1])

    def write(self):
        self.piece["wall_s"] = round(time.perf_counter() - self.start, 1)
        self.card["wall_s"] = round(self.wall_before + self.piece["wall_s"], 1)  # over all pieces
        atomic.write_text(self.path, json.dumps(self.card, indent=2) + "\n")

    def saved(self, step: int):
        self.card["env_steps"] = self.piece["env_steps_end"] = self.done + int(step)
        self.write()

    def progress(self, step, metrics):
        if step == 0 and self.done > 0:
            return  # a resumed piece's step-0 evaluation repeats the last one of the previous piece
        row = {"env_steps": self.done + int(step),
               "wall_s": round(self.wall_before + time.perf_counter() - self.start, 1)}
        for key in ("eval/episode_reward", "eval/episode_reward_std", "eval/episode_task_reward",
                    "eval/avg_episode_length"):
            if key in metrics:
                row[key.split("/", 1)[1]] = _scalar(metrics[key])
        if "training/sps" in metrics:
            row["sps"] = _scalar(metrics["training/sps"])
        if "first_eval_wall_s" not in self.piece:
            self.piece["first_eval_wall_s"] = round(time.perf_counter() - self.start, 1)  # compile + first eval
        self.card["evals"].append(row)
        self.write()
        self.log(f"[{self.task}] {row}")

    def finish(self):
        self.card["complete"] = True
        self.write()
        return self.card
