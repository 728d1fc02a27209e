"""Fit SPFFO on a task's demonstrations and evaluate the learned policy in the MJX env.

    python -m spffo_jax.experiment --task biped                      # data/demos/biped.npz
    python -m spffo_jax.experiment --task ant --seeds 0 1 2 --max-epochs 1000 --eval-episodes 256

Writes OUT (default runs/<task>/<method>/<timestamp>/, <method>-k<K> for K other than 4): everything `spffo_jax.train` writes
(config.json, metrics.jsonl, checkpoints/, model.msgpack, curves.png, options.png) plus
eval.jsonl (the learned policy's return in the env every --eval-every-epochs, all seeds
and episodes in one jitted rollout between compiled training chunks), summary.json (return
mean±std over seeds, normalised score, option recovery, held-out log-likelihood, wall time,
device) and eval.png (evaluation return over training against the expert and random
policies). The progress bar shows the live loss, held-out likelihood and last return.

Evaluation: the policy samples o_t ~ pi_H(. | s_t, o_{t-1}) ("stochastic") or takes the most
likely option ("deterministic") and acts with the mean of pi_L(. | s_t, o_t); SPFFO also
reports "marginal", the mean action averaged over the option belief. Actions are clipped to
the range of the demonstrated actions (the PPO experts act in [-1, 1]). Normalised score =
(R - R_random) / (R_expert - R_random) with both references from the dataset card.
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

import jax
import jax.numpy as jnp

from spffo_jax import spffo
from spffo_jax import train as train_cli
from spffo_jax.data import DataError, Demonstrations
from spffo_jax.models import Normalizer

REPO_ROOT = Path(__file__).resolve().parents[1]
# --method -> the name Table 2 uses. spffo_plain is the ablation without Lagrangian constraints
# (plain EM: no option-usage and no physics constraints); other K than 4 are named "SPFFO K=2".
METHODS = {"spffo": "SPFFO", "spffo_plain": "SPFFO (plain EM)", "bc": "BC", "pffo": "PFFO", "hips": "HIPS",
           "iswbc": "ISW-BC", "dvl": "DVL", "option_gail": "Option-GAIL"}
SPFFO_METHODS = ("spffo", "spffo_plain")


class Baseline(NamedTuple):
    """How the pipeline drives a module of spffo_jax.baselines (each has Config, fit, make_policy)."""

    options: bool  # Config takes num_options (--options)
    supplementary: bool  # fit takes supplementary (imperfect) demonstrations
    stochastic: bool  # make_policy(result, sample=True) samples the option
    segments: bool  # segment(result, ds, seed) labels steps, scored against the hidden mode
    online: bool = False  # fit interacts with the env (epochs are its training iterations)


BASELINES = {"bc": Baseline(False, False, False, False), "pffo": Baseline(True, False, True, True),
             "hips": Baseline(False, False, False, True), "iswbc": Baseline(False, True, False, False),
             "dvl": Baseline(False, True, False, False), "option_gail": Baseline(True, False, True, True, online=True)}
DEFAULT_OPTIONS = 4
# On the biped a pi_L head acting one step off its option makes the robot fall: with plain EM its
# error there is larger than the zero action's (experiments/option_diagnostics.py), and the
# filtered option is off on about 1% of steps, at the switches. eps = 0.5 cut that error about
# 5x and two of three seeds walked (results/biped.md).
BIPED_HEAD_SMOOTHING = 0.5
# The biped's 20 training demos of 1000 steps fill one batch of 64 trajectories, so an epoch was
# one Adam step and 3000 epochs left every method under-fitted (held-out likelihood and return
# still rising). Pieces of 100 steps give 3 batches per epoch for the same work per epoch.
BIPED_TRAIN_WINDOW = 100


def _other_k(method: str, options: int) -> bool:
    """The method has options and runs with K other than the default (named and filed apart)."""
    has_options = method in SPFFO_METHODS or (method in BASELINES and BASELINES[method].options)
    return has_options and options != DEFAULT_OPTIONS


def windowed(method: str) -> bool:
    """The method trains on batches of demonstration trajectories, which --train-window cuts
    (not ISW-BC and DVL, whose batches join two datasets, nor the online Option-GAIL)."""
    spec = BASELINES.get(method)
    return spec is None or not (spec.supplementary or spec.online)


def method_name(method: str, options: int) -> str:
    return METHODS[method] + (f" K={options}" if _other_k(method, options) else "")


def default_eval_episodes() -> int:
    """A small batch on a CPU, a large one where JAX sees an accelerator."""
    return 8 if jax.default_backend() == "cpu" else 256


def default_eval_every_epochs() -> int:
    """Sparse learning curves on a CPU, where one biped evaluation of the three SPFFO variants
    costs about 30 s (so `make train TASK=biped` stays within 15 minutes); dense on a GPU."""
    return 500 if jax.default_backend() == "cpu" else 100


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", required=True, help="a registry name (envs.NAMES)")
    p.add_argument("--method", default="spffo", choices=sorted(METHODS), help="spffo (default) or a baseline")
    p.add_argument("--data", default=None, help="default data/demos/<task>.npz")
    p.add_argument("--supplementary", default=None,
                   help="imperfect demos for ISW-BC and DVL (default data/demos/<task>_supp.npz)")
    p.add_argument("--out", default=None, help="default runs/<task>/<method>[-k<K>]/<timestamp>")
    p.add_argument("--options", type=int, default=DEFAULT_OPTIONS)
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--max-epochs", type=int, default=1000)
    p.add_argument("--patience", type=int, default=300)
    p.add_argument("--eval-every", type=int, default=10, help="epochs per compiled chunk (held-out likelihood)")
    p.add_argument("--eval-every-epochs", type=int, default=None,
                   help="epochs between env evaluations (default 500 on CPU, 100 on GPU)")
    p.add_argument("--eval-episodes", type=int, default=None, help="episodes per seed (default 8 on CPU, 256 on GPU)")
    p.add_argument("--episode-length", type=int, default=None, help="default: the dataset's horizon")
    p.add_argument("--gait-episodes", type=int, default=None,
                   help="biped: episodes per seed of the final gait report (default 16 on CPU, 64 on GPU; 0: skip)")
    p.add_argument("--baseline-config", default=None, metavar="JSON",
                   help='overrides of a baseline\'s Config fields, e.g. \'{"num_envs": 64}\' for Option-GAIL')
    p.add_argument("--hidden", type=int, nargs="+", default=None, metavar="H",
                   help="SPFFO's MLP hidden sizes (default (64, 64)); baselines take theirs in --baseline-config")
    p.add_argument("--train-window", type=int, default=None, metavar="STEPS",
                   help="train on the demos cut into pieces of STEPS steps (more batches per epoch): SPFFO and the "
                        f"baselines that train on demonstration batches (BC, PFFO, HIPS); default {BIPED_TRAIN_WINDOW} "
                        "on the biped, whole trajectories (0) elsewhere")
    p.add_argument("--min-usage", type=float, default=0.05)
    p.add_argument("--no-usage-constraint", action="store_true")
    p.add_argument("--head-smoothing", type=float, default=None,
                   help="SPFFO: weight eps/K of every step on every pi_L head in the M-step (Config.head_smoothing; "
                        f"default {BIPED_HEAD_SMOOTHING} on the biped, 0 elsewhere)")
    p.add_argument("--physics-constraints", dest="physics", action="store_true", default=None,
                   help="Table 1's torque and foot-box limits in the M-step (default: on for the biped)")
    p.add_argument("--no-physics-constraints", dest="physics", action="store_false")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    return args


def baseline_config(args):
    """The baseline's Config from the CLI: the shared fields, --options where it has options, and
    --baseline-config's JSON overrides. Raises ValueError naming what is wrong."""
    import dataclasses
    import importlib

    module = importlib.import_module(f"spffo_jax.baselines.{args.method}")
    common = {"max_epochs": args.max_epochs, "patience": args.patience, "eval_every": args.eval_every}
    if BASELINES[args.method].options:
        common["num_options"] = args.options
    if args.train_window and windowed(args.method):
        common["train_window"] = args.train_window
    if args.baseline_config:
        try:
            extra = json.loads(args.baseline_config)
        except json.JSONDecodeError as e:
            raise ValueError(f"--baseline-config is not JSON: {e}") from None
        fields = sorted(f.name for f in dataclasses.fields(module.Config))
        if not isinstance(extra, dict):
            raise ValueError("--baseline-config must be a JSON object of Config fields")
        if set(extra) - set(fields):
            raise ValueError(f"--baseline-config: {', '.join(sorted(set(extra) - set(fields)))} not a field of "
                             f"{METHODS[args.method]}'s Config ({', '.join(fields)})")
        common.update(extra)
    try:
        return module.Config(**common)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{METHODS[args.method]} config: {e}") from None


def _jsonable(cfg) -> dict:
    import dataclasses

    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(cfg).items()}


def _fail(msg: str) -> int:
    print(f"error: {msg}", file=sys.stderr)
    return 2


def clipped(policy_fn, ds: Demonstrations):
    """policy_fn with its actions clipped to the range of the demonstrated actions."""
    low = jnp.asarray(ds.act[ds.mask].min(0), jnp.float32)
    high = jnp.asarray(ds.act[ds.mask].max(0), jnp.float32)

    def fn(params, carry, obs, key):
        action, carry = policy_fn(params, carry, obs, key)
        return jnp.clip(action, low, high), carry

    return fn


def make_evaluator(env, policies: dict, ds: Demonstrations, episodes: int, horizon: int, seed: int):
    """evaluate(params[S, ...]) -> {name: returns [S, E]} for each (init_carry, policy_fn) in `policies`.

    One jitted program: a vmap over seeds of a vmapped rollout over episodes.
    """
    import envs

    fns = {name: (init_carry, clipped(policy, ds)) for name, (init_carry, policy) in policies.items()}

    @jax.jit
    def run(params):
        out = {}
        for name, (init_carry, policy) in fns.items():
            def one(p):
                return envs.rollout(env, policy, p, jax.random.PRNGKey(seed), episodes, horizon,
                                    init_carry=init_carry).returns

            out[name] = jax.vmap(one)(params)
        return out

    return run


def over_seeds(values) -> dict:
    """{'mean', 'std', 'per_seed'} of one number per seed, as summary.json stores them."""
    values = np.asarray(values)
    return {"mean": float(values.mean()), "std": float(values.std()), "per_seed": values.tolist()}


def gait_report(env, policy, params, ds: Demonstrations, out: Path, label: str, episodes: int, steps: int,
                variant: str = "deterministic") -> dict:
    """The biped's issue-8 numbers for one evaluation variant of every seed (one program per seed):
    fall-free fraction, forward speed against the expert's, Table 1 fraction; fig4_biped_walk.png
    (fig4_biped_walk_<variant>.png for other variants than the deterministic one: filmstrip and
    gait plots of seed 0's first episode) and, for the deterministic one, biped_walk.gif (its
    first 8 s). The expert's speed is the mean forward pelvis velocity (obs[4],
    pelvis frame) over the demos' valid steps."""
    from envs import biped_gait

    init_carry, policy_fn = policy
    expert_speed = float(np.asarray(ds.obs[..., 4], np.float32)[ds.mask].mean())
    # One seed per program: all seeds in one (5 x 64 episodes) hung on the 2-core CPU, every
    # thread idle, while the one-seed programs run; the episodes' keys are the same either way.
    num_seeds = jax.tree.leaves(params)[0].shape[0]
    recorder = biped_gait.make_recorder(env, clipped(policy_fn, ds), init_carry, episodes, steps)  # compiled once
    recs = [recorder(jax.tree.map(lambda x, i=i: x[i], params), jax.random.PRNGKey(777)) for i in range(num_seeds)]
    per_seed = [biped_gait.summarize(rec, expert_speed) for rec in recs]
    figure = "fig4_biped_walk.png" if variant == "deterministic" else f"fig4_biped_walk_{variant}.png"
    biped_gait.plot(recs[0], str(out / figure),
                    title=f"{label} on the biped: seed 0, episode 0 ({variant} policy, MJX)",
                    reference_speed=expert_speed)
    if variant == "deterministic":  # the walk as an animation (stick figures: no GL needed)
        from envs import biped_render

        alive = int(recs[0]["alive"][0].sum())
        biped_render.save_gif(recs[0]["qpos"][0, :alive], str(out / "biped_walk.gif"), title=label)
    keys = ("fall_free_fraction", "mean_speed_ratio", "table1_within_fraction", "torque_demand_within_fraction",
            "mean_steps_alive", "mean_speed")
    report = {k: over_seeds([r[k] for r in per_seed]) for k in keys}
    report.update(expert_speed=expert_speed, episodes_per_seed=episodes, seconds=steps * biped_gait.DT, variant=variant)
    return report


# SPFFO's evaluation variants: the most likely option's mean action, the option-marginal mean
# action under the same belief, and a sampled option (spffo.make_policy).
SPFFO_VARIANTS = {"deterministic": dict(sample_option=False), "marginal": dict(sample_option=False, marginal=True),
                  "stochastic": dict(sample_option=True)}


def spffo_policies(result_like) -> dict:
    out = {}
    for name, kwargs in SPFFO_VARIANTS.items():
        _, init_carry, policy = spffo.make_policy(result_like, 0, **kwargs)
        out[name] = (init_carry, policy)
    return out


def main(argv=None) -> int:
    args = parse_args(argv)
    import envs

    if args.task not in envs.NAMES:
        return _fail(f"unknown task {args.task!r}; choose one of {', '.join(envs.NAMES)}")
    data = Path(args.data or REPO_ROOT / "data" / "demos" / f"{args.task}.npz")
    card_path = data.with_name(f"{args.task}.json")
    try:
        ds = Demonstrations.load(data)
    except DataError as e:
        return _fail(f"{e} (make it with `make demos TASKS={args.task}`)")
    if ds.meta.get("task") not in (None, args.task):
        return _fail(f"{data} holds demos of {ds.meta['task']!r}, not {args.task!r}")
    card = json.loads(card_path.read_text()) if card_path.exists() else {}
    supplementary = None
    if args.method in BASELINES and BASELINES[args.method].supplementary:
        supp_path = Path(args.supplementary or data.with_name(f"{args.task}_supp.npz"))
        try:
            supplementary = Demonstrations.load(supp_path)
        except DataError as e:
            return _fail(f"{e} ({METHODS[args.method]} needs imperfect demos: make them with "
                         f"`python experiments/make_supplementary.py --tasks {args.task}`)")
    physics = args.task == "biped" if args.physics is None else args.physics
    if args.head_smoothing is None:
        args.head_smoothing = BIPED_HEAD_SMOOTHING if args.task == "biped" else 0.0
    if args.train_window is None:
        args.train_window = BIPED_TRAIN_WINDOW if args.task == "biped" and windowed(args.method) else 0
    if args.train_window < 0:
        return _fail(f"--train-window must be a number of steps >= 1, or 0 for whole trajectories; got {args.train_window}")
    if args.train_window and not windowed(args.method):
        return _fail(f"--train-window: {METHODS[args.method]} does not train on batches of demonstrations")
    if args.method == "spffo_plain":
        if args.physics:
            return _fail("--method spffo_plain is SPFFO without Lagrangian constraints: drop --physics-constraints")
        physics, args.no_usage_constraint = False, True
    if physics and args.task != "biped":
        return _fail("--physics-constraints are Table 1's limits of the biped; other tasks have none")
    task_constraints = ()
    if physics:
        from envs import biped_constraints

        task_constraints = biped_constraints.table1_constraints()
    try:
        cfg = spffo.Config(num_options=args.options, max_epochs=args.max_epochs, patience=args.patience,
                           eval_every=args.eval_every, task_constraints=task_constraints,
                           min_usage=None if args.no_usage_constraint else args.min_usage,
                           head_smoothing=args.head_smoothing, train_window=args.train_window or None,
                           **({"hidden_sizes": tuple(args.hidden)} if args.hidden else {}))
    except ValueError as e:
        return _fail(str(e))
    if args.eval_every_epochs is None:
        args.eval_every_epochs = default_eval_every_epochs()
    if args.eval_every_epochs < 1 or (args.eval_episodes is not None and args.eval_episodes < 1):
        return _fail("--eval-every-epochs and --eval-episodes must be positive")
    label = method_name(args.method, args.options)
    if args.method in BASELINES:
        try:
            base_cfg = baseline_config(args)
        except ValueError as e:
            return _fail(str(e))
    elif args.baseline_config:
        return _fail("--baseline-config is for the baselines; SPFFO takes its own flags")
    if args.hidden and args.method in BASELINES:
        return _fail(f"--hidden is SPFFO's; give {METHODS[args.method]} hidden sizes with --baseline-config "
                     "'{\"hidden_sizes\": [...]}'")
    run_dir = args.method + (f"-k{args.options}" if _other_k(args.method, args.options) else "")
    out = Path(args.out or REPO_ROOT / "runs" / args.task / run_dir / datetime.datetime.now().strftime("%Y%m%d-%H%M%S"))
    resumed_epoch = 0
    if (out / "checkpoints").exists() and any((out / "checkpoints").iterdir()):
        if not args.resume:
            return _fail(f"{out} already holds a run: pass --resume to continue it, or choose another --out")
        from spffo_jax import checkpoint

        ckpt = checkpoint.Checkpointer(str(out / "checkpoints"))
        resumed_epoch = ckpt.latest() or 0
        ckpt.close()

    episodes = args.eval_episodes or default_eval_episodes()
    horizon = args.episode_length or ds.horizon
    env = envs.make(args.task)
    if env.observation_size != ds.obs_dim or env.action_size != ds.act_dim:
        return _fail(f"{data}: obs/act dims {ds.obs_dim}/{ds.act_dim} do not match the {args.task} env's "
                     f"{env.observation_size}/{env.action_size}")
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps({"config": cfg.to_json(), "seeds": args.seeds, "task": args.task,
                                                 "data": str(data), "eval_episodes": episodes, "eval_every_epochs": args.eval_every_epochs,
                                                 "horizon": horizon,
                                                 "meta": ds.meta,
                                                 "baseline_config": _jsonable(base_cfg) if args.method in BASELINES else None},
                                                indent=2))

    train_idx, test_idx = ds.split_indices(cfg.test_fraction, cfg.split_seed)
    if args.method in SPFFO_METHODS:
        # make_policy needs the fit's config, normaliser and sizes before the fit exists; params
        # are an argument of the policy, so a result without them serves (the same normaliser:
        # fit computes it from the same training split).
        train_split = ds.subset(train_idx)
        normalizer = Normalizer.fit(train_split.obs, train_split.mask)
        shell = spffo.FitResult(cfg=cfg, seeds=(0,), params=None, normalizer=normalizer, obs_dim=ds.obs_dim,
                                act_dim=ds.act_dim, history={}, best_epoch=np.zeros(1), best_heldout=np.zeros(1),
                                epochs_run=0, resumed_from=0, wall_time_s=0.0, test_indices=test_idx)
        policies = spffo_policies(shell)
    else:
        import importlib

        from spffo_jax.baselines._fit import BaselineResult

        spec, module = BASELINES[args.method], importlib.import_module(f"spffo_jax.baselines.{args.method}")
        fit_kwargs = {"supplementary": supplementary} if spec.supplementary else {}
        if spec.online:
            fit_kwargs["env"] = env
        if spec.supplementary:  # these fit their normaliser on the union of both datasets
            from spffo_jax.baselines import iswbc

            normalizer = iswbc.union_batch(ds, supplementary, base_cfg.test_fraction, base_cfg.split_seed)[2]
        else:
            train_split = ds.subset(train_idx).to_jax()
            normalizer = Normalizer.fit(train_split.obs, train_split.mask)
        shell = BaselineResult(base_cfg, (0,), (), normalizer, ds.act_dim, np.zeros(1), np.zeros(1), 0, 0.0, test_idx)
        if spec.stochastic:
            policies = {name: module.make_policy(shell, sample=sample)[1:]
                        for name, sample in (("deterministic", False), ("stochastic", True))}
        else:
            policies = {"deterministic": module.make_policy(shell)[1:]}
    evaluator = make_evaluator(env, policies, ds, episodes, horizon, seed=12345)
    eval_rows: list[dict] = []
    eval_path = out / "eval.jsonl"
    if resumed_epoch and eval_path.exists():  # keep what the checkpoint covers, as fit does for metrics
        eval_rows = [r for r in map(json.loads, eval_path.read_text().splitlines()) if r["epoch"] <= resumed_epoch]
        eval_path.write_text("".join(json.dumps(r) + "\n" for r in eval_rows))
    elif eval_path.exists():
        eval_path.unlink()
    start = time.time()

    def evaluate(epoch, params):
        rets = jax.device_get(evaluator(params))
        row = {"epoch": epoch, "wall_s": time.time() - start}
        for name, r in rets.items():
            row[f"{name}_return_per_seed"] = np.asarray(r).mean(1).tolist()
        eval_rows.append(row)
        with open(eval_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        return {"return": float(np.mean(row["deterministic_return_per_seed"]))}

    if args.method in SPFFO_METHODS:
        result = spffo.fit(ds, cfg, seeds=args.seeds, out_dir=out, resume=args.resume, progress=not args.no_progress,
                           evaluate=evaluate, evaluate_every=args.eval_every_epochs)
        summary = train_cli.summarize(result, ds)
    else:
        if args.resume:
            return _fail("--resume is for SPFFO runs; baseline fits are short, run them again")
        result = module.fit(ds, base_cfg, seeds=args.seeds, evaluate=evaluate, evaluate_every=args.eval_every_epochs,
                            progress=not args.no_progress, **fit_kwargs)
        ll = np.asarray(result.best_heldout)
        summary = {"heldout_log_likelihood_per_step": over_seeds(ll),
                   "option_accuracy": None, "option_nmi": None, "epochs_run": result.epochs_run,
                   "best_epoch": np.asarray(result.best_epoch).tolist(), "seeds": list(args.seeds)}
        if spec.segments and ds.mode is not None:
            from spffo_jax.metrics import option_recovery

            test = ds.subset(result.test_indices)
            recs = [option_recovery(np.asarray(module.segment(result, test, i)), test.mode, test.mask)
                    for i in range(len(args.seeds))]
            for key, name in (("accuracy", "option_accuracy"), ("nmi", "option_nmi")):
                summary[name] = over_seeds([r[key] for r in recs])
    # The final numbers are those of the best held-out parameters (what fit returns).
    final = jax.device_get(evaluator(result.params))
    expert_r = card.get("demos", {}).get("expert_return_mean", ds.meta.get("expert_return_mean"))
    random_r = card.get("random_return_mean")
    for name, r in final.items():
        per_seed = np.asarray(r).mean(1)
        summary[f"return_{name}"] = {**over_seeds(per_seed), "episodes_per_seed": episodes}
        if expert_r is not None and random_r is not None and expert_r != random_r:
            score = (per_seed - random_r) / (expert_r - random_r)
            summary[f"normalized_score_{name}"] = {"mean": float(score.mean()), "std": float(score.std())}
    if args.task == "biped" and (args.gait_episodes is None or args.gait_episodes > 0):
        gait_episodes = args.gait_episodes or (16 if jax.default_backend() == "cpu" else 64)
        summary["gait"] = gait_report(env, policies["deterministic"], result.params, ds, out, label, gait_episodes, horizon)
        if "marginal" in policies:
            summary["gait_marginal"] = gait_report(env, policies["marginal"], result.params, ds, out, label,
                                                   gait_episodes, horizon, variant="marginal")
    summary.update(task=args.task, method=label, expert_return=expert_r, random_return=random_r,
                   wall_time_s=time.time() - start, device=jax.devices()[0].device_kind,
                   eval_horizon=horizon)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if args.method in SPFFO_METHODS:
        train_cli.save_model(result, str(out / "model.msgpack"))
        train_cli.plot_curves(result, str(out / "curves.png"))
        if ds.mode is not None:
            train_cli.plot_options(result, ds, str(out / "options.png"))
    else:
        import flax.serialization

        (out / "model.msgpack").write_bytes(flax.serialization.to_bytes(result.params))
    plot_eval(eval_rows, expert_r, random_r, str(out / "eval.png"), args.task, label)
    r = summary["return_deterministic"]
    acc = summary.get("option_accuracy") or {}
    line = f"{label} on {args.task}: return {r['mean']:.1f} ± {r['std']:.1f} (expert {expert_r}, random {random_r})"
    if acc:
        line += f", option accuracy {acc['mean']:.3f}"
    print(line + f", {summary['wall_time_s']:.0f} s -> {out}")
    return 0


def plot_eval(rows, expert_r, random_r, path, task, method="SPFFO"):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    epochs = [r["epoch"] for r in rows]
    for name, style in (("deterministic", "-"), ("marginal", "-."), ("stochastic", "--")):
        vals = np.array([r[f"{name}_return_per_seed"] for r in rows if f"{name}_return_per_seed" in r])
        if vals.size:
            ax.plot(epochs, vals.mean(1), style, label=f"{method} ({name})")
            ax.fill_between(epochs, vals.min(1), vals.max(1), alpha=0.2)
    for value, label, color in ((expert_r, "expert", "k"), (random_r, "random", "gray")):
        if value is not None:
            ax.axhline(value, color=color, ls=":", label=label)
    ax.set(xlabel="epoch", ylabel="episode return", title=f"{task}: learned policy in MJX")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
