"""Non-Markov demonstrations and their Markov controls, from the saved experts.

    .venv/bin/python experiments/make_demos.py                          # every task with an expert
    .venv/bin/python experiments/make_demos.py --tasks biped hopper --num 25
    .venv/bin/python experiments/make_demos.py --tasks biped --num 4 --horizon 50 --out /tmp/d --bc-epochs 20

For each task writes, under OUT (default data/demos):
  <task>.npz          non-Markov demos: the hidden variable (envs.commands.describe) is saved
                      as `mode` and omitted from `obs`
  <task>_markov.npz   the Markov control: the same expert with the hidden variable held fixed
                      (locomotion: the middle speed; pusher/humanoidstandup: always working) or,
                      for the biped, with its gait phase (sin, cos) appended to the observation
  <task>.json         the card: mechanism, expert and random-policy returns (the task's own
                      reward), generator version, seeds, N, T, and the hidden-variable check:
                      held-out action log-likelihood per step of a Markov BC on the demos, and of
                      the same BC given the mode as a one-hot
Deterministic: the same seed gives the same files. obs/act are stored as float16 (compressed
.npz) where every value fits; rewards as float32.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

import jax
import jax.numpy as jnp

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

import envs  # noqa: E402
from envs import commands  # noqa: E402
from spffo_jax import data as D  # noqa: E402

GENERATOR_VERSION = 1
BIPED_PHASE_BINS = 4  # mode = quarter of the gait cycle: early/late left swing, early/late right swing


def _compact(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float32)
    return x.astype(np.float16) if np.all(np.abs(x) < 6e4) else x


def ppo_trajectories(task: str, num: int, horizon: int, seed: int, markov: bool, experts_dir) -> dict:
    from envs import experts

    expert = experts.load(task, experts_dir)
    env = commands.demo_env(task, envs.make(task), markov=markov)
    out = envs.rollout(env, expert.policy_fn, expert.params, jax.random.PRNGKey(seed), num, horizon,
                       return_trajectory=True)
    obs = np.asarray(out.obs)
    hidden = env.hidden_size if hasattr(env, "hidden_size") else 0
    if hidden:
        mode = obs[..., -hidden:].argmax(-1)
        obs = obs[..., :-hidden]
    elif "step_mode" in out.info:
        mode = np.asarray(out.info["step_mode"])
    else:  # the plain task: the expert always works
        mode = np.ones(obs.shape[:2], np.int64)
    reward = np.asarray(out.info.get("task_reward", out.reward))
    return dict(obs=obs, act=np.asarray(out.act), mask=np.asarray(out.mask), mode=mode, reward=reward)


def biped_trajectories(num: int, horizon: int, seed: int, markov: bool, noise: float = 0.0) -> dict:
    """Biped expert episodes; `noise` > 0 executes expert action + N(0, noise^2) (clipped) but
    records the expert's own action (DART, Laskey et al. 2017): the demos then show how the
    expert corrects small errors, and the observed previous action differs from the label."""
    from envs import biped, biped_expert as E

    env = biped.Biped(episode_length=horizon + 1)
    # float32 arrays passed as an argument, as experiments/biped_walk.py measures the expert:
    # baked-in Python floats trace a few expressions (x ** 1.0) differently and it falls.
    params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), E.ExpertParams())

    def episode(params, key):
        state = env.reset(key)

        def body(c, k):
            state, carry, alive = c
            act, carry = E.policy_fn(params, carry, state.obs, None)
            executed = jnp.clip(act + noise * jax.random.normal(k, act.shape), -1.0, 1.0)
            nxt = env.step(state, executed)
            rec = (state.obs, act, nxt.reward, alive, carry.phase)
            new_alive = alive & (nxt.done == 0)
            nxt = jax.tree.map(lambda n, o: jnp.where(new_alive, n, o), nxt, state)
            return (nxt, carry, new_alive), rec

        noise_keys = jax.random.split(jax.random.fold_in(key, 1), horizon)
        _, rec = jax.lax.scan(body, (state, E.init_carry(), jnp.array(True)), noise_keys)
        return rec

    keys = jax.random.split(jax.random.PRNGKey(seed), num)
    recs = jax.jit(jax.vmap(episode, in_axes=(None, 0)))(params, keys)
    obs, act, reward, mask, phase = (np.asarray(x) for x in recs)
    mode = np.minimum((phase * BIPED_PHASE_BINS).astype(np.int64), BIPED_PHASE_BINS - 1)
    if markov:
        angle = 2 * np.pi * phase[..., None]
        obs = np.concatenate([obs, np.sin(angle), np.cos(angle)], axis=-1)
    return dict(obs=obs, act=act, mask=mask, mode=mode, reward=reward)


def random_return(task: str, episodes: int, horizon: int, seed: int) -> tuple[float, float]:
    env = envs.make(task)

    def policy(params, carry, obs, key):
        return jax.random.uniform(key, (env.action_size,), minval=-1.0, maxval=1.0), carry

    out = envs.rollout(env, policy, (), jax.random.PRNGKey(seed), episodes, horizon)
    r = np.asarray(out.returns)
    return float(r.mean()), float(r.std())


def bc_check(ds: D.Demonstrations, epochs: int, seed: int) -> dict:
    """Held-out action log-likelihood per step: Markov BC vs the same BC given the mode."""
    from spffo_jax import spffo

    cfg = spffo.Config(num_options=1, max_epochs=epochs, patience=max(epochs // 5, 10), min_usage=None,
                       seed=seed, eval_every=10)
    markov = spffo.fit(ds, cfg, progress=False)
    onehot = np.eye(int(ds.mode.max()) + 1, dtype=np.float32)[ds.mode]
    with_mode = D.Demonstrations.create(np.concatenate([ds.obs.astype(np.float32), onehot], -1), ds.act,
                                        ds.mask, ds.mode, ds.reward, ds.meta)
    given = spffo.fit(with_mode, cfg, progress=False)
    return {"markov_bc_heldout_loglik": float(markov.best_heldout[0]),
            "bc_with_mode_heldout_loglik": float(given.best_heldout[0]),
            "gap_per_step": float(given.best_heldout[0] - markov.best_heldout[0]),
            "epochs": epochs, "held_out_trajectories": int(len(markov.test_indices))}


def make_task(task: str, opts) -> dict:
    start = time.perf_counter()
    card = {"task": task, "mechanism": commands.describe(task), "generator": "experiments/make_demos.py",
            "generator_version": GENERATOR_VERSION, "seed": opts.seed, "N": opts.num, "T": opts.horizon}
    for markov in (False, True):
        seed = opts.seed + (1000 if markov else 0)
        if task == "biped":
            traj = biped_trajectories(opts.num, opts.horizon, seed, markov, opts.biped_noise)
            card["expert"] = "envs/biped_expert.py (model-based gait-clock controller, default ExpertParams)"
            card["dart_noise"] = opts.biped_noise
        else:
            traj = ppo_trajectories(task, opts.num, opts.horizon, seed, markov, opts.experts)
            card["expert"] = f"data/experts/{task}.msgpack (Brax PPO; card data/experts/{task}.json), deterministic"
        returns = (traj["reward"] * traj["mask"]).sum(1)
        name = f"{task}_markov" if markov else task
        meta = {"task": task, "markov_control": markov, "generator_version": GENERATOR_VERSION, "seed": seed,
                "mechanism": card["mechanism"], "expert_return_mean": float(returns.mean()),
                "expert_return_std": float(returns.std())}
        ds = D.Demonstrations.create(_compact(traj["obs"]), _compact(traj["act"]), traj["mask"],
                                     traj["mode"].astype(np.int8), traj["reward"].astype(np.float32), meta)
        path = Path(opts.out) / f"{name}.npz"
        ds.save(path, compress=True)
        key = "markov_control" if markov else "demos"
        card[key] = {"file": path.name, "expert_return_mean": meta["expert_return_mean"],
                     "expert_return_std": meta["expert_return_std"], "obs_dim": ds.obs_dim, "act_dim": ds.act_dim,
                     "mean_length": float(ds.lengths.mean()), "bytes": path.stat().st_size,
                     "mode_values": sorted(int(v) for v in np.unique(ds.mode[ds.mask]))}
        if not markov and opts.bc_epochs > 0:
            card["hidden_variable_check"] = bc_check(ds.subset(np.arange(ds.num_trajectories)), opts.bc_epochs, opts.seed)
        print(f"[{time.perf_counter() - start:6.0f}s] {name}: return {meta['expert_return_mean']:.1f} "
              f"± {meta['expert_return_std']:.1f}, {path.stat().st_size / 1e6:.2f} MB", flush=True)
    card["random_return_mean"], card["random_return_std"] = random_return(task, 16, opts.horizon, opts.seed)
    card["wall_s"] = time.perf_counter() - start
    (Path(opts.out) / f"{task}.json").write_text(json.dumps(card, indent=2) + "\n")
    if "hidden_variable_check" in card:
        print(f"  {task}: held-out log-lik/step, Markov BC {card['hidden_variable_check']['markov_bc_heldout_loglik']:.3f}"
              f" vs BC given the mode {card['hidden_variable_check']['bc_with_mode_heldout_loglik']:.3f}", flush=True)
    return card


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", choices=envs.NAMES, default=None,
                   help="default: the biped and every task with a saved expert")
    p.add_argument("--num", type=int, default=25, help="trajectories per dataset (default 25: 20 train, 5 held out)")
    p.add_argument("--horizon", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--biped-noise", type=float, default=0.05,
                   help="DART noise on the biped's executed actions (labels stay the expert's); 0: clean demos")
    p.add_argument("--out", default=str(REPO_ROOT / "data" / "demos"))
    p.add_argument("--experts", default=str(REPO_ROOT / "data" / "experts"))
    p.add_argument("--bc-epochs", type=int, default=1500, help="epochs of the hidden-variable BC check (0: skip)")
    opts = p.parse_args(argv)
    if opts.num < 2 or opts.horizon < 2:
        p.error("--num and --horizon must be at least 2")
    if not 0.0 <= opts.biped_noise < 1.0:
        p.error(f"--biped-noise {opts.biped_noise}: a std in [0, 1) of the normalised action")
    tasks = opts.tasks or ["biped"] + [t for t in envs.NAMES if (Path(opts.experts) / f"{t}.msgpack").exists()]
    missing = [t for t in tasks if t != "biped" and not (Path(opts.experts) / f"{t}.msgpack").exists()]
    if missing:
        p.error(f"no expert in {opts.experts} for {', '.join(missing)}: train with experiments/train_experts.py")
    for task in tasks:
        make_task(task, opts)
    if Path(opts.out).resolve() == (REPO_ROOT / "data" / "demos").resolve():
        write_summary(Path(opts.out), REPO_ROOT / "results" / "demos.md")
    return 0


def write_summary(demos_dir: Path, path: Path) -> None:
    """results/demos.md: one row per dataset card in demos_dir."""
    lines = ["# Demonstration datasets (data/demos)", "",
             "Written by `experiments/make_demos.py` from the cards `data/demos/<task>.json`. Returns use the "
             "task's own reward over the recorded steps (1000 unless the demonstrator fell). Hidden-variable "
             "check: held-out action log-likelihood per step of a Markov BC (SPFFO with K=1) on the non-Markov "
             "demos, against the same BC given the hidden mode as a one-hot; a positive gap means the hidden "
             "variable carries information about the action that the state does not.", "",
             "| task | mechanism | N x T | expert return (demos) | expert return (Markov control) | random return "
             "| Markov BC | BC + mode | gap | MB |", "|---|---|---|---|---|---|---|---|---|---|"]
    for card_path in sorted(demos_dir.glob("*.json")):
        c = json.loads(card_path.read_text())
        d, m, h = c["demos"], c["markov_control"], c.get("hidden_variable_check", {})
        fmt = lambda k: f"{h[k]:.2f}" if k in h else ""  # noqa: E731
        lines.append(
            f"| {c['task']} | {c['mechanism'].split(':')[0]} | {c['N']} x {c['T']} | "
            f"{d['expert_return_mean']:.1f} ± {d['expert_return_std']:.1f} | "
            f"{m['expert_return_mean']:.1f} ± {m['expert_return_std']:.1f} | "
            f"{c['random_return_mean']:.1f} ± {c['random_return_std']:.1f} | {fmt('markov_bc_heldout_loglik')} | "
            f"{fmt('bc_with_mode_heldout_loglik')} | {fmt('gap_per_step')} | {(d['bytes'] + m['bytes']) / 1e6:.1f} |")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    sys.exit(main())
