"""Supplementary (imperfect) data for the ISW-BC and ReCOIL baselines, rolled out in the envs.

    .venv/bin/python experiments/make_supplementary.py --tasks biped ant
    .venv/bin/python experiments/make_supplementary.py --tasks biped --num 4 --horizon 50 --out /tmp/s

For each task writes OUT/<task>_supp.npz (default OUT: data/demos), a mixture of
  * noisy-expert trajectories (the first ceil(num * noisy_fraction)): the task's expert
    (data/experts/<task>.msgpack, deterministic; for the biped the model-based
    envs/biped_expert.py) with a_t = clip(expert(s_t) + N(0, noise_std^2 I), -1, 1), the
    noise in the executed action, so states and actions stay consistent transitions;
  * uniform-random trajectories (the rest): a_t ~ U[-1, 1]^da, the random policy of
    experiments/make_demos.py `random_return`.
The demonstrator runs in the same env as the demos (envs.commands.demo_env: the hidden speed
command for locomotion, the hidden stage for staged tasks; biped.Biped(episode_length=T+1)),
and the hidden variable is omitted from `obs` exactly as experiments/make_demos.py does
(the command one-hot dropped). `mode` records it as the demos do: the env's command or
stage at each step (which the random policy ignores), and for the biped the expert's gait
clock binned in quarters (the clock advances DT / (2 step_time) per step whatever the state,
so it is the same function of t for every trajectory; the random policy has no gait, and
its `mode` is only that clock). Episodes end at the first done (a fall), recorded up to
and including it, as in the demos. Same Demonstrations format: obs/act float16 where they
fit (make_demos `_compact`), reward float32 (the task's own reward), mode int8, compressed
.npz; meta says what each trajectory is (`trajectory_kind`), the noise, seed and the
returns of each kind; `markov_control` is False (the hidden variable is dropped, as in the
demos). No card is written next to the demos' cards: make_demos' summary reads every *.json
there. Deterministic given --seed.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
for path in (REPO_ROOT, REPO_ROOT / "experiments"):
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

from make_demos import BIPED_PHASE_BINS, to_dataset

import envs
from envs import commands
from spffo_jax import data as D

GENERATOR_VERSION = 1


def noisy(policy_fn, noise_std: float):
    """The expert's action plus Gaussian noise, clipped to the action box [-1, 1]."""

    def fn(params, carry, obs, key):
        k_expert, k_noise = jax.random.split(key)
        action, carry = policy_fn(params, carry, obs, k_expert)
        return jnp.clip(action + noise_std * jax.random.normal(k_noise, action.shape), -1.0, 1.0), carry

    return fn


def uniform_random(action_size: int):
    """a ~ U[-1, 1]^da, whatever the observation."""

    def fn(params, carry, obs, key):
        return jax.random.uniform(key, (action_size,), minval=-1.0, maxval=1.0), carry

    return fn


def demonstrator(task: str, horizon: int, experts_dir):
    """(env, expert policy_fn, expert params, init_carry or None, hidden trailing obs entries)."""
    if task == "biped":
        from envs import biped
        from envs import biped_expert as E

        env = biped.Biped(episode_length=horizon + 1)  # as make_demos: the rollout, not the env, ends it
        # float32 params passed as an argument, as make_demos.biped_trajectories does
        params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), E.ExpertParams())
        return env, E.policy_fn, params, E.init_carry, 0
    from envs import experts

    expert = experts.load(task, experts_dir)
    env = commands.demo_env(task, envs.make(task), markov=False)
    return env, expert.policy_fn, expert.params, None, getattr(env, "hidden_size", 0)


def biped_clock_mode(horizon: int) -> np.ndarray:
    """int [horizon]: make_demos' biped mode, the quarter of the expert's gait cycle after
    each step, replaying envs/biped_expert.policy_fn's clock in float32 as it runs."""
    from envs import biped_expert as E

    # float32 operands as in the jitted policy (its params are float32 arrays): the float64
    # quotient rounds differently and the clock drifts off by a bin within a few hundred steps
    step = np.float32(E.DT) / (np.float32(2.0) * np.float32(E.ExpertParams().step_time))
    phase, out = np.float32(E.init_carry().phase), np.empty(horizon, np.int64)
    for t in range(horizon):
        phase = np.float32(phase + step)
        if phase >= 1.0:
            phase = np.float32(phase - 1.0)
        out[t] = min(int(phase * BIPED_PHASE_BINS), BIPED_PHASE_BINS - 1)
    return out


def roll(env, policy_fn, params, init_carry, num: int, horizon: int, seed: int, hidden: int) -> dict:
    out = envs.rollout(env, policy_fn, params, jax.random.PRNGKey(seed), num, horizon, init_carry=init_carry,
                       return_trajectory=True)
    obs = np.asarray(out.obs)
    if hidden:  # as make_demos.ppo_trajectories
        mode = obs[..., -hidden:].argmax(-1)
        obs = obs[..., :-hidden]
    elif "step_mode" in out.info:
        mode = np.asarray(out.info["step_mode"])
    else:  # the biped (the plain task's "always working" is not used here)
        mode = np.broadcast_to(biped_clock_mode(horizon), obs.shape[:2])
    reward = np.asarray(out.info.get("task_reward", out.reward))
    return {"obs": obs, "act": np.asarray(out.act), "mask": np.asarray(out.mask), "mode": mode, "reward": reward}


def make_task(task: str, opts) -> D.Demonstrations:
    start = time.perf_counter()
    env, expert_fn, params, init_carry, hidden = demonstrator(task, opts.horizon, opts.experts)
    n_noisy = math.ceil(opts.num * opts.noisy_fraction)
    n_random = opts.num - n_noisy
    parts, kinds, stats = [], [], {}
    if n_noisy:
        parts.append(roll(env, noisy(expert_fn, opts.noise_std), params, init_carry, n_noisy, opts.horizon,
                          opts.seed, hidden))
        kinds += ["noisy_expert"] * n_noisy
    if n_random:
        parts.append(roll(env, uniform_random(int(env.action_size)), (), None, n_random, opts.horizon,
                          opts.seed + 1, hidden))
        kinds += ["random"] * n_random
    traj = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    returns = (traj["reward"] * traj["mask"]).sum(1)
    lengths = traj["mask"].sum(1)
    kinds_arr = np.array(kinds)
    for kind in ("noisy_expert", "random"):
        sel = kinds_arr == kind
        if sel.any():
            stats[kind] = {"num": int(sel.sum()), "return_mean": float(returns[sel].mean()),
                           "return_std": float(returns[sel].std()), "mean_length": float(lengths[sel].mean())}
    meta = {"task": task, "supplementary": True, "markov_control": False,
            "generator": "experiments/make_supplementary.py",
            "generator_version": GENERATOR_VERSION, "seed": opts.seed, "horizon": opts.horizon,
            "description": (f"imperfect data: {n_noisy} noisy-expert trajectories (expert action + N(0, "
                            f"{opts.noise_std}^2), clipped to [-1, 1]) then {n_random} uniform-random ones "
                            "(U[-1, 1]); hidden variable omitted from obs and kept as mode, as in the demos"),
            "expert": ("envs/biped_expert.py (default ExpertParams)" if task == "biped"
                       else f"data/experts/{task}.msgpack (Brax PPO), deterministic"),
            "mechanism": commands.describe(task), "noise_std": opts.noise_std,
            "trajectory_kind": kinds, "kinds": stats}
    ds = to_dataset(traj, meta)
    path = Path(opts.out) / f"{task}_supp.npz"
    ds.save(path, compress=True)
    summary = ", ".join(f"{k} {v['num']}: return {v['return_mean']:.1f} ± {v['return_std']:.1f}, "
                        f"length {v['mean_length']:.0f}" for k, v in stats.items())
    print(f"[{time.perf_counter() - start:6.0f}s] {path}: {summary}; {path.stat().st_size / 1e6:.2f} MB", flush=True)
    return ds


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", choices=envs.NAMES, default=["biped", "ant"])
    p.add_argument("--num", type=int, default=25, help="trajectories per file (default 25, as the demos)")
    p.add_argument("--horizon", type=int, default=1000)
    p.add_argument("--noise-std", type=float, default=0.3, help="std of the noisy expert's action noise")
    p.add_argument("--noisy-fraction", type=float, default=0.5, help="share of noisy-expert trajectories")
    p.add_argument("--seed", type=int, default=2000, help="default 2000: apart from the demos' seeds 0 and 1000")
    p.add_argument("--out", default=str(REPO_ROOT / "data" / "demos"))
    p.add_argument("--experts", default=str(REPO_ROOT / "data" / "experts"))
    opts = p.parse_args(argv)
    if opts.num < 1 or opts.horizon < 1:
        p.error("--num and --horizon must be at least 1")
    if not 0.0 <= opts.noisy_fraction <= 1.0 or opts.noise_std < 0:
        p.error("need 0 <= --noisy-fraction <= 1 and --noise-std >= 0")
    missing = [t for t in opts.tasks if t != "biped" and not (Path(opts.experts) / f"{t}.msgpack").exists()]
    if missing:
        p.error(f"no expert in {opts.experts} for {', '.join(missing)}: train with experiments/train_experts.py")
    for task in opts.tasks:
        make_task(task, opts)
    return 0


if __name__ == "__main__":
    sys.exit(main())
