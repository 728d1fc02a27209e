"""SPFFO: EM over options without terminations, with a Lagrangian M-step (docs/design.md).

The method's public face. Its pieces live where the data flows:

    config.py          the settings (`Config`)
    objective.py       the E-step and the Lagrangian M-step + dual ascent in one train step
    features.py        what constraints precompute of the demos (kept beside the checkpoints)
    training/loop.py   the host loop every learner shares (chunks, early stopping, restarts, resume)
    policy.py          posteriors, segmentations and the hierarchical policy of a fitted model

`fit` composes them: the demos' training split (cut into pieces with `train_window`) is the
data, the train step the learner, the validation split the score that early stopping and the
choice among restarts use; the test split is left to the report (training/split.py).

    result = spffo.fit(ds, spffo.Config(num_options=4), seeds=[0, 1, 2])
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, Callable, Sequence

import jax
import numpy as np

from spffo_jax.data import Demonstrations
from spffo_jax.spffo import features, pieces as pieces_lib, warm_start
from spffo_jax.spffo.config import LABELS_THROUGHOUT, Config  # noqa: F401  (re-exported)
from spffo_jax.spffo.models import ChainPotentials, Normalizer  # noqa: F401  (re-exported)
from spffo_jax.spffo.objective import (  # noqa: F401  (the train step's public names)
    Batch,
    TrainState,
    constraint_set,
    e_step,
    expected_log_likelihood,
    heads,
    heldout_score,
    init_state,
    label_posterior,
    learner,
    log_likelihood_per_step,
    make_batch,
    make_model,
    make_train_chunk,
    make_train_step,
    marginal_log_likelihood,
    potentials,
    with_features,
)
from spffo_jax.spffo.policy import (  # noqa: F401
    PolicyCarry,
    choose_option,
    initial_carry,
    log_likelihood,
    make_policy,
    posterior,
    segment,
)
from spffo_jax.spffo.saved import load_model  # noqa: F401  (re-exported: a saved run read back)
from spffo_jax.training import loop, split as splits
from spffo_jax.training.result import FitResult, from_loop, without_params

#: The method's key in the registry of learners (spffo_jax.pipeline.methods).
METHOD = "spffo"


def normalizer_for(ds: Demonstrations, cfg: Config) -> Normalizer:
    """The observation normaliser a fit of `ds` uses: statistics of its training split."""
    train = ds.subset(splits.of(ds, cfg).train)
    return Normalizer.fit(train.obs, train.mask)


def check(ds: Demonstrations, cfg: Config) -> None:
    """ValueError where `fit(ds, cfg)` would fail in its warm start, which runs before the loop:
    decision_points compares each step with other demos' steps, so it needs two training demos."""
    if cfg.init == "decision_points":
        train = ds.subset(splits.of(ds, cfg).train)
        demos = int((train.mask.sum(1) > 0).sum())
        if demos < 2:
            raise ValueError(f"init decision_points needs at least 2 training demos (it compares each step with "
                             f"other demos'), the training split has {demos}")


def fit(
    ds: Demonstrations,
    cfg: Config,
    seeds: Sequence[int] | None = None,
    out_dir: str | os.PathLike | None = None,
    resume: bool = False,
    checkpoint_every: int | None = None,
    progress: bool = True,
    callback: Callable[[int, dict], None] | None = None,
    evaluate: Callable[[int, Any], dict] | None = None,
    evaluate_every: int | None = None,
    devices: Sequence[Any] | None = None,
    log: Callable[[str], None] | None = None,
    init_labels: np.ndarray | None = None,
) -> FitResult:
    """Fit SPFFO on `ds` for every seed (and `cfg.restarts` initialisations of each) at once.

    One compiled program: seeds x restarts are a vmap axis, sharded over `devices` (default
    all of `jax.devices()` when there are several and they divide the members). With
    `out_dir`: `metrics.jsonl` (one line per epoch, seed and restart), orbax checkpoints every
    `checkpoint_every` epochs (default every chunk) and the constraint features; `resume=True`
    continues from the last checkpoint and reaches the same parameters as an uninterrupted run.
    `evaluate(epoch, params [S, ...])` runs every `evaluate_every` epochs and after the last
    chunk; `callback(epoch, summary)` after every chunk (loop.run). `init_labels` (int [N, T],
    options in [0, K) per step of `ds`, e.g. `warm_start.residual_clusters`) replace the E-step's
    posterior for the first `cfg.label_warmup_steps` Adam steps of every restart: a warm start
    that EM refines. Without them, `cfg.init` chooses the starts (default "auto": each restart its own).
    """
    seeds = tuple(int(s) for s in (seeds if seeds is not None else (cfg.seed,)))
    say = log or (print if progress else (lambda _msg: None))
    split = splits.of(ds, cfg)
    train_idx = split.train
    train_ds = ds.subset(train_idx)
    if cfg.train_window == "auto":  # the fit (and its saved config) then names the window it used
        window = pieces_lib.memory_window(train_ds, decision=cfg.decision_thresholds)
        cfg = dataclasses.replace(cfg, train_window=window)
        pieces_of = f"pieces of {cfg.train_window} steps" if cfg.train_window else "whole demos"
        say(f"SPFFO: {pieces_of} (train_window auto: the demos' memory spans)")
    pieces = train_ds if cfg.train_window is None else train_ds.windows(cfg.train_window)
    # Given labels start every restart of every seed. Else each restart starts from its own
    # Config.init start (warm_start.restart_starts), drawn with its seed (see Config.init): the
    # label sets are seed-major, one per distinct start, and a restart names its offset in its
    # seed's sets (-1: at random).
    offsets, label_sets = np.zeros(cfg.restarts, np.int32), np.zeros(len(seeds), np.int32)
    sets = None if init_labels is None else [init_labels]
    if init_labels is None:
        # The labels steer only the first label_warmup_steps Adam steps: a resume whose restored
        # states are past them gets all-zero label sets, one per start, which the train step reads
        # but never uses, instead of making the starts again (minutes on ant). Results are the
        # uninterrupted run's (tests/test_spffo.py).
        past = resume and _past_label_warmup(cfg, out_dir, pieces.num_trajectories)
        starts, made = ((list(warm_start.restart_starts(cfg.init, cfg.restarts)), None) if past
                        else _start_labels(cfg, train_ds, seeds, say))
        kinds = list(dict.fromkeys(k for k in starts if k != "random"))
        offsets = np.asarray([kinds.index(k) if k != "random" else -1 for k in starts], np.int32)
        label_sets = np.arange(len(seeds), dtype=np.int32) * len(kinds)
        if kinds and past:
            say("SPFFO: resumed past the label warm-up, so the starts' labels are not made again")
            sets = [np.zeros(ds.mask.shape, np.int32)] * (len(seeds) * len(kinds))
        elif kinds:
            say(f"SPFFO: restarts of each seed start from {', '.join(starts)} "
                f"(labels of the {len(train_idx)} training demos)")
            sets = [_scatter(ds, train_idx, made[seed, k]) for seed in seeds for k in kinds]
    labels = None if sets is None else jax.numpy.stack([_label_pieces(ds, cfg, s, train_idx) for s in sets], axis=1)
    train = features.train_batch(pieces, constraint_set(cfg), out_dir, log=say if progress or log else None)
    train = train._replace(labels=labels)
    validation = make_batch(ds, split.validation)
    if cfg.decision_weight is not None:
        weights = pieces_lib.decision_weights(ds.subset(split.validation), cfg.decision_weight, cfg.decision_thresholds)
        validation = validation._replace(weights=jax.numpy.asarray(weights))
        say(f"SPFFO: the held-out score gives {cfg.decision_weight:g} of its weight to the validation demos' decisions")
    test = make_batch(ds, split.test) if len(split.test) else None
    normalizer = Normalizer.fit(train_ds.obs, train_ds.mask)
    shape_batch = jax.tree.map(lambda x: x[:2, :1], train)
    out = loop.run(learner(cfg, train_ds, shape_batch, validation, normalizer), train,
                   loop.LoopConfig.of(cfg, checkpoint_every=checkpoint_every), seeds, out_dir=out_dir, resume=resume,
                   progress=progress, desc="SPFFO EM", evaluate=evaluate, evaluate_every=evaluate_every,
                   callback=callback, devices=devices, log=log, init_inputs=label_sets, restart_inputs=offsets)
    return from_loop(out, method=METHOD, cfg=cfg, normalizer=normalizer, obs_dim=ds.obs_dim, act_dim=ds.act_dim,
                     split=split, validation=validation, test=test,
                     log_likelihood=lambda params, batch: log_likelihood_per_step(cfg, params, normalizer, batch))


def _past_label_warmup(cfg: Config, out_dir, num_pieces: int) -> bool:
    """Whether `out_dir`'s latest checkpoint is past every restart's label warm-up: its epoch
    times the Adam steps per epoch (loop.make_chunk's batches of the pieces) reaches
    cfg.label_warmup_steps."""
    path = None if out_dir is None else os.path.join(out_dir, "checkpoints")
    if path is None or not os.path.isdir(path):
        return False
    from spffo_jax.training import checkpoint

    epoch = checkpoint.Checkpointer(path).latest()
    if epoch is None:
        return False
    steps_per_epoch = 1 if cfg.batch_size is None else num_pieces // min(cfg.batch_size, num_pieces)
    return epoch * steps_per_epoch >= cfg.label_warmup_steps


def _start_labels(cfg: Config, train_ds: Demonstrations, seeds, say) -> tuple[list[str], dict]:
    """(each restart's start, {(seed, start): labels of train_ds}). Under init="auto" a start these
    demos cannot make (decision_points on one demo, or with fewer decisions than options) is
    replaced by a random one and said; a start named alone fails as it would."""
    starts, made = list(warm_start.restart_starts(cfg.init, cfg.restarts)), {}
    for kind in dict.fromkeys(k for k in starts if k != "random"):
        try:
            memo = {}  # one start's EMs, shared by the seeds
            for seed in seeds:
                made[seed, kind] = warm_start.labels_for(kind, train_ds, cfg.num_options, seed, cfg.min_dwell,
                                                          decision=cfg.decision_thresholds, memo=memo)
        except ValueError as e:
            if cfg.init != "auto":
                raise ValueError(f"init {kind}: {e}") from e
            say(f"SPFFO: no {kind} start ({e}): its restarts start at random")
            starts = [k if k != kind else "random" for k in starts]
    return starts, made


def _scatter(ds: Demonstrations, idx, labels_of_subset) -> np.ndarray:
    """Labels of the trajectories `idx` placed in an [N, T] array of all of `ds` (0 elsewhere)."""
    out = np.zeros(ds.mask.shape, np.int32)
    out[np.asarray(idx)] = labels_of_subset
    return out


def _label_pieces(ds: Demonstrations, cfg: Config, labels, train_idx) -> jax.Array:
    """`labels` of the training trajectories, cut into the same pieces as the demos."""
    labels = np.asarray(labels)
    if labels.shape != ds.mask.shape or not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(f"init_labels: need int labels of shape {ds.mask.shape} (the demos' [N, T]), "
                         f"got {labels.dtype} {labels.shape}")
    bad = ds.mask & ((labels < 0) | (labels >= cfg.num_options))
    if bad.any():
        n, t = np.argwhere(bad)[0]
        raise ValueError(f"init_labels: label {labels[n, t]} at trajectory {n}, step {t} is not an option "
                         f"in [0, {cfg.num_options})")
    train_ds = dataclasses.replace(ds.subset(train_idx), mode=np.where(ds.mask, labels, 0)[train_idx])
    pieces = train_ds if cfg.train_window is None else train_ds.windows(cfg.train_window)
    return jax.numpy.asarray(pieces.mode, jax.numpy.int32)


def spec(ds: Demonstrations, cfg: Config) -> FitResult:
    """A FitResult without parameters: what `make_policy` needs (config, normaliser, sizes)
    before a fit exists, e.g. to compile evaluation rollouts that take the parameters as input.
    Its normaliser is the one `fit` computes from the same data and config."""
    return without_params(METHOD, cfg, normalizer_for(ds, cfg), ds.obs_dim, ds.act_dim, splits.of(ds, cfg))
