"""Fit a method on a task's demonstrations and evaluate the learned policy in the MJX env.

    spffo experiment --task biped                      # SPFFO on data/demos/biped.npz
    spffo experiment --task ant --method bc --seeds 0 1 2 --max-epochs 1000

It reads as the data flows: resolve (task, data, method, config, run directory; every bad
input is one line and exit code 2, before anything is written) -> fit (the method's host
loop, with env evaluations between compiled chunks) -> evaluate (returns, normalised score,
option recovery, fidelity to the demos, and on the biped the gait report) -> write.

Writes OUT (default runs/<task>/<method>[-k<K>]/<timestamp>/): config.json, metrics.jsonl,
checkpoints/ (orbax; --resume continues a killed run with the same settings), eval.jsonl
(returns every --eval-every-epochs), model.msgpack, summary.json (evaluation/summary.py's schema plus the
evaluation), eval.png, and for SPFFO curves.png and options.png.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

from spffo_jax import cli
from spffo_jax.data import DataError, Demonstrations, datasets
from spffo_jax.evaluation import fidelity, rollouts, summary as summary_lib
from spffo_jax.pipeline import methods

REPO_ROOT = Path(__file__).resolve().parents[2]
# On the biped a pi_L head acting one step off its option makes the robot fall: with plain EM its
# error there is larger than the zero action's (experiments/option_diagnostics.py), and the
# filtered option is off on about 1% of steps, at the switches. eps = 0.5 cut that error about
# 5x and two of three seeds walked (results/biped.md).
BIPED_HEAD_SMOOTHING = 0.5
# The biped's 20 training demos of 1000 steps (15 since the three-way split) fill one batch of 64
# trajectories, so an epoch was one Adam step and 3000 epochs left every method under-fitted
# (held-out likelihood and return still rising). Pieces of 100 steps give 3 batches per epoch
# for the same work per epoch (2 for 15 demos' 150 pieces).
BIPED_TRAIN_WINDOW = 100


def _tasks():
    import envs

    return tuple(getattr(envs, "ALL_NAMES", envs.NAMES))


@dataclasses.dataclass(frozen=True)
class Args:
    task: str = cli.arg(help="the task (envs.make)", choices=_tasks(), required=True)
    method: str = cli.arg("spffo", help="the learner", choices=tuple(methods.METHODS))
    data: str | None = cli.arg(help="demonstrations: a spffo-jax .npz, minari:<id> (a local Minari dataset) or a "
                                    "D4RL-style .hdf5, ?mode=<info key> naming a Minari/HDF5 hidden-mode field "
                                    "(default data/demos/<task>.npz)", metavar="SPEC")
    supplementary: str | None = cli.arg(help="imperfect demos for ISW-BC and DVL, as --data (default "
                                             "<task>_supp.npz beside the demos)",
                                        metavar="FILE")
    out: str | None = cli.arg(help="run directory (default runs/<task>/<method>[-k<K>]/<timestamp>)", metavar="DIR")
    options: int = cli.arg(methods.DEFAULT_OPTIONS, help="number of options K (methods with options)")
    seeds: tuple[int, ...] = cli.arg((0,), help="training seeds, fitted at once (a vmap axis)")
    restarts: int | None = cli.arg(help="initialisations per seed, the best held-out kept (default: the method's)")
    max_epochs: int = cli.arg(1000, help="training epochs (Option-GAIL: iterations)")
    patience: int = cli.arg(300, help="early-stopping patience in epochs (0: never stop early)")
    eval_every: int = cli.arg(10, help="epochs per compiled chunk (held-out likelihood between chunks)")
    eval_every_epochs: int | None = cli.arg(help="epochs between env evaluations (default 500 on CPU, 100 on GPU)")
    eval_episodes: int | None = cli.arg(help="episodes per seed (default 8 on CPU, 256 on GPU)")
    episode_length: int | None = cli.arg(help="evaluation horizon, steps >= 1 (default: the dataset's)")
    gait_episodes: int | None = cli.arg(help="biped: episodes per seed of the gait report (default 16 on CPU, "
                                             "64 on GPU; 0 skips it)")
    baseline_config: str | None = cli.arg(help="JSON of Config fields of the method, e.g. '{\"num_envs\": 64}'",
                                          metavar="JSON")
    hidden: tuple[int, ...] | None = cli.arg(help="SPFFO's MLP hidden sizes (default 64 64)", metavar="H")
    train_window: int | None = cli.arg(help=f"train on pieces of this many steps (default {BIPED_TRAIN_WINDOW} on "
                                            "the biped for methods that train on demo batches, 0 = whole elsewhere)",
                                       metavar="STEPS")
    min_usage: float = cli.arg(0.05, help="SPFFO's option-usage constraint epsilon")
    no_usage_constraint: bool = cli.arg(False, help="switch SPFFO's option-usage constraint off")
    head_smoothing: float | None = cli.arg(help=f"SPFFO: weight eps/K of every step on every pi_L head "
                                                f"(default {BIPED_HEAD_SMOOTHING} on the biped, 0 elsewhere)")
    physics_constraints: bool | None = cli.arg(help="Table 1's biped limits in the M-step (default on for the biped)")
    resume: bool = cli.arg(False, help="continue the run in --out from its last checkpoint (same settings)")
    progress: bool = cli.arg(True, help="progress bars and status lines")
    tensorboard: bool = cli.arg(False, help="also log to OUT/tensorboard (tensorboard --logdir runs/)")


class UsageError(ValueError):
    """Bad input: the run stops with this one line and exit code 2, before writing anything."""


@dataclasses.dataclass
class Plan:
    """Everything a run needs, resolved and checked."""

    args: Args
    method: methods.Method
    cfg: object
    ds: Demonstrations
    data: str  # the demos' --data spec
    supplementary: Demonstrations | None
    card: dict
    out: Path
    env: object
    episodes: int
    horizon: int
    eval_every_epochs: int
    settings: dict  # what config.json stores and a resume must match


def default_eval_episodes() -> int:
    """A small batch on a CPU, a large one where JAX sees an accelerator."""
    return 8 if jax.default_backend() == "cpu" else 256


def default_eval_every_epochs() -> int:
    """Sparse learning curves on a CPU, where one biped evaluation costs about 30 s; dense on a GPU."""
    return 500 if jax.default_backend() == "cpu" else 100


def method_config(method: methods.Method, args: Args):
    """The method's Config from the flags that apply to it, the task's defaults and --baseline-config."""
    fields = {"max_epochs": args.max_epochs, "patience": args.patience or None, "eval_every": args.eval_every}
    if args.restarts is not None:
        fields["restarts"] = args.restarts
    if method.has_options:
        fields["num_options"] = args.options
    window = args.train_window
    if window is None:
        window = BIPED_TRAIN_WINDOW if args.task == "biped" and method.windowed else 0
    if window < 0:
        raise UsageError(f"--train-window must be a number of steps >= 1, or 0 for whole trajectories; got {window}")
    if window and not method.windowed:
        raise UsageError(f"--train-window: {method.label} does not train on batches of demonstrations")
    if window:
        fields["train_window"] = window
    spffo_like = method.module == "spffo_jax.spffo"
    if spffo_like:
        physics = args.task == "biped" if args.physics_constraints is None else args.physics_constraints
        if physics and method.fixed.get("task_constraints") == ():
            if args.physics_constraints:
                raise UsageError(f"--method {method.key} is SPFFO without Lagrangian constraints: drop "
                                 "--physics-constraints")
            physics = False
        if physics and args.task != "biped":
            raise UsageError("--physics-constraints are Table 1's limits of the biped; other tasks have none")
        if physics:
            from envs import biped_constraints

            fields["task_constraints"] = biped_constraints.table1_constraints()
        if "min_usage" not in method.fixed:
            fields["min_usage"] = None if args.no_usage_constraint else args.min_usage
        fields["head_smoothing"] = (args.head_smoothing if args.head_smoothing is not None
                                    else BIPED_HEAD_SMOOTHING if args.task == "biped" else 0.0)
        if args.hidden:
            fields["hidden_sizes"] = tuple(args.hidden)
    else:
        for flag, value in (("--hidden", args.hidden), ("--head-smoothing", args.head_smoothing),
                            ("--physics-constraints", args.physics_constraints)):
            if value:
                raise UsageError(f"{flag} is SPFFO's; give {method.label}'s Config fields with --baseline-config")
    if args.baseline_config:
        try:
            extra = json.loads(args.baseline_config)
        except json.JSONDecodeError as e:
            raise UsageError(f"--baseline-config is not JSON: {e}") from None
        if not isinstance(extra, dict):
            raise UsageError("--baseline-config must be a JSON object of Config fields")
        fields.update({k: tuple(v) if isinstance(v, list) else v for k, v in extra.items()})
    try:
        return method.config(**fields)
    except ValueError as e:
        raise UsageError(f"--baseline-config: {e}" if args.baseline_config and "not a field" in str(e) else str(e))


def config_json(cfg) -> dict:
    """A Config as JSON: tuples as lists, constraints by name."""
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if f.name == "task_constraints":
            v = [c.name for c in v]
        out[f.name] = list(v) if isinstance(v, tuple) else v
    return out


def resolve(args: Args) -> Plan:
    import envs

    method = methods.get(args.method)
    demos_dir = REPO_ROOT / "data" / "demos"
    data = args.data or str(demos_dir / f"{args.task}.npz")
    data = data if data.startswith("minari:") else str(Path(data))  # a path as config.json has always held it
    hint = f"make it with `make demos TASKS={args.task}`" if args.task in _tasks() and not args.data else ""
    ds = _load(data, hint)
    if ds.meta.get("task") not in (None, args.task):
        raise UsageError(f"{data} holds demos of {ds.meta['task']!r}, not {args.task!r}")
    # The card and the imperfect demos sit beside a local file (the shipped demos' folder for Minari).
    beside = demos_dir if data.startswith("minari:") else Path(data.split("?")[0]).parent
    card_path = beside / f"{args.task}.json"
    card = json.loads(card_path.read_text()) if card_path.exists() else {}
    supplementary = None
    if method.supplementary:
        supplementary = _load(args.supplementary or str(beside / f"{args.task}_supp.npz"),
                              f"{method.label} needs imperfect demos: make them with "
                              f"`python experiments/make_supplementary.py --tasks {args.task}`")
    cfg = method_config(method, args)
    if args.episode_length is not None and args.episode_length < 1:
        raise UsageError(f"--episode-length must be a number of steps >= 1, got {args.episode_length}")
    try:  # what the fit would refuse (seeds, splits, options, the warm start), before anything is written
        method.check(ds, cfg, args.seeds)
    except ValueError as e:
        raise UsageError(f"{data}: {e}") from None
    eval_every_epochs = args.eval_every_epochs or default_eval_every_epochs()
    if eval_every_epochs < 1 or (args.eval_episodes is not None and args.eval_episodes < 1):
        raise UsageError("--eval-every-epochs and --eval-episodes must be positive")
    env = envs.make(args.task)
    if env.observation_size != ds.obs_dim or env.action_size != ds.act_dim:
        raise UsageError(f"{data}: obs/act dims {ds.obs_dim}/{ds.act_dim} do not match the {args.task} env's "
                         f"{env.observation_size}/{env.action_size}")
    episodes = args.eval_episodes or default_eval_episodes()
    horizon = ds.horizon if args.episode_length is None else args.episode_length
    num_options = getattr(cfg, "num_options", None)
    out = Path(args.out or REPO_ROOT / "runs" / args.task / method.run_dir(num_options)
               / datetime.datetime.now().strftime("%Y%m%d-%H%M%S"))
    settings = {"method": method.key, "config": config_json(cfg), "seeds": list(args.seeds), "task": args.task,
                "data": data, "eval_episodes": episodes, "eval_every_epochs": eval_every_epochs,
                "horizon": horizon}
    _check_run_dir(out, args.resume, settings)
    return Plan(args, method, cfg, ds, data, supplementary, card, out, env, episodes, horizon, eval_every_epochs,
                settings)


def _load(spec: str, hint: str = "") -> Demonstrations:
    """datasets.load_any(spec), its errors (and a missing Minari/HDF5 reader) one UsageError line."""
    try:
        return datasets.load_any(spec)
    except DataError as e:
        raise UsageError(f"{e}" + (f" ({hint})" if hint else "")) from None
    except ImportError as e:
        raise UsageError(str(e)) from None


def _check_run_dir(out: Path, resume: bool, settings: dict) -> None:
    """A run directory that holds a run is continued only with --resume and the same settings."""
    holds_run = (out / "checkpoints").exists() and any((out / "checkpoints").iterdir())
    if holds_run and not resume:
        raise UsageError(f"{out} already holds a run: pass --resume to continue it, or choose another --out")
    saved_path = out / "config.json"
    if resume and saved_path.exists():
        saved = json.loads(saved_path.read_text())
        saved = {k: saved.get(k) for k in settings}
        fresh = json.loads(json.dumps(settings))
        if isinstance(saved["config"], dict):  # a resume may extend the budget (main records it)
            saved["config"] = {**saved["config"], "max_epochs": fresh["config"]["max_epochs"]}
        differ = sorted(k for k in settings if saved[k] != fresh[k])
        if differ:
            details = []
            for k in differ:
                if k == "config" and isinstance(saved[k], dict):
                    details += [f"config.{f}: {saved[k].get(f)!r} -> {fresh[k].get(f)!r}" for f in fresh[k]
                                if saved[k].get(f) != fresh[k].get(f)]
                else:
                    details.append(f"{k}: {saved[k]!r} -> {fresh[k]!r}")
            raise UsageError(f"--resume with settings that differ from {saved_path}: {'; '.join(details)}")


# --------------------------------------------------------------------------- fit, evaluate, write


def fit(plan: Plan, evaluator, log):
    """The method's fit with env evaluations between compiled chunks; returns (result, eval rows)."""
    spec = plan.method.spec(plan.ds, plan.cfg, plan.supplementary)
    rows: list[dict] = []
    eval_path = plan.out / "eval.jsonl"
    if plan.args.resume and eval_path.exists():  # keep what the checkpoint covers, as the loop does for metrics
        from spffo_jax.training import checkpoint, jsonl

        ckpt = checkpoint.Checkpointer(str(plan.out / "checkpoints"))
        upto = ckpt.latest() or 0
        ckpt.close()
        rows = jsonl.keep(eval_path, lambda r: r["epoch"] <= upto)
    elif eval_path.exists():
        eval_path.unlink()
    start = time.time()
    compiled = []

    def evaluate(epoch, params):
        t0 = time.time()
        if not compiled:
            log(f"evaluation in {plan.args.task}: compiling the rollouts ({len(plan.method.variants)} policies x "
                f"{len(plan.args.seeds)} seeds x {plan.episodes} episodes x {plan.horizon} steps)...")
        rets = {k: jax.device_get(v.returns) for k, v in evaluator(params, spec.normalizer).items()}
        if not compiled:
            log(f"evaluation compiled and ran in {time.time() - t0:.0f} s")
            compiled.append(True)
        row = {"epoch": epoch, "wall_s": time.time() - start, "eval_s": time.time() - t0}
        for name, r in rets.items():
            row[f"{name}_return_per_seed"] = np.asarray(r).mean(1).tolist()
        rows.append(row)
        with open(eval_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        return {"return": float(np.mean(row["deterministic_return_per_seed"]))}

    tb = _tensorboard(plan) if plan.args.tensorboard else None
    callback = None if tb is None else (lambda epoch, s: tb.scalars(epoch, s))
    result = plan.method.fit(plan.ds, plan.cfg, plan.args.seeds, supplementary=plan.supplementary, env=plan.env,
                             out_dir=str(plan.out), resume=plan.args.resume, progress=plan.args.progress,
                             evaluate=evaluate, evaluate_every=plan.eval_every_epochs, callback=callback, log=log)
    if tb is not None:
        tb.close()
    return result, rows


def evaluate(plan: Plan, result, evaluator, log) -> dict:
    """summary.json: the fit's summary, the final returns and scores of every variant (with the
    fitted normaliser), fidelity to the demonstrations and, on the biped, the gait report."""
    s = summary_lib.fit_summary(plan.method, result, plan.ds, plan.out)
    log(f"final evaluation: {plan.episodes} episodes x {len(result.seeds)} seeds of {plan.horizon} steps...")
    t0 = time.time()
    final = jax.device_get(evaluator(result.params, result.normalizer))  # the fitted normaliser
    log(f"final evaluation done in {time.time() - t0:.0f} s")
    expert_r = plan.card.get("demos", {}).get("expert_return_mean", plan.ds.meta.get("expert_return_mean"))
    random_r = plan.card.get("random_return_mean")
    for name, r in final.items():
        per_seed = np.asarray(r.returns).mean(1)
        s[f"return_{name}"] = {**rollouts.over_seeds(per_seed), "episodes_per_seed": plan.episodes}
        if expert_r is not None and random_r is not None and expert_r != random_r:
            score = (per_seed - random_r) / (expert_r - random_r)
            s[f"normalized_score_{name}"] = {"mean": float(score.mean()), "std": float(score.std())}
        info = getattr(r, "info", None) or {}
        if "success" in info:  # the staged tasks: the episode met its goal at some valid step
            from envs import pointmass

            done = pointmass.episode_success(info, r.mask)
            s[f"success_{name}"] = {**rollouts.over_seeds(done.mean(-1)), "episodes_per_seed": plan.episodes}
    s["fidelity"] = fidelity.report(plan.args.task, plan.ds, final["deterministic"])
    if plan.args.task == "biped" and (plan.args.gait_episodes is None or plan.args.gait_episodes > 0):
        gait_episodes = plan.args.gait_episodes or (16 if jax.default_backend() == "cpu" else 64)
        policies = plan.method.policies(result)
        label = s["method"]
        s["gait"] = rollouts.gait_report(plan.env, policies["deterministic"], result.params, plan.ds, plan.out,
                                           label, gait_episodes, plan.horizon, log=log)
        if "marginal" in policies:
            s["gait_marginal"] = rollouts.gait_report(plan.env, policies["marginal"], result.params, plan.ds,
                                                        plan.out, label, gait_episodes, plan.horizon,
                                                        variant="marginal", log=log)
    s.update(task=plan.args.task, expert_return=expert_r, random_return=random_r, eval_horizon=plan.horizon,
             option_decoder_eval=("the most likely option of the filtered chain (deterministic)"
                                  if plan.method.has_options else None))
    return s


def write(plan: Plan, result, s: dict, rows: list[dict], start: float) -> None:
    from flax import serialization

    from spffo_jax.training import train as train_cli

    s["wall_time_s"] = time.time() - start
    (plan.out / "summary.json").write_text(json.dumps(s, indent=2))
    if plan.method.module == "spffo_jax.spffo":
        train_cli.save_model(result, str(plan.out / "model.msgpack"))
        train_cli.plot_curves(result, str(plan.out / "curves.png"))
        if plan.ds.mode is not None:
            train_cli.plot_options(result, plan.ds, str(plan.out / "options.png"))
    else:
        (plan.out / "model.msgpack").write_bytes(serialization.to_bytes(
            {"params": result.params, "normalizer": result.normalizer._asdict()}))
    plot_eval(rows, s.get("expert_return"), s.get("random_return"), str(plan.out / "eval.png"), plan.args.task,
              s["method"])


def final_line(s: dict, out: Path) -> str:
    """One line with rounded numbers: return, expert and random, recovery, the biped's gait."""
    r = s["return_deterministic"]
    line = f"{s['method']} on {s['task']}: return {r['mean']:.1f} ± {r['std']:.1f}"
    refs = [f"{name} {s[key]:.1f}" for name, key in (("expert", "expert_return"), ("random", "random_return"))
            if s.get(key) is not None]
    if refs:
        line += f" ({', '.join(refs)})"
    if s.get("success_deterministic"):
        line += f", success {100 * s['success_deterministic']['mean']:.0f}%"
    if s.get("option_accuracy"):
        line += f", option accuracy {s['option_accuracy']['mean']:.2f}"
    if s.get("gait"):
        g = s["gait"]
        line += (f", fall-free {g['fall_free_fraction']['mean']:.2f}, speed/expert {g['mean_speed_ratio']['mean']:.2f}"
                 f", Table 1 within {g['table1_within_fraction']['mean']:.3f}")
    return line + f", {s['wall_time_s']:.0f} s -> {out}"


def main(argv=None) -> int:
    try:
        args = cli.parse(Args, argv, prog="spffo experiment", description=__doc__.split("\n\n")[0])
    except cli.UsageExit as e:
        return e.code
    log = print if args.progress else (lambda _msg: None)
    try:
        plan = resolve(args)
    except UsageError as e:
        return cli.fail(str(e))
    start = time.time()
    plan.out.mkdir(parents=True, exist_ok=True)
    config_path = plan.out / "config.json"
    if not (args.resume and config_path.exists()):
        config_path.write_text(json.dumps({**plan.settings, "meta": plan.ds.meta}, indent=2))
    else:  # the same settings (resolve checked them), perhaps a longer budget: say so, change nothing else
        saved = json.loads(config_path.read_text())
        before, after = saved["config"]["max_epochs"], plan.settings["config"]["max_epochs"]
        if before != after:
            saved["config"]["max_epochs"] = after
            saved.setdefault("resumes", []).append({"date": summary_lib.provenance()["date"],
                                                    "max_epochs": [before, after]})
            config_path.write_text(json.dumps(saved, indent=2))
    spec = plan.method.spec(plan.ds, plan.cfg, plan.supplementary)
    # One compiled program for every evaluation, trajectories included (the fidelity metrics need them).
    evaluator = rollouts.make_evaluator(plan.env, plan.method, spec, plan.ds, plan.episodes, plan.horizon, seed=12345,
                                          trajectories=True)
    result, rows = fit(plan, evaluator, log)
    s = evaluate(plan, result, evaluator, log)
    write(plan, result, s, rows, start)
    print(final_line(s, plan.out))
    return 0


def _tensorboard(plan: Plan):
    from spffo_jax.training import tensorboard

    return tensorboard.Writer(plan.out / "tensorboard")


def plot_eval(rows, expert_r, random_r, path, task, method="SPFFO"):
    """Evaluation return over training (markers, so a single evaluation shows) against the
    expert's and a random policy's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    epochs = [r["epoch"] for r in rows]
    for name, style in (("deterministic", "-o"), ("marginal", "-.s"), ("stochastic", "--^")):
        vals = np.array([r[f"{name}_return_per_seed"] for r in rows if f"{name}_return_per_seed" in r])
        if vals.size:
            ax.plot(epochs[: len(vals)], vals.mean(1), style, markersize=4, label=f"{method} ({name})")
            ax.fill_between(epochs[: len(vals)], vals.min(1), vals.max(1), alpha=0.2)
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
