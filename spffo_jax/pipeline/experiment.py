"""Fit a method on a task's demonstrations and evaluate the learned policy in the MJX env.

    spffo experiment --task biped                      # SPFFO on data/demos/biped.npz
    spffo experiment --task ant --method bc --seeds 0 1 2 --max-epochs 1000

It reads as the data flows: resolve (plan.py: task, data, method, config, run directory; every
bad input is one line and exit code 2, before anything is written) -> fit (the method's host
loop, with env evaluations between compiled chunks) -> evaluate (returns, normalised score,
option recovery, fidelity to the demos, and on the biped the gait report) -> write.

Writes OUT (default runs/<task>/<method>[-k<K>]/<timestamp>/): config.json, metrics.jsonl,
checkpoints/ (orbax; --resume continues a killed run with the same settings), eval.jsonl
(returns every --eval-every-epochs), model.msgpack, summary.json (evaluation/summary.py's schema plus the
evaluation), eval.png, and for SPFFO curves.png and options.png.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

from spffo_jax import cli
from spffo_jax.evaluation import fidelity, rollouts, summary as summary_lib
from spffo_jax.pipeline import methods
from spffo_jax.pipeline.plan import (BIPED_HEAD_SMOOTHING, BIPED_TRAIN_WINDOW, Plan, UsageError, resolve,
                                     tasks as _tasks)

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
    baseline_config: str | None = cli.arg(help="JSON of Config fields of the method, e.g. '{\"num_envs\": 64}', "
                                               "or @FILE holding it",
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
    compiled, kept = [], len(rows)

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
    return result, rows, sum(r["eval_s"] for r in rows[kept:])


def evaluate(plan: Plan, result, evaluator, log, phases: dict) -> dict:
    """summary.json: the fit's summary, the final returns and scores of every variant (with the
    fitted normaliser), fidelity to the demonstrations and, on the biped, the gait report.
    `phases` gets the seconds of the fit's summary, the final evaluation and the gait report."""
    t0 = time.time()
    s = summary_lib.fit_summary(plan.method, result, plan.ds, plan.out)
    phases["fit_summary_s"] = time.time() - t0  # held-out scores and option recovery (a Viterbi compile)
    log(f"final evaluation: {plan.episodes} episodes x {len(result.seeds)} seeds of {plan.horizon} steps...")
    t0 = time.time()
    final = jax.device_get(evaluator(result.params, result.normalizer))  # the fitted normaliser
    phases["final_evaluation_s"] = time.time() - t0
    log(f"final evaluation done in {time.time() - t0:.0f} s")
    expert_r = plan.card.get("demos", {}).get("expert_return_mean", plan.ds.meta.get("expert_return_mean"))
    random_r = plan.card.get("random_return_mean")
    for name, r in final.items():
        per_seed = np.asarray(r.returns).mean(1)
        s[f"return_{name}"] = {**rollouts.over_seeds(per_seed), "episodes_per_seed": plan.episodes}
        if expert_r is not None and random_r is not None and expert_r != random_r:
            score = rollouts.normalized_score(per_seed, expert_r, random_r)
            s[f"normalized_score_{name}"] = rollouts.over_seeds(score)
        info = getattr(r, "info", None) or {}
        if "success" in info:  # the staged tasks: the episode met its goal at some valid step
            from envs import pointmass

            done = pointmass.episode_success(info, r.mask)
            s[f"success_{name}"] = {**rollouts.over_seeds(done.mean(-1)), "episodes_per_seed": plan.episodes}
    s["fidelity"] = fidelity.report(plan.args.task, plan.ds, final["deterministic"])
    t0 = time.time()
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
        phases["gait_report_s"] = time.time() - t0
    s.update(task=plan.args.task, expert_return=expert_r, random_return=random_r, eval_horizon=plan.horizon,
             data_sha256=plan.checksums,
             option_decoder_eval=("the most likely option of the filtered chain (deterministic)"
                                  if plan.method.has_options else None))
    return s


def write(plan: Plan, result, s: dict, rows: list[dict], start: float, phases: dict) -> None:
    """The model and the figures, then summary.json (last: its presence marks a finished run)
    with the seconds of every phase."""
    from flax import serialization

    from spffo_jax.training import train as train_cli

    t0 = time.time()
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
    phases["model_and_figures_s"] = time.time() - t0
    s["wall_time_s"] = time.time() - start
    s["phases_s"] = {k: round(v, 3) for k, v in phases.items()}
    (plan.out / "summary.json").write_text(json.dumps(s, indent=2))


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
    t0 = time.time()
    try:
        plan = resolve(args)
    except UsageError as e:
        return cli.fail(str(e))
    start = time.time()
    phases = {"resolve_s": start - t0}  # the demos read, the env built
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
    t0 = time.time()
    result, rows, eval_s = fit(plan, evaluator, log)
    fit_s = time.time() - t0
    # The fit's wall time, split: what precedes its loop (warm starts, constraint features,
    # batches), the first chunk's compile, the env evaluations between chunks, and the rest (the
    # compiled chunks, checkpoints, metrics).
    phases.update(before_loop_s=fit_s - result.wall_time_s, compile_s=result.compile_time_s,
                  evaluations_during_fit_s=eval_s,
                  training_s=result.wall_time_s - result.compile_time_s - eval_s)
    s = evaluate(plan, result, evaluator, log, phases)
    write(plan, result, s, rows, start, phases)
    log("phases: " + ", ".join(f"{k[:-2].replace('_', ' ')} {v:.1f} s" for k, v in phases.items()))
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
