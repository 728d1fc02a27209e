"""Non-Markov demonstrations and their Markov controls, from the saved and scripted experts.

    .venv/bin/python experiments/make_demos.py                          # every task with an expert
    .venv/bin/python experiments/make_demos.py --tasks biped hopper --num 25
    .venv/bin/python experiments/make_demos.py --tasks biped --num 4 --horizon 50 --out /tmp/d --bc-epochs 20
    .venv/bin/python experiments/make_demos.py --tasks patrol cue       # the staged memory tasks
    .venv/bin/python experiments/make_demos.py --cards-only             # only refresh the cards' checks

For each task writes, under OUT (default data/demos):
  <task>.npz          non-Markov demos: the hidden variable (envs.commands.describe, or the
                      staged task's MECHANISM) is saved as `mode` and omitted from `obs`
  <task>_markov.npz   the Markov control: the same expert with the hidden variable held fixed
                      (locomotion: the middle speed; pusher/humanoidstandup: always working) or,
                      for the biped, with its gait phase (sin, cos) appended to the observation,
                      for the staged tasks (patrol, cue) with the stage appended as a one-hot
  <task>.json         the card: mechanism, expert and random-policy returns (the task's own
                      reward; staged tasks also their success rates), generator version, seeds,
                      N, T, and two hidden-variable checks: held-out action log-likelihood per
                      step of a Markov BC on the demos and of the same BC given the mode as a
                      one-hot; and `mode_observability` (spffo_jax/evaluation/observability.py), how well
                      the mode is predicted from the current observation alone (also for the
                      Markov control, inside `markov_control`)
`--cards-only` regenerates no data: it adds the observability check to the cards from the
saved .npz files and rewrites results/demos.md.
Deterministic: the same seed gives the same files. obs/act are stored as float16 (compressed
.npz) where every value fits; rewards as float32.
"""

from __future__ import annotations

import argparse
import fractions
import functools
import importlib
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
from envs.registry import ALL_NAMES, FAR_SCALE, LONG_EPISODE, STAGED_MODULES, STAGED_NAMES, VARIANT_NAMES  # noqa: E402
from spffo_jax import data as D  # noqa: E402
from spffo_jax.evaluation.observability import mode_observability  # noqa: E402
from experiments import expert_bars  # noqa: E402
from experiments.demos_report import (  # noqa: E402,F401  (update_cards: tests call it here)
    _print_observability, _same_settings, bc_check, complete, kept_phases, record_checksum, update_cards,
    write_summary)

GENERATOR_VERSION = 1
BIPED_PHASE_BINS = 4  # mode = quarter of the gait cycle: early/late left swing, early/late right swing
#: The scripted point-mass tasks: the staged ones and their variants with an env of their own.
STAGED = STAGED_NAMES + VARIANT_NAMES
#: (N, T) of the staged tasks' datasets: patrol 500 steps (about 6 target visits), a cue trial
#: ends at its goal (30-60 steps clean, longer where the noise lengthens the creep; the horizon
#: is envs/cue.py's 150); N keeps each pair of files under about 1 MB.
DEFAULT_SIZE = {"patrol": (96, 500), "cue": (384, 150), "patrol_signal": (96, 500), "patrol_long": (96, LONG_EPISODE),
                "patrol_far": (96, 500 * FAR_SCALE)}


def _compact(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float32)
    return x.astype(np.float16) if np.all(np.abs(x) < 6e4) else x


def demo_meta(task: str, markov: bool, seed: int, traj: dict) -> dict:
    """The meta of a demos file (or its Markov control), as `make demos` writes it."""
    returns = (traj["reward"] * traj["mask"]).sum(1)
    return {"task": task, "markov_control": markov, "generator_version": GENERATOR_VERSION, "seed": seed,
            "mechanism": _mechanism(task), "expert_return_mean": float(returns.mean()),
            "expert_return_std": float(returns.std())}


def to_dataset(traj: dict, meta: dict) -> D.Demonstrations:
    """The stored form of a generator's trajectories."""
    return D.Demonstrations.create(_compact(traj["obs"]), _compact(traj["act"]), traj["mask"],
                                   traj["mode"].astype(np.int8), traj["reward"].astype(np.float32), meta)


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


@functools.lru_cache(maxsize=None)
def _staged_program(task: str, horizon: int):
    """(env, jitted episodes over a batch of keys): one compile per (task, horizon), shared by the
    demos, their Markov control and every noise level and forced stage (traced arguments)."""
    from envs import pointmass

    env = pointmass.StageObservation(_task_env(task))
    params, init_carry, policy_fn = env.expert
    n = env.hidden_size

    def episode(key, noise, forced):
        k_reset, k_run = jax.random.split(key)
        state = env.reset(k_reset)

        def body(c, k):
            state, carry, alive = c
            k_policy, k_noise = jax.random.split(k)
            seen = jnp.where(forced >= 0, jnp.concatenate([state.obs[:-n], jax.nn.one_hot(forced, n)]), state.obs)
            act, carry = policy_fn(params, carry, seen, k_policy)
            executed = jnp.clip(act + noise * jax.random.normal(k_noise, act.shape), -1.0, 1.0)
            nxt = env.step(state, executed)
            rec = {"obs": state.obs, "act": act, "reward": nxt.reward, "mask": alive, "mode": state.info["stage"],
                   "info": nxt.info}
            new_alive = alive & (nxt.done == 0)
            nxt = jax.tree.map(lambda n, o: jnp.where(new_alive, n, o), nxt, state)
            return (nxt, carry, new_alive), rec

        _, rec = jax.lax.scan(body, (state, init_carry(), jnp.array(True)), jax.random.split(k_run, horizon))
        return rec

    return env, jax.jit(jax.vmap(episode, in_axes=(0, None, None)))


def staged_trajectories(task: str, num: int, horizon: int, seed: int, markov: bool, noise: float = 0.0,
                        forced: int = -1) -> dict:
    """Scripted-expert episodes of a staged memory task (envs/patrol.py, envs/cue.py).

    The expert acts in ``StageObservation(env)`` (it reads the true stage from the appended
    one-hot); the demos drop that one-hot and keep the stage as ``mode``, the Markov control
    keeps it. ``noise`` > 0 executes the expert's action + N(0, noise^2) and records its own
    action (DART), so the demos show how the expert recovers from small errors. ``forced`` >= 0
    makes the expert read that stage instead of the true one: the flat chooser (always the
    same arm, as averaging the arms does), for tests. Also returns each episode's success
    (``info['success']`` at some recorded step) and the env's ``info`` after each step.
    """
    env, program = _staged_program(task, int(horizon))
    rec = program(jax.random.split(jax.random.PRNGKey(seed), num), jnp.float32(noise), jnp.int32(forced))
    rec = jax.tree.map(np.asarray, rec)
    obs = rec["obs"] if markov else rec["obs"][..., : -env.hidden_size]
    success = np.any(rec["info"]["success"] & rec["mask"], axis=1)
    return dict(obs=obs, act=rec["act"], mask=rec["mask"], mode=rec["mode"], reward=rec["reward"], success=success,
                info=rec["info"])


@functools.lru_cache(maxsize=None)
def _task_env(task: str):
    """One env object per task, so repeated calls reuse envs.rollout's compiled program."""
    return envs.make(task)


def _uniform_policy(params, carry, obs, key):
    """Uniform random actions in [-1, 1]; ``params`` is a zero action (it gives the shape)."""
    return jax.random.uniform(key, params.shape, minval=-1.0, maxval=1.0), carry


def random_return(task: str, episodes: int, horizon: int, seed: int) -> tuple[float, float, float | None]:
    """Mean and std of a uniform-random policy's return; for a staged task also its success rate."""
    from envs import pointmass

    env = _task_env(task)
    staged = task in STAGED
    out = envs.rollout(env, _uniform_policy, jnp.zeros(env.action_size), jax.random.PRNGKey(seed), episodes, horizon,
                       return_trajectory=staged)
    r = np.asarray(out.returns)
    success = float(pointmass.episode_success(out.info, out.mask).mean()) if staged else None
    return float(r.mean()), float(r.std()), success


def _mechanism(task: str) -> str:
    if task in STAGED:
        return importlib.import_module(f"envs.{STAGED_MODULES[task]}").MECHANISM
    return commands.describe(task)


#: Table 2 tasks whose datasets the repository ships; the others' cards are committed and their
#: .npz files regenerated on the machine that needs them (`make demos TASKS=...`): nine tasks'
#: demos, Markov controls and supplementary sets do not fit the repository's 20 MB.
SHIPPED = ("biped",) + STAGED_NAMES
#: Tasks whose ISW-BC and DVL baselines read a supplementary set (experiments/make_supplementary.py).
SUPPLEMENTARY = tuple(envs.NAMES)


def make_task(task: str, opts) -> dict:
    from tqdm import tqdm

    start = time.perf_counter()
    default_num = DEFAULT_SIZE.get(task, (25, 0))[0]
    num = opts.num or int(default_num * getattr(opts, "num_fraction", 1))  # a Fraction: exact
    horizon = opts.horizon or DEFAULT_SIZE.get(task, (0, 1000))[1]
    card_path = Path(opts.out) / f"{task}.json"
    card = {"task": task, "mechanism": _mechanism(task), "generator": "experiments/make_demos.py",
            "generator_version": GENERATOR_VERSION, "seed": opts.seed, "N": num, "T": horizon,
            "shipped": task in SHIPPED}
    if task == "biped":
        card["dart_noise"] = opts.biped_noise
    elif task in STAGED:
        card["dart_noise"] = opts.staged_noise
    previous = _same_settings(json.loads(card_path.read_text()) if card_path.exists() else None, card)
    supp = task in SUPPLEMENTARY and not opts.no_supplementary
    phases = ["demos", "markov_control"] + (["supplementary"] if supp else []) + ["random"]
    kept = kept_phases(previous, Path(opts.out), phases) if getattr(opts, "missing", False) else []
    if kept:  # the card's entries for the files that are here (and the checks made on them) stand
        card.update({k: v for k, v in previous.items() if k not in card and k != "incomplete"})
        print(f"  {task}: keeping {', '.join(kept)} (files here match the card's checksums)", flush=True)
        phases = [phase for phase in phases if phase not in kept]
    bar = tqdm(phases, desc=task, unit="phase", disable=not opts.progress)
    for i, phase in enumerate(bar):
        if i:  # the card of what is made so far: a call cut by its time limit keeps it, --missing goes on
            card_path.write_text(json.dumps({**card, "incomplete": phases[i:]}, indent=2) + "\n")
        bar.set_postfix_str(phase)
        if phase == "supplementary":
            from experiments import make_supplementary  # imports this module's helpers: imported here, not at the top

            sopts = argparse.Namespace(num=num, horizon=horizon, noise_std=0.3, noisy_fraction=0.5, seed=2000,
                                       out=opts.out, experts=opts.experts)
            sds = make_supplementary.make_task(task, sopts)
            card["supplementary"] = {"file": f"{task}_supp.npz", "generator": "experiments/make_supplementary.py",
                                     "seed": sopts.seed, "noise_std": sopts.noise_std,
                                     "noisy_fraction": sopts.noisy_fraction, "kinds": sds.meta["kinds"]}
            record_checksum(card["supplementary"], Path(opts.out) / f"{task}_supp.npz", (previous or {}).get("supplementary"))
            continue
        if phase == "random":
            mean, std, success = random_return(task, 16, horizon, opts.seed)
            card["random_return_mean"], card["random_return_std"] = mean, std
            if success is not None:
                card["random_success"] = success
            continue
        markov = phase == "markov_control"
        seed = opts.seed + (1000 if markov else 0)
        if task == "biped":
            traj = biped_trajectories(num, horizon, seed, markov, opts.biped_noise)
            card["expert"] = "envs/biped_expert.py (model-based gait-clock controller, default ExpertParams)"
        elif task in STAGED:
            traj = staged_trajectories(task, num, horizon, seed, markov, opts.staged_noise)
            card["expert"] = (f"envs/{STAGED_MODULES[task]}.py (scripted, reads the true stage; executed with DART "
                              f"noise){'' if task in STAGED_NAMES else f'; the env of envs/registry.py {task!r}'}")
        else:
            traj = ppo_trajectories(task, num, horizon, seed, markov, opts.experts)
            expert_card = json.loads((Path(opts.experts) / f"{task}.json").read_text())
            trainer = expert_card.get("trainer", "ppo").upper()
            card["expert"] = (f"data/experts/{task}.msgpack (Brax {trainer}, {expert_card.get('env_steps')} env steps; "
                              f"card data/experts/{task}.json), deterministic")
            card["expert_bars"] = expert_bars.verdict(expert_bars.current(expert_card))
        name = f"{task}_markov" if markov else task
        meta = demo_meta(task, markov, seed, traj)
        ds = to_dataset(traj, meta)
        path = Path(opts.out) / f"{name}.npz"
        ds.save(path, compress=True)
        card[phase] = {"file": path.name, "expert_return_mean": meta["expert_return_mean"],
                       "expert_return_std": meta["expert_return_std"], "obs_dim": ds.obs_dim, "act_dim": ds.act_dim,
                       "mean_length": float(ds.lengths.mean()), "bytes": path.stat().st_size,
                       "mode_values": sorted(int(v) for v in np.unique(ds.mode[ds.mask]))}
        record_checksum(card[phase], path, (previous or {}).get(phase))
        if "success" in traj:
            card[phase]["expert_success"] = float(traj["success"].mean())
        card[phase]["mode_observability"] = mode_observability(ds, seed=opts.seed)
        if not markov:
            card["mode_observability"] = card[phase].pop("mode_observability")
        if not markov and opts.bc_epochs > 0:
            check = (previous or {}).get("hidden_variable_check")
            if check and check.get("epochs") == opts.bc_epochs and (previous or {}).get(phase, {}).get("checksum") \
                    == card[phase]["checksum"]:
                # the card's check was made on these very bytes: on patrol_long it took most of an hour
                card["hidden_variable_check"] = check
                bar.write(f"  {task}: the same bytes as the card's demos, so its hidden-variable check stands")
            else:
                card["hidden_variable_check"] = bc_check(ds.subset(np.arange(ds.num_trajectories)), opts.bc_epochs,
                                                         opts.seed)
        bar.write(f"[{time.perf_counter() - start:6.0f}s] {name}: return {meta['expert_return_mean']:.1f} "
                  f"± {meta['expert_return_std']:.1f}, {path.stat().st_size / 1e6:.2f} MB")
    if "demos" in kept and opts.bc_epochs > 0 and "hidden_variable_check" not in card:
        # a card made with --bc-epochs 0 is finished on the files it names (on a GPU: minutes, not an hour)
        ds = D.Demonstrations.load(Path(opts.out) / card["demos"]["file"])
        card["hidden_variable_check"] = bc_check(ds, opts.bc_epochs, opts.seed)
    # wall_s stays the time of the files made first; what --missing added is timed apart
    card["missing_wall_s" if kept else "wall_s"] = time.perf_counter() - start
    card_path.write_text(json.dumps(card, indent=2) + "\n")
    _print_observability(task, card["mode_observability"])
    if "hidden_variable_check" in card:
        print(f"  {task}: held-out log-lik/step, Markov BC {card['hidden_variable_check']['markov_bc_heldout_loglik']:.3f}"
              f" vs BC given the mode {card['hidden_variable_check']['bc_with_mode_heldout_loglik']:.3f}", flush=True)
    return card


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", choices=ALL_NAMES, default=None,
                   help="default: the biped, every task with a saved expert, and the staged tasks")
    p.add_argument("--num", type=int, default=None,
                   help="trajectories per dataset (default 25: 20 train, 5 held out; staged tasks: DEFAULT_SIZE)")
    p.add_argument("--num-fraction", type=fractions.Fraction, default=fractions.Fraction(1), metavar="A/B",
                   help="without --num: this fraction of each task's default number of trajectories (make draws)")
    p.add_argument("--horizon", type=int, default=None, help="default 1000; staged tasks: DEFAULT_SIZE")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--biped-noise", type=float, default=0.05,
                   help="DART noise on the biped's executed actions (labels stay the expert's); 0: clean demos")
    p.add_argument("--staged-noise", type=float, default=0.2,
                   help="DART noise on the staged tasks' executed actions (labels stay the expert's)")
    p.add_argument("--out", default=str(REPO_ROOT / "data" / "demos"))
    p.add_argument("--experts", default=str(REPO_ROOT / "data" / "experts"))
    p.add_argument("--bc-epochs", type=int, default=1500, help="epochs of the hidden-variable BC check (0: skip)")
    p.add_argument("--missing", action="store_true",
                   help="only the tasks (of --tasks, default all) whose datasets are not in --out: the datasets the "
                        "repository does not ship, made on the machine that needs them")
    p.add_argument("--no-supplementary", action="store_true",
                   help="skip the supplementary sets of the Table 2 tasks (ISW-BC and DVL read them)")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    p.add_argument("--cards-only", action="store_true",
                   help="regenerate nothing: add the mode-observability check to the existing cards in --out "
                        "(of --tasks, default all) from their .npz, then rewrite the summary")
    opts = p.parse_args(argv)
    if (opts.num is not None and opts.num < 2) or (opts.horizon is not None and opts.horizon < 2):
        p.error("--num and --horizon must be at least 2")
    if not 0 < opts.num_fraction <= 1:
        p.error(f"--num-fraction {opts.num_fraction}: a fraction in (0, 1]")
    for flag, noise in (("--biped-noise", opts.biped_noise), ("--staged-noise", opts.staged_noise)):
        if not 0.0 <= noise < 1.0:
            p.error(f"{flag} {noise}: a std in [0, 1) of the normalised action")
    if opts.cards_only:
        if not update_cards(Path(opts.out), opts.tasks, opts.seed):
            p.error(f"no cards in {opts.out} for {opts.tasks or 'any task'}")
        _summary(opts)
        return 0
    tasks = opts.tasks or (["biped"] + [t for t in envs.NAMES if (Path(opts.experts) / f"{t}.msgpack").exists()]
                           + list(STAGED_NAMES))
    scripted = ("biped",) + STAGED
    missing = [t for t in tasks if t not in scripted and not (Path(opts.experts) / f"{t}.msgpack").exists()]
    if missing:
        p.error(f"no expert in {opts.experts} for {', '.join(missing)}: train with experiments/train_experts.py")
    if opts.missing:
        tasks = [t for t in tasks if not (complete(Path(opts.out), t, dataset_files(t)) and _checked(opts, t))]
    for task in tasks:
        make_task(task, opts)
    _summary(opts)
    return 0


def _checked(opts, task: str) -> bool:
    """Whether the task's card has the hidden-variable check this run would make (none with --bc-epochs 0)."""
    card = Path(opts.out) / f"{task}.json"
    return opts.bc_epochs == 0 or "hidden_variable_check" in json.loads(card.read_text())


def dataset_files(task: str) -> list[str]:
    """The .npz files `make demos` writes for a task."""
    files = [f"{task}.npz", f"{task}_markov.npz"]
    return files + ([f"{task}_supp.npz"] if task in SUPPLEMENTARY else [])


def _summary(opts) -> None:
    if Path(opts.out).resolve() == (REPO_ROOT / "data" / "demos").resolve():
        write_summary(Path(opts.out), REPO_ROOT / "results" / "demos.md")


if __name__ == "__main__":
    sys.exit(main())
