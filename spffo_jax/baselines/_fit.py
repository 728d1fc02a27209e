"""The training loop the offline baselines share: Adam on a per-batch loss, epochs under
`lax.scan`, seeds vmapped, held-out early stopping and evaluation between compiled chunks.

Each baseline supplies its model's `init(key) -> params`, `loss(params, batch)` (per valid
step) and `heldout(params) -> log-likelihood per valid step`; the loop is the same as
SPFFO's `fit` (trajectory batches, Table 3's optimiser), so the methods differ only there.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from spffo_jax.data import DemoBatch, Demonstrations
from spffo_jax.models import Normalizer


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """The training fields every offline baseline shares: Table 3's optimiser (Adam, learning
    rate 3e-4, batch of 64 trajectories, gradient clipping 1.0, at most 3000 epochs), held-out
    early stopping and the split, as SPFFO's `Config`. Each baseline's Config extends it."""

    hidden_sizes: tuple[int, ...] = (64, 64)  # the policy network
    learning_rate: float = 3e-4
    batch_size: int = 64  # trajectories per step, as SPFFO
    max_epochs: int = 3000
    grad_clip: float = 1.0
    patience: int | None = 300
    eval_every: int = 10
    test_fraction: float = 0.2
    split_seed: int = 0
    train_window: int | None = None  # as SPFFO's Config: train on pieces of this many steps


class BaselineResult(NamedTuple):
    cfg: Any
    seeds: tuple[int, ...]
    params: Any  # leading seed axis
    normalizer: Normalizer
    act_dim: int
    best_heldout: np.ndarray  # [S] held-out log-likelihood per valid step
    best_epoch: np.ndarray
    epochs_run: int
    wall_time_s: float
    test_indices: np.ndarray


def run(cfg, seeds: Sequence[int], train: DemoBatch, init: Callable, loss: Callable, heldout: Callable,
        evaluate=None, evaluate_every: int | None = None, progress: bool = False, desc: str = "fit"):
    """Train every seed; returns (best params [S, ...], best held-out [S], best epoch [S], epochs run, wall s).

    `cfg` is a TrainConfig (learning_rate, grad_clip, batch_size, max_epochs, patience, eval_every).
    `evaluate(epoch, params)` runs every `evaluate_every` epochs and after the last chunk.
    """
    opt = optax.chain(optax.clip_by_global_norm(cfg.grad_clip), optax.adam(cfg.learning_rate))
    if cfg.train_window is not None:
        if type(train) is not DemoBatch:
            raise ValueError(f"train_window: {desc} trains on {type(train).__name__}, not demonstrations")
        whole = Demonstrations(*(np.asarray(x) for x in train))
        train = whole.windows(cfg.train_window).to_jax()
    n_train = train.obs.shape[0]
    bs = min(cfg.batch_size, n_train)
    steps_per_epoch = max(n_train // bs, 1)

    def epoch(carry, _):
        params, opt_state, key = carry
        key, sub = jax.random.split(key)
        order = jax.random.permutation(sub, n_train)[: steps_per_epoch * bs].reshape(steps_per_epoch, bs)

        def step(c, idx):
            p, o = c
            value, grad = jax.value_and_grad(loss)(p, jax.tree.map(lambda x: x[idx], train))
            updates, o = opt.update(grad, o, p)
            return (optax.apply_updates(p, updates), o), value

        (params, opt_state), values = jax.lax.scan(step, (params, opt_state), order)
        return (params, opt_state, key), values.mean()

    @jax.jit
    def chunk(carry):
        carry, losses = jax.vmap(lambda c: jax.lax.scan(epoch, c, None, length=cfg.eval_every))(carry)
        return carry, losses, jax.vmap(heldout)(carry[0])

    def init_carry(key):
        params = init(key)
        return params, opt.init(params), key

    carry = jax.vmap(init_carry)(jnp.stack([jax.random.PRNGKey(s) for s in seeds]))
    best_params, best_ll = carry[0], np.full(len(seeds), -np.inf)
    best_epoch, stale = np.zeros(len(seeds), int), np.zeros(len(seeds), int)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=cfg.max_epochs, desc=desc, unit="epoch", dynamic_ncols=True)
    t0, e, last_eval = time.time(), 0, {}
    while e < cfg.max_epochs and not (cfg.patience is not None and np.all(stale >= cfg.patience)):
        carry, losses, ll = chunk(carry)
        e += cfg.eval_every
        ll = np.asarray(ll)
        better = ll > best_ll
        best_params = jax.tree.map(lambda new, old: jnp.where(better.reshape((-1,) + (1,) * (new.ndim - 1)), new, old),
                                   carry[0], best_params)
        best_ll, best_epoch = np.where(better, ll, best_ll), np.where(better, e, best_epoch)
        stale = np.where(better, 0, stale + cfg.eval_every)
        done = e >= cfg.max_epochs or (cfg.patience is not None and np.all(stale >= cfg.patience))
        if evaluate is not None and (done or e % (evaluate_every or cfg.eval_every) < cfg.eval_every):
            last_eval = evaluate(e, carry[0])
        if bar is not None:
            bar.update(cfg.eval_every)
            bar.set_postfix({"loss": float(np.mean(losses)), "heldout_ll": float(ll.mean()), **last_eval})
    if bar is not None:
        bar.close()
    return best_params, best_ll, best_epoch, e, time.time() - t0
