"""Command line: fit SPFFO on a demonstrations file, many seeds in one compiled program.

    python -m spffo_jax.training.train --data FILE --options K --seeds 0 1 2 --max-epochs N --out DIR

Writes to DIR: config.json, metrics.jsonl (one row per seed and epoch: loss, Q, train
log-likelihood and validation selection score, multipliers, option usage), checkpoints/ (orbax; --resume continues
a killed run), model.msgpack (best parameters per seed and the normaliser), summary.json,
curves.png and, where the data has a hidden mode, options.png. Bad input exits with
code 2, a one-line message and no output written.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from spffo_jax import atomic, cli, spffo
from spffo_jax.data import DataError, Demonstrations, datasets
from spffo_jax.evaluation import summary as summary_lib
from spffo_jax.evaluation.metrics import option_recovery
from spffo_jax.pipeline import methods
from spffo_jax.spffo import warm_start
from spffo_jax.training import loop, split as splits

_DEFAULTS = spffo.Config()


@dataclasses.dataclass(frozen=True)
class Args:
    data: str = cli.arg(help="demonstrations: a spffo-jax .npz, minari:<id> (a local Minari dataset) or a "
                             "D4RL-style .hdf5; add ?mode=<info key> to name a Minari/HDF5 hidden-mode field",
                        metavar="SPEC", required=True)
    out: str = cli.arg(help="output directory", metavar="DIR", required=True)
    options: int = cli.arg(_DEFAULTS.num_options, help="number of options K")
    seeds: tuple[int, ...] = cli.arg((_DEFAULTS.seed,), help="training seeds, fitted at once (a vmap axis)")
    restarts: int = cli.arg(_DEFAULTS.restarts, help="initialisations per seed; each seed keeps the best-scored one "
                                                     "on the validation split")
    init: str = cli.arg(_DEFAULTS.init, help="where EM starts: auto (restart r from linear_hmm, decision_points, "
                                             "piece_mixture, random in turn, the validation score choosing), or "
                                             "restart 0 from linear_hmm (a switching linear regression's options), "
                                             "residual_clusters, piece_mixture (one option per piece of "
                                             "--min-dwell steps), decision_points, and the others at random; or "
                                             "random (spffo_jax/spffo/warm_start.py)",
                        choices=warm_start.INITS)
    max_epochs: int = cli.arg(_DEFAULTS.max_epochs, help="training epochs")
    hidden: tuple[int, ...] = cli.arg(_DEFAULTS.hidden_sizes, help="MLP hidden sizes", metavar="H")
    lr: float = cli.arg(_DEFAULTS.learning_rate, help="Adam learning rate")
    batch_size: int = cli.arg(_DEFAULTS.batch_size, help="trajectories per step")
    grad_clip: float = cli.arg(_DEFAULTS.grad_clip, help="gradient clipping (global norm)")
    patience: int = cli.arg(_DEFAULTS.patience, help="early-stopping patience in epochs (0: off)")
    eval_every: int = cli.arg(_DEFAULTS.eval_every, help="epochs per compiled chunk")
    checkpoint_every: int | None = cli.arg(help="epochs between checkpoints (default: every chunk)")
    validation_fraction: float = cli.arg(_DEFAULTS.validation_fraction,
                                         help="fraction of the trajectories early stopping and the restart choice score")
    test_fraction: float = cli.arg(_DEFAULTS.test_fraction, help="fraction of the trajectories held out from the whole "
                                                                 "fit, for the test log-likelihood (0: none)")
    min_usage: float = cli.arg(_DEFAULTS.min_usage, help="option-usage constraint epsilon")
    no_usage_constraint: bool = cli.arg(False, help="switch the option-usage constraint off")
    min_dwell: float | None = cli.arg(help="dwell prior: the posterior's options last at least this many steps "
                                           "on average (a constraint; default none)", metavar="STEPS")
    min_std: float = cli.arg(_DEFAULTS.min_std, help="floor of every pi_L head's std, in action units", metavar="STD")
    no_std_floor: bool = cli.arg(False, help="no floor on the heads' std but their own e^-5")
    inference: str = cli.arg("auto", help="E-step: lax.scan, lax.associative_scan, or by backend",
                             choices=("auto", "sequential", "parallel"))
    resume: bool = cli.arg(False, help="continue from the checkpoints in --out (same settings)")
    progress: bool = cli.arg(True, help="progress bar and status lines")
    tensorboard: bool = cli.arg(False, help="also log to OUT/tensorboard (tensorboard --logdir runs/)")


def parse_args(argv=None) -> Args:
    return cli.parse(Args, argv, prog="spffo train", description=__doc__.split("\n\n")[0])


def config_from_args(args: Args) -> spffo.Config:
    return spffo.Config(
        num_options=args.options,
        hidden_sizes=tuple(args.hidden),
        learning_rate=args.lr,
        batch_size=args.batch_size,
        max_epochs=args.max_epochs,
        grad_clip=args.grad_clip,
        patience=args.patience or None,
        seed=args.seeds[0],
        eval_every=args.eval_every,
        restarts=args.restarts,
        init=args.init,
        validation_fraction=args.validation_fraction,
        test_fraction=args.test_fraction,
        min_usage=None if args.no_usage_constraint else args.min_usage,
        min_dwell=args.min_dwell,
        min_std=None if args.no_std_floor else args.min_std,
        parallel_inference={"auto": None, "sequential": False, "parallel": True}[args.inference],
    )


def summarize(result: spffo.FitResult, ds: Demonstrations) -> dict:
    """summary.json of a fit (spffo_jax/evaluation/summary.py's schema)."""
    return summary_lib.fit_summary(methods.get("spffo"), result, ds)


def plot_curves(result: spffo.FitResult, path: str) -> None:
    """Train log-likelihood and validation selection score per step over epochs, one line per
    seed and restart (the restart each seed keeps drawn solid, the others thin)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    restarts = result.num_restarts
    chosen = result.chosen_restart if result.chosen_restart is not None else np.zeros(len(result.seeds), int)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    for name, ax in zip(("log_likelihood", "selection_score"), axes):
        values = np.asarray(result.history[name]).reshape(-1, len(result.seeds) * restarts)
        epochs = np.arange(1, values.shape[0] + 1)
        for m in range(values.shape[1]):
            s, r = divmod(m, restarts)
            ok = np.isfinite(values[:, m])
            kept = r == chosen[s]
            label = f"seed {result.seeds[s]}" + (f" restart {r}" if restarts > 1 else "") if kept or restarts < 4 else None
            ax.plot(epochs[ok], values[ok, m], marker="." if name == "selection_score" else None, markersize=3,
                    lw=1.4 if kept else 0.5, alpha=1.0 if kept else 0.5, color=f"C{s % 10}", label=label)
        ax.set_xlabel("epoch")
        ax.set_title("train log-likelihood / step" if name == "log_likelihood" else "validation selection score / step")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    extra = f", {restarts} restarts per seed (kept: solid)" if restarts > 1 else ""
    fig.suptitle(f"SPFFO, K={result.cfg.num_options}{extra}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_options(result: spffo.FitResult, ds: Demonstrations, path: str, num_trajectories: int = 4) -> None:
    """Inferred options (Viterbi, relabelled by the best match) against the hidden mode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    test = ds.subset(result.report_indices)
    pred = np.asarray(spffo.segment(result, test, 0))
    mapping = option_recovery(pred, test.mode, test.mask)["mapping"]
    pred, modes, masks = pred[:num_trajectories], test.mode[:num_trajectories], test.mask[:num_trajectories]
    cmap = plt.get_cmap("tab10")
    fig, axes = plt.subplots(len(pred), 1, figsize=(10, 0.9 * len(pred) + 0.8), squeeze=False)
    for ax, p, m, valid in zip(axes[:, 0], pred, modes, masks):
        length = int(valid.sum())
        relabelled = np.array([mapping.get(int(o), -1) for o in p[:length]])
        for row, labels in ((1, m[:length]), (0, relabelled)):
            colors = [cmap(int(c) % 10) if c >= 0 else (0.8, 0.8, 0.8, 1.0) for c in labels]
            ax.bar(np.arange(length), 1.0, bottom=row, width=1.0, color=colors, linewidth=0)
        ax.set_yticks([0.5, 1.5], ["options", "hidden mode"])
        ax.set_xlim(0, length)
        ax.set_ylim(0, 2)
    axes[-1, 0].set_xlabel("t")
    fig.suptitle(f"SPFFO K={result.cfg.num_options}: Viterbi options (matched) vs the hidden mode, "
                 f"{'test' if len(result.test_indices) else 'validation'} trajectories")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def save_model(result: spffo.FitResult, path: str) -> None:
    from flax import serialization

    blob = serialization.to_bytes({"params": result.params, "normalizer": result.normalizer._asdict()})
    atomic.write_bytes(path, blob)


def load_model(run_dir: str | os.PathLike) -> spffo.FitResult:
    """The fitted model of a run directory (config.json and model.msgpack, as written by this
    CLI or by spffo_jax.pipeline.experiment): every seed's best parameters and the normaliser, for
    make_policy, posterior, segment and log_likelihood. History, scores and timings are not
    restored; validation_indices and test_indices are the run's splits (recomputed from its
    config and data; empty where the data cannot be read)."""
    import dataclasses

    from flax import serialization

    from spffo_jax.spffo.models import Normalizer
    from spffo_jax.training.result import without_params

    with open(os.path.join(run_dir, "config.json")) as f:
        saved = json.load(f)
    fields = {f.name for f in dataclasses.fields(spffo.Config)}
    raw = {k: v for k, v in saved["config"].items() if k in fields and k != "task_constraints"}
    raw["hidden_sizes"] = tuple(raw["hidden_sizes"])
    if "validation_fraction" not in saved["config"]:
        # Made before the test split (see results/README.md): its one held-out split is
        # today's validation split without a test split, the same trajectories.
        raw.update(validation_fraction=raw.get("test_fraction", 0.2), test_fraction=0.0)
    cfg = spffo.Config(**raw)  # the constraints shaped the fit; using it needs none
    with open(os.path.join(run_dir, "model.msgpack"), "rb") as f:
        blob = serialization.msgpack_restore(f.read())
    params = jax.tree.map(jnp.asarray, blob["params"])
    normalizer = Normalizer(*(jnp.asarray(blob["normalizer"][k]) for k in Normalizer._fields))
    low = params["params"]["low"]
    last = sorted(low, key=lambda name: int(name.split("_")[-1]))[-1]
    act_dim = low[last]["kernel"].shape[-1] // (2 * cfg.num_options)
    seeds = tuple(saved.get("seeds", [cfg.seed]))
    split = splits.Split(*(np.array([], int),) * 3)
    data = saved.get("data", "")
    if data.startswith("minari:") or os.path.exists(data.split("?")[0]):
        try:
            split = splits.of(datasets.load_any(data), cfg)
        except (DataError, ImportError):
            pass  # the data moved or its reader is not installed: the model is usable without the split
    return without_params("spffo", cfg, normalizer, normalizer.mean.shape[-1], act_dim, split, seeds)._replace(
        params=params)


def main(argv=None) -> int:
    try:
        args = parse_args(argv)
    except cli.UsageExit as e:
        return e.code
    try:
        cfg = config_from_args(args)
    except ValueError as e:
        return cli.fail(str(e))
    try:
        ds = datasets.load_any(args.data)
    except DataError as e:
        return cli.fail(str(e))
    except ImportError as e:  # a Minari or HDF5 dataset without the optional extra
        return cli.fail(str(e))
    try:  # what the fit and the loop would refuse, refused before anything is written
        methods.get("spffo").check(ds, cfg, args.seeds)
        loop.LoopConfig.of(cfg, checkpoint_every=args.checkpoint_every)
    except ValueError as e:
        return cli.fail(f"{args.data}: {e}")
    ckpt_dir = os.path.join(args.out, "checkpoints")
    if not args.resume and os.path.isdir(ckpt_dir) and os.listdir(ckpt_dir):
        return cli.fail(f"{args.out} already holds a run: pass --resume to continue it, or choose another --out")
    data = args.data if args.data.startswith("minari:") else os.path.abspath(args.data)
    settings = {"config": cfg.to_json(), "seeds": list(args.seeds), "data": data}
    config_path = os.path.join(args.out, "config.json")
    if args.resume and os.path.exists(config_path):
        with open(config_path) as f:
            old = json.load(f)
        differ = [k for k in settings if old.get(k) != json.loads(json.dumps(settings[k]))]
        if differ:
            return cli.fail(f"--resume with settings that differ from those saved in {config_path}: {', '.join(differ)}")
    else:
        os.makedirs(args.out, exist_ok=True)
        with open(config_path, "w") as f:
            json.dump({**settings, "method": "spffo", "meta": ds.meta}, f, indent=2)
    t0 = time.time()
    tb = None
    if args.tensorboard:
        from spffo_jax.training import tensorboard

        tb = tensorboard.Writer(os.path.join(args.out, "tensorboard"))
    result = spffo.fit(ds, cfg, seeds=args.seeds, out_dir=args.out, resume=args.resume,
                       checkpoint_every=args.checkpoint_every, progress=args.progress,
                       callback=None if tb is None else tb.scalars)
    if tb is not None:
        tb.close()
    summary = summary_lib.fit_summary(methods.get("spffo"), result, ds, args.out)
    summary["total_time_s"] = time.time() - t0
    save_model(result, os.path.join(args.out, "model.msgpack"))
    plot_curves(result, os.path.join(args.out, "curves.png"))
    if ds.mode is not None:
        plot_options(result, ds, os.path.join(args.out, "options.png"))
    with open(os.path.join(args.out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    ll, test = summary["heldout_log_likelihood_per_step"], summary["test_log_likelihood_per_step"]
    line = f"SPFFO K={cfg.num_options}, {len(args.seeds)} seed(s): held-out log-lik/step {ll['mean']:.3f} ± {ll['std']:.3f}"
    if test is not None:
        line += f", test {test['mean']:.3f} ± {test['std']:.3f}"
    if summary["option_accuracy"] is not None:
        acc = summary["option_accuracy"]
        line += f", option accuracy {acc['mean']:.3f} ± {acc['std']:.3f}"
    if result.num_restarts > 1:
        line += f", restarts kept {list(map(int, result.chosen_restart))} of {result.num_restarts}"
    print(line + f"  ({result.epochs_run} epochs, {summary['total_time_s']:.1f} s) -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
