"""Train a task's expert with Brax's own PPO on the MJX env (a GPU job; runs tiny on CPU).

    python experiments/train_experts.py --task ant                       # reference budget
    python experiments/train_experts.py --task ant --timesteps 30000000  # a shorter run
    .venv/bin/python experiments/train_experts.py --task hopper --tiny --out /tmp/experts  # CPU smoke

The locomotion tasks train on the commanded env of ``envs.commands`` (target speed in the
observation); pusher and humanoidstandup on the plain task. Writes ``OUT/<task>.msgpack``
(normaliser + policy) after every evaluation, so a run cut off keeps its last policy, and
``OUT/<task>.json``, the card (hyper-parameters and their source, env steps, wall and compile
time, device, evaluation returns over training). Set JAX_DEFAULT_MATMUL_PRECISION=highest on a
GPU (TF32 matmuls destabilise PPO); this script sets it if unset.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")

import jax  # noqa: E402
import numpy as np  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

NOTEBOOK = "Brax training notebook (google/brax notebooks/training.ipynb), its train_fn table"


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    num_timesteps: int
    num_envs: int
    batch_size: int
    num_minibatches: int
    num_updates_per_batch: int
    unroll_length: int
    discounting: float
    learning_rate: float
    entropy_cost: float
    reward_scaling: float
    num_evals: int = 10
    normalize_observations: bool = True
    episode_length: int = 1000
    num_eval_envs: int = 128
    policy_hidden: tuple[int, ...] = (32, 32, 32, 32)  # Brax's default policy network
    source: str = NOTEBOOK


CONFIGS: dict[str, PPOConfig] = {
    "ant": PPOConfig(50_000_000, 4096, 2048, 32, 4, 5, 0.97, 3e-4, 1e-2, 10.0),
    "humanoid": PPOConfig(50_000_000, 2048, 1024, 32, 8, 10, 0.97, 3e-4, 1e-3, 0.1),
    "humanoidstandup": PPOConfig(100_000_000, 2048, 1024, 32, 8, 15, 0.97, 6e-4, 1e-2, 0.1, num_evals=20),
    "halfcheetah": PPOConfig(50_000_000, 2048, 512, 32, 8, 20, 0.95, 3e-4, 1e-3, 1.0, num_evals=20),
    "pusher": PPOConfig(50_000_000, 2048, 512, 16, 8, 30, 0.95, 3e-4, 1e-2, 5.0, num_evals=20),
    # The notebook trains hopper and walker2d with SAC and has no swimmer: ours, ant-like PPO
    # with a longer unroll; swimmer needs a long horizon (discount 0.995) and larger rewards.
    "hopper": PPOConfig(50_000_000, 2048, 1024, 32, 8, 10, 0.97, 3e-4, 1e-3, 1.0,
                        source="ours (the notebook uses SAC for hopper)"),
    "walker2d": PPOConfig(50_000_000, 2048, 1024, 32, 8, 10, 0.97, 3e-4, 1e-3, 1.0,
                          source="ours (the notebook uses SAC for walker2d)"),
    "swimmer": PPOConfig(30_000_000, 2048, 1024, 32, 8, 10, 0.995, 3e-4, 1e-3, 10.0,
                         source="ours (not in the notebook)"),
}

#: The notebook's plot ranges (y-axis max) per task: what a full reference training reaches.
REFERENCE_RETURN = {"ant": 8000, "halfcheetah": 8000, "hopper": 2500, "humanoid": 13000,
                    "humanoidstandup": 75000, "walker2d": 5000, "pusher": 0}

TINY = dict(num_timesteps=2_000, num_envs=4, batch_size=4, num_minibatches=2, num_updates_per_batch=1,
            unroll_length=5, num_evals=2, episode_length=50, num_eval_envs=4)


def install_jax_compat() -> None:
    """Brax 0.14.2 calls jax.device_put_replicated/_sharded, which JAX 0.11 removed."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    def _sharding(devices):
        return NamedSharding(Mesh(np.array(devices), ("d",)), PartitionSpec("d"))

    if not hasattr(jax, "device_put_replicated"):
        def device_put_replicated(x, devices):
            stacked = jax.tree.map(lambda a: np.stack([np.asarray(a)] * len(devices)), x)
            return jax.device_put(stacked, _sharding(devices))

        jax.device_put_replicated = device_put_replicated
    if not hasattr(jax, "device_put_sharded"):
        def device_put_sharded(shards, devices):
            stacked = jax.tree.map(lambda *a: np.stack([np.asarray(v) for v in a]), *shards)
            return jax.device_put(stacked, _sharding(devices))

        jax.device_put_sharded = device_put_sharded


def _scalar(x):
    return float(np.asarray(x))


def _resume_path(out: Path, task: str) -> Path:
    return out / f"{task}.resume.msgpack"


def _save_resume(path: Path, env_steps: int, params) -> None:
    """Everything Brax's PPO can restore (normaliser, policy, value) with the env steps done.

    Written to a temporary file and renamed, so a run killed mid-write keeps the previous one.
    """
    import flax.serialization

    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(flax.serialization.to_bytes({"env_steps": np.int64(env_steps), "params": tuple(params)}))
    os.replace(tmp, path)


def flax_from_bytes(template, data: bytes):
    import flax.serialization

    return flax.serialization.from_bytes(template, data)


def _load_resume(path: Path, networks, observation_size: int):
    import flax.serialization

    from envs import experts

    normalizer, policy = experts.params_template(networks, observation_size)
    value = networks.value_network.init(jax.random.PRNGKey(0))
    template = {"env_steps": np.int64(0), "params": (normalizer, policy, value)}
    state = flax.serialization.from_bytes(template, path.read_bytes())
    return int(state["env_steps"]), state["params"]


def train(task: str, out: Path, cfg: PPOConfig, seed: int = 0, log=print, resume: bool = False) -> dict:
    """Train (or, with ``resume``, continue) the expert of ``task``; returns its card.

    After every evaluation the run writes ``<task>.msgpack`` (normaliser + policy, what
    ``envs.experts.load`` reads), ``<task>.resume.msgpack`` (normaliser, policy and value
    network with the env steps done) and the card. ``resume=True`` continues from the
    resume file: Brax's PPO takes the three networks through ``restore_params`` and trains
    the steps still missing from ``cfg.num_timesteps``. Brax restores no optimiser state,
    so Adam's moments start again at zero in each piece; the card lists every piece.
    """
    install_jax_compat()
    from brax.training.agents.ppo import train as ppo

    import envs
    from envs import commands, experts

    env = commands.training_env(task, envs.make(task))
    networks = experts.make_networks(env.observation_size, env.action_size, cfg.policy_hidden)
    out.mkdir(parents=True, exist_ok=True)
    card_path, params_path, resume_path = out / f"{task}.json", out / f"{task}.msgpack", _resume_path(out, task)
    start = time.perf_counter()
    done, restore, restore_value = 0, None, True
    previous = json.loads(card_path.read_text()) if resume and card_path.exists() else None
    if resume and previous is not None and resume_path.exists():
        done, restore = _load_resume(resume_path, networks, env.observation_size)
        if previous.get("ppo", {}).get("num_envs") != cfg.num_envs:
            raise SystemExit(f"--resume: {card_path} was trained with num_envs={previous['ppo']['num_envs']}, "
                             f"not {cfg.num_envs}; resume with the same settings or start a new --out")
    elif resume and previous is not None and params_path.exists() and previous.get("env_steps"):
        # An expert saved before resume files existed: its normaliser and policy go on, the
        # value network starts afresh (Brax's restore_value_fn=False).
        done = int(previous["env_steps"])
        normalizer, policy = flax_from_bytes(experts.params_template(networks, env.observation_size),
                                             params_path.read_bytes())
        restore, restore_value = (normalizer, policy, None), False
        log(f"[{task}] continuing {params_path.name} at {done} env steps with a new value network")
    elif resume:
        log(f"[{task}] nothing to resume in {out} (no {resume_path.name}); starting from scratch")
        previous = None
    if previous is not None and done >= cfg.num_timesteps:
        log(f"[{task}] already trained {done} of {cfg.num_timesteps} env steps; nothing to do")
        return previous
    if previous is not None and "pieces" not in previous:
        previous["pieces"] = [{"index": 0, "env_steps_start": 0, "env_steps_end": previous.get("env_steps", 0),
                               "wall_s": previous.get("wall_s", 0.0), "device": previous.get("device")}]
    piece = {"index": len(previous["pieces"]) if previous else 0, "env_steps_start": done,
             "device": jax.devices()[0].device_kind, "jax": jax.__version__, "seed": seed + (len(previous["pieces"]) if previous else 0)}
    card = previous or {
        "task": task,
        "mechanism": commands.describe(task),
        "ppo": {k: v for k, v in dataclasses.asdict(cfg).items() if k not in ("source", "policy_hidden")},
        "ppo_source": cfg.source,
        "reference_return": REFERENCE_RETURN.get(task),
        "reference_source": f"{NOTEBOOK}: plot range (y max) of the task's training curve",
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
    card["ppo"]["num_timesteps"] = cfg.num_timesteps
    card["complete"] = False
    card.setdefault("pieces", [])
    card["pieces"].append(piece)
    wall_before = sum(p.get("wall_s", 0.0) for p in card["pieces"][:-1])

    def write_card():
        piece["wall_s"] = round(time.perf_counter() - start, 1)
        card["wall_s"] = round(wall_before + piece["wall_s"], 1)  # over all pieces
        tmp = card_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(card, indent=2) + "\n")
        os.replace(tmp, card_path)

    def progress(step, metrics):
        if step == 0 and done > 0:
            return  # a resumed piece's step-0 evaluation repeats the last one of the previous piece
        row = {"env_steps": done + int(step), "wall_s": round(wall_before + time.perf_counter() - start, 1)}
        for key in ("eval/episode_reward", "eval/episode_reward_std", "eval/episode_task_reward", "eval/avg_episode_length"):
            if key in metrics:
                row[key.split("/", 1)[1]] = _scalar(metrics[key])
        if "training/sps" in metrics:
            row["sps"] = _scalar(metrics["training/sps"])
        if "first_eval_wall_s" not in piece:
            piece["first_eval_wall_s"] = round(time.perf_counter() - start, 1)  # compile + first evaluation
        card["evals"].append(row)
        write_card()
        log(f"[{task}] {row}")

    def save_params(step, make_policy, params):
        if step == 0 and done > 0:
            return
        params_path.write_bytes(experts.to_bytes(params[0], params[1]))
        _save_resume(resume_path, done + int(step), params)
        card["env_steps"] = piece["env_steps_end"] = done + int(step)
        write_card()

    remaining = cfg.num_timesteps - done
    # Evaluations keep their spacing across pieces: a piece of a third of the steps gets a third of the
    # intervals between them (Brax's num_evals counts the one at step 0 too).
    num_evals = 1 + max(1, round((cfg.num_evals - 1) * remaining / cfg.num_timesteps))
    kwargs = {k: getattr(cfg, k) for k in ("num_envs", "batch_size", "num_minibatches",
                                           "num_updates_per_batch", "unroll_length", "discounting",
                                           "learning_rate", "entropy_cost", "reward_scaling",
                                           "normalize_observations", "episode_length", "num_eval_envs")}
    ppo.train(
        environment=env,
        num_timesteps=remaining,
        num_evals=num_evals,
        action_repeat=1,
        seed=piece["seed"],
        network_factory=lambda obs_size, act_size, preprocess_observations_fn: networks,
        progress_fn=progress,
        policy_params_fn=save_params,
        restore_params=restore,
        restore_value_fn=restore_value,
        **kwargs,
    )
    card["complete"] = True
    write_card()
    return card


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", required=True, choices=sorted(CONFIGS))
    p.add_argument("--out", default=str(REPO_ROOT / "data" / "experts"))
    p.add_argument("--timesteps", type=int, default=None, help="override the config's num_timesteps")
    p.add_argument("--num-evals", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tiny", action="store_true", help="a few thousand steps with 4 envs: a CPU smoke test")
    p.add_argument("--resume", action="store_true",
                   help="continue from OUT/<task>.resume.msgpack (the last evaluation of an earlier, cut run)")
    opts = p.parse_args(argv)
    cfg = CONFIGS[opts.task]
    if opts.tiny:
        cfg = dataclasses.replace(cfg, **TINY)
    if opts.timesteps is not None:
        if opts.timesteps < 1:
            p.error("--timesteps must be positive")
        cfg = dataclasses.replace(cfg, num_timesteps=opts.timesteps)
    if opts.num_evals is not None:
        cfg = dataclasses.replace(cfg, num_evals=opts.num_evals)
    card = train(opts.task, Path(opts.out), cfg, seed=opts.seed, resume=opts.resume)
    last = card["evals"][-1] if card["evals"] else {}
    print(json.dumps({"task": opts.task, "env_steps": card.get("env_steps"), "wall_s": round(card["wall_s"], 1),
                      "episode_reward": last.get("episode_reward"), "episode_task_reward": last.get("episode_task_reward")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
