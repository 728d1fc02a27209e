"""What the offline baselines share: Table 3's optimiser on a per-batch loss, as a learner of
the one host loop (spffo_jax/training/loop.py: chunks, held-out early stopping, restarts, checkpoints).

Each baseline supplies its model's `init(key) -> params`, `loss(params, batch, key)` (per
valid step; `key` is the step's own PRNG key) and `log_likelihood(params, batch) -> its
log-likelihood per valid step of a batch`, which scores the validation split (early stopping,
restarts) and the returned parameters on the validation and test splits (training/result.py);
the training is SPFFO's (trajectory batches, Adam with gradient clipping), so the methods
differ only there.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple, Sequence

import jax
import numpy as np
import optax

from spffo_jax.data import DemoBatch, Demonstrations
from spffo_jax.spffo.models import Normalizer
from spffo_jax.training import checks as training_checks, loop
from spffo_jax.training.result import FitResult, from_loop
from spffo_jax.training.split import Split


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """The training fields every offline baseline shares: Table 3's optimiser (Adam, learning
    rate 3e-4, batch of 64 trajectories, gradient clipping 1.0, at most 3000 epochs), early
    stopping on the validation split, restarts and the three splits, as SPFFO's `Config`. Each
    baseline's Config extends it."""

    hidden_sizes: tuple[int, ...] = (64, 64)  # the policy network
    learning_rate: float = 3e-4
    batch_size: int = 64  # trajectories per step, as SPFFO
    max_epochs: int = 3000
    grad_clip: float = 1.0
    patience: int | None = 300
    eval_every: int = 10
    restarts: int = 1  # as SPFFO's Config: independent initialisations per seed, the best-scored kept
    validation_fraction: float = 0.2  # as SPFFO's Config (training/split.py)
    test_fraction: float = 0.2
    split_seed: int = 0
    train_window: int | None = None  # as SPFFO's Config: train on pieces of this many steps

    def __post_init__(self):
        training_checks.require(self, training_checks.shared(self))


@dataclasses.dataclass(frozen=True)
class WeightedNLLConfig(TrainConfig):
    """TrainConfig and ``nll_beta``, for the baselines with Gaussian action heads: the training
    loss weighs each action dimension's log-density with its own stop-gradient
    sigma^(2 nll_beta) (``models.beta_weighted_log_prob``; 0 is maximum likelihood, as SPFFO's
    Config.nll_beta). The held-out score, which early stopping reads, stays the likelihood."""

    nll_beta: float = 0.0

    def __post_init__(self):
        super().__post_init__()
        if not 0.0 <= self.nll_beta <= 1.0:
            raise ValueError(f"Config: invalid nll_beta={self.nll_beta!r} (need 0 <= nll_beta <= 1)")


class AdamState(NamedTuple):
    params: Any
    opt_state: Any


def optimizer(cfg) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(cfg.grad_clip), optax.adam(cfg.learning_rate))


def adam_learner(cfg, init: Callable[[jax.Array], Any], loss: Callable[[Any, Any, jax.Array], jax.Array],
                 heldout: Callable[[Any], jax.Array]) -> loop.Learner:
    """One Adam step on `loss` per batch; the loop keeps and returns the params."""
    opt = optimizer(cfg)

    def init_state(key):
        params = init(key)
        return AdamState(params, opt.init(params))

    def step(state: AdamState, batch, key):
        value, grad = jax.value_and_grad(loss)(state.params, batch, key)
        updates, opt_state = opt.update(grad, state.opt_state, state.params)
        return AdamState(optax.apply_updates(state.params, updates), opt_state), {"loss": value}

    return loop.Learner(init=init_state, step=step, score=lambda s: heldout(s.params), params=lambda s: s.params)


def windowed(cfg, train):
    """`train` cut into pieces of cfg.train_window steps (as Demonstrations.windows), or as it is."""
    if cfg.train_window is None:
        return train
    if type(train) is not DemoBatch:
        raise ValueError(f"train_window: {type(train).__name__} batches are not demonstrations")
    return Demonstrations(*(np.asarray(x) for x in train)).windows(cfg.train_window).to_jax()


def eval_batches(ds: Demonstrations, split: Split) -> tuple[DemoBatch, DemoBatch | None]:
    """The validation and test demos as DemoBatches (None without a test split)."""
    test = ds.subset(split.test).to_jax() if len(split.test) else None
    return ds.subset(split.validation).to_jax(), test


def fit(method: str, cfg, ds: Demonstrations, seeds: Sequence[int], train, init, loss, log_likelihood,
        normalizer: Normalizer, split: Split, *, desc: str, out_dir=None, resume: bool = False,
        evaluate=None, evaluate_every: int | None = None, progress: bool = False, callback=None,
        log=None, checkpoint_every: int | None = None) -> FitResult:
    """Train a loss-based baseline with the host loop and return its FitResult: `log_likelihood`
    of the validation split is the selection score. With `out_dir`, a checkpoint every
    `checkpoint_every` epochs (default every chunk), as SPFFO's fit (loop.LoopConfig)."""
    validation, test = eval_batches(ds, split)
    out = loop.run(adam_learner(cfg, init, loss, lambda params: log_likelihood(params, validation)),
                   windowed(cfg, train), loop.LoopConfig.of(cfg, checkpoint_every=checkpoint_every), seeds,
                   out_dir=out_dir, resume=resume,
                   progress=progress, desc=desc, evaluate=evaluate, evaluate_every=evaluate_every, callback=callback,
                   log=log)
    return from_loop(out, method=method, cfg=cfg, normalizer=normalizer, obs_dim=ds.obs_dim, act_dim=ds.act_dim,
                     split=split, log_likelihood=log_likelihood, validation=validation, test=test)

