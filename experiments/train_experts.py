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
import functools
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")

import jax  # noqa: E402
import numpy as np  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

import envs  # noqa: E402
from envs import commands, experts  # noqa: E402
from experiments.expert_cards import CardWriter, open_card  # noqa: E402
from spffo_jax import atomic  # noqa: E402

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

@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Brax's SAC (``brax.training.agents.sac.train``); the fields are its keyword arguments."""

    num_timesteps: int
    num_envs: int
    batch_size: int
    grad_updates_per_step: int
    discounting: float
    learning_rate: float
    reward_scaling: float
    num_evals: int = 20
    normalize_observations: bool = True
    episode_length: int = 1000
    num_eval_envs: int = 128
    min_replay_size: int = 8192
    max_replay_size: int = 1_048_576
    policy_hidden: tuple[int, ...] = (256, 256)  # Brax's default SAC networks
    source: str = NOTEBOOK


#: The notebook's SAC settings for the two tasks it trains with SAC (its seed 1 aside).
SAC_CONFIGS: dict[str, SACConfig] = {
    "hopper": SACConfig(6_553_600, 128, 512, 64, 0.997, 6e-4, 30.0),
    "walker2d": SACConfig(7_864_320, 128, 128, 32, 0.997, 6e-4, 5.0),
}

TINY = dict(num_timesteps=2_000, num_envs=4, batch_size=4, num_minibatches=2, num_updates_per_batch=1,
            unroll_length=5, num_evals=2, episode_length=50, num_eval_envs=4)
TINY_SAC = dict(num_timesteps=1_024, num_envs=4, batch_size=8, grad_updates_per_step=1, num_evals=2,
                episode_length=50, num_eval_envs=4, min_replay_size=64, max_replay_size=4096, policy_hidden=(8, 8))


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


def _resume_path(out: Path, task: str) -> Path:
    return out / f"{task}.resume.msgpack"


def _save_resume(path: Path, env_steps: int, params) -> None:
    """Everything Brax's PPO can restore (normaliser, policy, value) with the env steps done.

    Written to a temporary file and renamed, so a run killed mid-write keeps the previous one.
    """
    import flax.serialization

    atomic.write_bytes(path, flax.serialization.to_bytes({"env_steps": np.int64(env_steps), "params": tuple(params)}))


def flax_from_bytes(template, data: bytes):
    import flax.serialization

    return flax.serialization.from_bytes(template, data)


def _load_resume(path: Path, networks, observation_size: int):
    import flax.serialization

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
    if isinstance(cfg, SACConfig):
        return train_sac(task, out, cfg, seed=seed, log=log, resume=resume)
    install_jax_compat()
    from brax.training.agents.ppo import train as ppo

    env = commands.training_env(task, envs.make(task))
    networks = experts.make_networks(env.observation_size, env.action_size, cfg.policy_hidden)
    out.mkdir(parents=True, exist_ok=True)
    params_path, resume_path = out / f"{task}.msgpack", _resume_path(out, task)
    card, piece, done, previous = open_card(task, out, "ppo", cfg, seed, resume, env, log)
    if piece is None:
        return card
    restore, restore_value = None, True
    if previous is not None and resume_path.exists():
        done, restore = _load_resume(resume_path, networks, env.observation_size)
    elif previous is not None and params_path.exists() and done:
        # An expert saved before resume files existed: its normaliser and policy go on, the
        # value network starts afresh (Brax's restore_value_fn=False).
        normalizer, policy = flax_from_bytes(experts.params_template(networks, env.observation_size),
                                             params_path.read_bytes())
        restore, restore_value = (normalizer, policy, None), False
        log(f"[{task}] continuing {params_path.name} at {done} env steps with a new value network")
    elif resume and previous is None:
        log(f"[{task}] nothing to resume in {out}; starting from scratch")
    piece["env_steps_start"] = done
    writer = CardWriter(card, piece, out / f"{task}.json", done, task, log)

    def save_params(step, make_policy, params):
        if step == 0 and done > 0:
            return
        params_path.write_bytes(experts.to_bytes(params[0], params[1]))
        _save_resume(resume_path, done + int(step), params)
        writer.saved(step)

    ppo.train(
        environment=env,
        num_timesteps=cfg.num_timesteps - done,
        num_evals=_piece_evals(cfg, done),
        action_repeat=1,
        seed=piece["seed"],
        network_factory=lambda obs_size, act_size, preprocess_observations_fn: networks,
        progress_fn=writer.progress,
        policy_params_fn=save_params,
        restore_params=restore,
        restore_value_fn=restore_value,
        **_kwargs(cfg, ("num_envs", "batch_size", "num_minibatches", "num_updates_per_batch", "unroll_length",
                        "entropy_cost")),
    )
    return writer.finish()


def _piece_evals(cfg, done: int) -> int:
    """Evaluations keep their spacing across pieces: a piece of a third of the steps gets a third of
    the intervals between them (Brax's num_evals counts the one at step 0 too)."""
    return 1 + max(1, round((cfg.num_evals - 1) * (cfg.num_timesteps - done) / cfg.num_timesteps))


def _kwargs(cfg, own: tuple[str, ...]) -> dict:
    shared = ("discounting", "learning_rate", "reward_scaling", "normalize_observations", "episode_length",
              "num_eval_envs")
    return {k: getattr(cfg, k) for k in own + shared}


def train_sac(task: str, out: Path, cfg: SACConfig, seed: int = 0, log=print, resume: bool = False) -> dict:
    """Brax's SAC for ``task``, writing the same files and card as ``train``.

    Brax's SAC saves (normaliser, policy) with orbax at each evaluation (``checkpoint_logdir``)
    and restores only those two (``restore_checkpoint_path``): its Q networks, optimisers and
    replay buffer start afresh in a resumed piece, which then refills the buffer first. So a
    piece should run to its end where it can, and a resumed one is only a warm start.
    ``OUT/<task>.sac/`` keeps the latest orbax checkpoint for that.
    """
    import shutil

    install_jax_compat()
    from brax.training import checkpoint as brax_checkpoint
    from brax.training.agents.sac import train as sac

    env = commands.training_env(task, envs.make(task))
    out.mkdir(parents=True, exist_ok=True)
    params_path, ckpt_dir = out / f"{task}.msgpack", out / f"{task}.sac"
    card, piece, done, previous = open_card(task, out, "sac", cfg, seed, resume, env, log)
    if piece is None:
        return card
    latest = sorted(ckpt_dir.glob("[0-9]" * 12)) if previous is not None and ckpt_dir.exists() else []
    if previous is not None and not latest:
        log(f"[{task}] no checkpoint in {ckpt_dir}; starting from scratch")
        card, piece, done, previous = open_card(task, out, "sac", cfg, seed, False, env, log)
    piece["env_steps_start"] = done
    writer = CardWriter(card, piece, out / f"{task}.json", done, task, log)
    staging = out / f"{task}.sac.new"
    shutil.rmtree(staging, ignore_errors=True)

    def progress(step, metrics):
        if step > 0:  # Brax saved this evaluation's (normaliser, policy) just before calling here
            params = brax_checkpoint.load(staging / f"{int(step):012d}")
            params_path.write_bytes(experts.to_bytes(params[0], params[1]))
            shutil.rmtree(ckpt_dir, ignore_errors=True)
            shutil.copytree(staging / f"{int(step):012d}", ckpt_dir / f"{done + int(step):012d}")
            for old in sorted(staging.glob("[0-9]" * 12))[:-1]:
                shutil.rmtree(old)
            writer.saved(step)
        writer.progress(step, metrics)

    if latest:
        # Brax 0.14.2's SAC puts the restored arrays into its pmapped state without the device
        # axis, and its first evaluation then fails (numpy arrays have no addressable_shards): so
        # the loader it calls gives them replicated, as its own state is.
        from brax.training.agents.sac import checkpoint as sac_checkpoint

        devices = jax.local_devices()[:1]
        monkey = getattr(sac_checkpoint, "load")
        sac_checkpoint.load = lambda path: jax.device_put_replicated(brax_checkpoint.load(path), devices)
    sac.train(
        environment=env,
        num_timesteps=cfg.num_timesteps - done,
        num_evals=_piece_evals(cfg, done),
        action_repeat=1,
        seed=piece["seed"],
        network_factory=functools.partial(sac_networks_factory, hidden=cfg.policy_hidden),
        progress_fn=progress,
        checkpoint_logdir=str(staging.resolve()),
        restore_checkpoint_path=str(latest[-1].resolve()) if latest else None,
        max_devices_per_host=1,
        **_kwargs(cfg, ("num_envs", "batch_size", "grad_updates_per_step", "min_replay_size", "max_replay_size")),
    )
    if latest:
        sac_checkpoint.load = monkey
    shutil.rmtree(staging, ignore_errors=True)
    return writer.finish()


def sac_networks_factory(observation_size, action_size, preprocess_observations_fn, hidden=(256, 256)):
    return experts.make_sac_networks(observation_size, action_size, hidden)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", required=True, choices=sorted(CONFIGS))
    p.add_argument("--trainer", choices=("ppo", "sac"), default="ppo",
                   help=f"Brax's PPO, or its SAC with the notebook's settings ({', '.join(sorted(SAC_CONFIGS))})")
    p.add_argument("--out", default=str(REPO_ROOT / "data" / "experts"))
    p.add_argument("--timesteps", type=int, default=None, help="override the config's num_timesteps")
    p.add_argument("--num-evals", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tiny", action="store_true", help="a few thousand steps with 4 envs: a CPU smoke test")
    p.add_argument("--resume", action="store_true",
                   help="continue from OUT/<task>.resume.msgpack (the last evaluation of an earlier, cut run)")
    opts = p.parse_args(argv)
    if opts.trainer == "sac":
        if opts.task not in SAC_CONFIGS:
            p.error(f"--trainer sac has settings for {', '.join(sorted(SAC_CONFIGS))} only, not {opts.task}")
        cfg = SAC_CONFIGS[opts.task]
        cfg = dataclasses.replace(cfg, **TINY_SAC) if opts.tiny else cfg
    else:
        cfg = CONFIGS[opts.task]
        cfg = dataclasses.replace(cfg, **TINY) if opts.tiny else cfg
    if opts.timesteps is not None:
        if opts.timesteps < 1:
            p.error("--timesteps must be positive")
        cfg = dataclasses.replace(cfg, num_timesteps=opts.timesteps)
    if opts.num_evals is not None:
        if opts.num_evals < 2:
            p.error("--num-evals must be at least 2 (the one at step 0 and one after training)")
        cfg = dataclasses.replace(cfg, num_evals=opts.num_evals)
    card = train(opts.task, Path(opts.out), cfg, seed=opts.seed, resume=opts.resume)
    last = card["evals"][-1] if card["evals"] else {}
    print(json.dumps({"task": opts.task, "env_steps": card.get("env_steps"), "wall_s": round(card["wall_s"], 1),
                      "episode_reward": last.get("episode_reward"), "episode_task_reward": last.get("episode_task_reward")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
