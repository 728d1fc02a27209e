"""Command line: fit SPFFO on a demonstrations file, many seeds in one compiled program.

    python -m spffo_jax.train --data FILE --options K --seeds 0 1 2 --max-epochs N --out DIR

Writes to DIR: config.json, metrics.jsonl (one row per seed and epoch: loss, Q, train and
held-out log-likelihood, multipliers, option usage), checkpoints/ (orbax; --resume continues
a killed run), model.msgpack (best parameters per seed and the normaliser), summary.json,
curves.png and, where the data has a hidden mode, options.png. Bad input exits with
code 2, a one-line message and no output written.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from spffo_jax import spffo
from spffo_jax.data import DataError, Demonstrations
from spffo_jax.metrics import option_recovery


def parse_args(argv=None) -> argparse.Namespace:
    defaults = spffo.Config()
    p = argparse.ArgumentParser(prog="python -m spffo_jax.train", description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="demonstrations .npz (spffo_jax.data format)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--options", type=int, default=defaults.num_options, help="number of options K")
    p.add_argument("--seeds", type=int, nargs="+", default=[defaults.seed], help="training seeds (a vmap axis)")
    p.add_argument("--max-epochs", type=int, default=defaults.max_epochs)
    p.add_argument("--hidden", type=int, nargs="+", default=list(defaults.hidden_sizes), help="MLP hidden sizes")
    p.add_argument("--lr", type=float, default=defaults.learning_rate)
    p.add_argument("--batch-size", type=int, default=defaults.batch_size)
    p.add_argument("--grad-clip", type=float, default=defaults.grad_clip)
    p.add_argument("--patience", type=int, default=defaults.patience, help="early-stopping patience in epochs (0: off)")
    p.add_argument("--eval-every", type=int, default=defaults.eval_every, help="epochs per compiled chunk")
    p.add_argument("--checkpoint-every", type=int, default=None, help="epochs between checkpoints (default: every chunk)")
    p.add_argument("--test-fraction", type=float, default=defaults.test_fraction)
    p.add_argument("--min-usage", type=float, default=defaults.min_usage, help="option-usage constraint epsilon")
    p.add_argument("--no-usage-constraint", action="store_true", help="switch the option-usage constraint off")
    p.add_argument("--inference", choices=["auto", "sequential", "parallel"], default="auto",
                   help="E-step: lax.scan, lax.associative_scan, or by backend (parallel on GPU)")
    p.add_argument("--resume", action="store_true", help="continue from the checkpoints in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p.parse_args(argv)


def config_from_args(args: argparse.Namespace) -> spffo.Config:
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
        test_fraction=args.test_fraction,
        min_usage=None if args.no_usage_constraint else args.min_usage,
        parallel_inference={"auto": None, "sequential": False, "parallel": True}[args.inference],
    )


def _fail(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return 2


def summarize(result: spffo.FitResult, ds: Demonstrations) -> dict:
    test = ds.subset(result.test_indices)
    per_seed = []
    for i, seed in enumerate(result.seeds):
        row = {
            "seed": seed,
            "best_epoch": int(result.best_epoch[i]),
            "heldout_log_likelihood_per_step": float(result.best_heldout[i]),
        }
        if test.mode is not None:
            rec = option_recovery(np.asarray(spffo.segment(result, test, i)), test.mode, test.mask)
            row["option_accuracy"] = rec["accuracy"]
            row["option_nmi"] = rec["nmi"]
        per_seed.append(row)

    def mean_std(key):
        vals = [r[key] for r in per_seed if key in r]
        return {"mean": float(np.mean(vals)), "std": float(np.std(vals))} if vals else None

    return {
        "method": "SPFFO",
        "num_options": result.cfg.num_options,
        "epochs_run": result.epochs_run,
        "resumed_from_epoch": result.resumed_from,
        "wall_time_s": result.wall_time_s,
        "device": str(jax.devices()[0].device_kind),
        "host": platform.node(),
        "heldout_log_likelihood_per_step": mean_std("heldout_log_likelihood_per_step"),
        "option_accuracy": mean_std("option_accuracy"),
        "option_nmi": mean_std("option_nmi"),
        "seeds": per_seed,
    }


def plot_curves(result: spffo.FitResult, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    num_seeds = len(result.seeds)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    for name, ax in zip(("log_likelihood", "heldout_ll"), axes):
        values = result.history[name].reshape(-1, num_seeds)
        epochs = np.arange(1, values.shape[0] + 1)
        for s in range(num_seeds):
            ok = np.isfinite(values[:, s])
            ax.plot(epochs[ok], values[ok, s], marker="." if name == "heldout_ll" else None, label=f"seed {result.seeds[s]}")
        ax.set_xlabel("epoch")
        ax.set_title("train log-likelihood / step" if name == "log_likelihood" else "held-out log-likelihood / step")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"SPFFO, K={result.cfg.num_options}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_options(result: spffo.FitResult, ds: Demonstrations, path: str, num_trajectories: int = 4) -> None:
    """Inferred options (Viterbi, relabelled by the best match) against the hidden mode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    test = ds.subset(result.test_indices)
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
    fig.suptitle(f"SPFFO K={result.cfg.num_options}: Viterbi options (matched) vs the hidden mode, held-out trajectories")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def save_model(result: spffo.FitResult, path: str) -> None:
    from flax import serialization

    blob = serialization.to_bytes({"params": result.params, "normalizer": result.normalizer._asdict()})
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        f.write(blob)
    os.replace(tmp, path)


def load_model(run_dir: str | os.PathLike) -> spffo.FitResult:
    """The fitted model of a run directory (config.json and model.msgpack, as written by this
    CLI or by spffo_jax.experiment): every seed's best parameters and the normaliser, for
    make_policy, posterior, segment and log_likelihood. History and timings are not restored;
    test_indices are the split the run held out (recomputed from its config and data)."""
    import dataclasses

    from flax import serialization

    from spffo_jax.models import Normalizer

    with open(os.path.join(run_dir, "config.json")) as f:
        saved = json.load(f)
    fields = {f.name for f in dataclasses.fields(spffo.Config)}
    raw = {k: v for k, v in saved["config"].items() if k in fields and k != "task_constraints"}
    raw["hidden_sizes"] = tuple(raw["hidden_sizes"])
    cfg = spffo.Config(**raw)  # the constraints shaped the fit; using it needs none
    with open(os.path.join(run_dir, "model.msgpack"), "rb") as f:
        blob = serialization.msgpack_restore(f.read())
    params = jax.tree.map(jnp.asarray, blob["params"])
    normalizer = Normalizer(*(jnp.asarray(blob["normalizer"][k]) for k in Normalizer._fields))
    low = params["params"]["low"]
    last = sorted(low, key=lambda name: int(name.split("_")[-1]))[-1]
    act_dim = low[last]["kernel"].shape[-1] // (2 * cfg.num_options)
    seeds = tuple(saved.get("seeds", [cfg.seed]))
    test_indices = np.array([], int)
    if os.path.exists(saved.get("data", "")):
        test_indices = Demonstrations.load(saved["data"]).split_indices(cfg.test_fraction, cfg.split_seed)[1]
    zeros = np.zeros(len(seeds))
    return spffo.FitResult(cfg, seeds, params, normalizer, int(normalizer.mean.shape[-1]), int(act_dim), {},
                           zeros.astype(int), zeros, 0, 0, 0.0, test_indices)


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        cfg = config_from_args(args)
    except ValueError as e:
        return _fail(str(e))
    try:
        ds = Demonstrations.load(args.data)
    except DataError as e:
        return _fail(str(e))
    if ds.num_trajectories < 2:
        return _fail(f"{args.data}: needs at least 2 trajectories (one is held out), found {ds.num_trajectories}")
    ckpt_dir = os.path.join(args.out, "checkpoints")
    if not args.resume and os.path.isdir(ckpt_dir) and os.listdir(ckpt_dir):
        return _fail(f"{args.out} already holds a run: pass --resume to continue it, or choose another --out")
    if args.resume and os.path.exists(os.path.join(args.out, "config.json")):
        with open(os.path.join(args.out, "config.json")) as f:
            old = json.load(f)
        if old.get("config") != json.loads(json.dumps(cfg.to_json())) or old.get("seeds") != args.seeds:
            return _fail(f"--resume with settings that differ from those saved in {args.out}/config.json")

    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "config.json"), "w") as f:
        json.dump({"config": cfg.to_json(), "seeds": args.seeds, "data": os.path.abspath(args.data), "meta": ds.meta}, f, indent=2)
    t0 = time.time()
    result = spffo.fit(ds, cfg, seeds=args.seeds, out_dir=args.out, resume=args.resume,
                       checkpoint_every=args.checkpoint_every, progress=not args.no_progress)
    summary = summarize(result, ds)
    summary["total_time_s"] = time.time() - t0
    save_model(result, os.path.join(args.out, "model.msgpack"))
    plot_curves(result, os.path.join(args.out, "curves.png"))
    if ds.mode is not None:
        plot_options(result, ds, os.path.join(args.out, "options.png"))
    with open(os.path.join(args.out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    ll = summary["heldout_log_likelihood_per_step"]
    line = f"SPFFO K={cfg.num_options}, {len(args.seeds)} seed(s): held-out log-lik/step {ll['mean']:.3f} ± {ll['std']:.3f}"
    if summary["option_accuracy"] is not None:
        acc = summary["option_accuracy"]
        line += f", option accuracy {acc['mean']:.3f} ± {acc['std']:.3f}"
    print(line + f"  ({result.epochs_run} epochs, {summary['total_time_s']:.1f} s) -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
