"""Behaviour cloning: a Markov Gaussian MLP policy fitted by maximum likelihood.

    pi(a | s) = N(a; mu_theta(s), diag(sigma_theta(s)^2)),   max_theta sum_{valid t} log pi(a_t | s_t)

The network is the same function class as SPFFO's low-level policy with one option (a tanh
MLP whose last layer gives the mean and the log-std, clipped to the same range), trained with
the same optimiser (Adam, Table 3's learning rate and gradient clipping) on the same
trajectory batches, held-out split and early stopping. With K = 1 SPFFO's pi_H is the
constant 1 and its likelihood is exactly this one (tests/test_bc.py checks it), so the
difference between the two columns of Table 2 is the options and nothing else.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from spffo_jax.data import DemoBatch, Demonstrations
from spffo_jax.models import LOG_STD_MAX, LOG_STD_MIN, MLP, Normalizer, gaussian_log_prob


@dataclasses.dataclass(frozen=True)
class Config:
    hidden_sizes: tuple[int, ...] = (64, 64)
    learning_rate: float = 3e-4
    batch_size: int = 64  # trajectories per step, as SPFFO
    max_epochs: int = 3000
    grad_clip: float = 1.0
    patience: int | None = 300
    eval_every: int = 10
    test_fraction: float = 0.2
    split_seed: int = 0


class GaussianPolicy(nn.Module):
    act_dim: int
    hidden_sizes: Sequence[int] = (64, 64)

    @nn.compact
    def __call__(self, obs):
        out = MLP(self.hidden_sizes, 2 * self.act_dim, name="low")(obs)
        mean, log_std = jnp.split(out, 2, axis=-1)
        return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


class BCResult(NamedTuple):
    cfg: Config
    seeds: tuple[int, ...]
    params: Any  # leading seed axis
    normalizer: Normalizer
    act_dim: int
    best_heldout: np.ndarray  # [S] held-out log-likelihood per valid step
    best_epoch: np.ndarray
    epochs_run: int
    wall_time_s: float
    test_indices: np.ndarray


def log_likelihood(model: GaussianPolicy, params, normalizer: Normalizer, batch: DemoBatch) -> jax.Array:
    """Sum of log pi(a_t | s_t) over the valid steps of the batch."""
    mean, log_std = model.apply(params, normalizer(batch.obs))
    return jnp.sum(jnp.where(batch.mask, gaussian_log_prob(batch.act, mean, log_std), 0.0))


def _batch(ds: Demonstrations, idx) -> DemoBatch:
    sub = ds.subset(np.asarray(idx))
    return sub.to_jax()


def fit(ds: Demonstrations, cfg: Config = Config(), seeds: Sequence[int] = (0,), evaluate=None,
        evaluate_every: int | None = None, progress: bool = False) -> BCResult:
    """Fit BC for every seed at once (seeds vmapped), early stopping on held-out likelihood.

    `evaluate(epoch, params)` as in `spffo.fit`: between compiled chunks, every
    `evaluate_every` epochs and after the last chunk.
    """
    seeds = tuple(int(s) for s in seeds)
    train_idx, test_idx = ds.split_indices(cfg.test_fraction, cfg.split_seed)
    train, test = _batch(ds, train_idx), _batch(ds, test_idx)
    normalizer = Normalizer.fit(train.obs, train.mask)
    model = GaussianPolicy(ds.act_dim, tuple(cfg.hidden_sizes))
    opt = optax.chain(optax.clip_by_global_norm(cfg.grad_clip), optax.adam(cfg.learning_rate))
    n_train = len(train_idx)
    bs = min(cfg.batch_size, n_train)
    steps_per_epoch = max(n_train // bs, 1)

    def init(key):
        params = model.init(key, jnp.zeros((1, ds.obs_dim)))
        return params, opt.init(params), key

    def loss(params, b):
        return -log_likelihood(model, params, normalizer, b) / jnp.maximum(jnp.sum(b.mask), 1)

    def epoch(carry, _):
        params, opt_state, key = carry
        key, sub = jax.random.split(key)
        order = jax.random.permutation(sub, n_train)[: steps_per_epoch * bs].reshape(steps_per_epoch, bs)

        def step(c, idx):
            p, o = c
            b = jax.tree.map(lambda x: x[idx], train)
            value, grad = jax.value_and_grad(loss)(p, b)
            updates, o = opt.update(grad, o, p)
            return (optax.apply_updates(p, updates), o), value

        (params, opt_state), values = jax.lax.scan(step, (params, opt_state), order)
        return (params, opt_state, key), values.mean()

    @jax.jit
    def chunk(carry):
        carry, losses = jax.vmap(lambda c: jax.lax.scan(epoch, c, None, length=cfg.eval_every))(carry)
        ll = jax.vmap(lambda p: log_likelihood(model, p, normalizer, test))(carry[0])
        return carry, losses, ll / jnp.maximum(jnp.sum(test.mask), 1)

    carry = jax.vmap(init)(jnp.stack([jax.random.PRNGKey(s) for s in seeds]))
    best_params, best_ll = carry[0], np.full(len(seeds), -np.inf)
    best_epoch, stale = np.zeros(len(seeds), int), np.zeros(len(seeds), int)
    t0, e = time.time(), 0
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=cfg.max_epochs, desc="BC", unit="epoch", dynamic_ncols=True)
    last_eval: dict = {}
    while e < cfg.max_epochs and not (cfg.patience is not None and np.all(stale >= cfg.patience)):
        carry, losses, ll = chunk(carry)
        e += cfg.eval_every
        ll = np.asarray(ll)
        better = ll > best_ll
        best_params = jax.tree.map(lambda new, old: jnp.where(better.reshape((-1,) + (1,) * (new.ndim - 1)), new, old),
                                   carry[0], best_params)
        best_ll = np.where(better, ll, best_ll)
        best_epoch = np.where(better, e, best_epoch)
        stale = np.where(better, 0, stale + cfg.eval_every)
        done = e >= cfg.max_epochs or (cfg.patience is not None and np.all(stale >= cfg.patience))
        if evaluate is not None and (done or e % (evaluate_every or cfg.eval_every) < cfg.eval_every):
            last_eval = evaluate(e, carry[0])
        if bar is not None:
            bar.update(cfg.eval_every)
            bar.set_postfix({"loss": float(np.mean(losses)), "heldout_ll": float(ll.mean()), **last_eval})
    if bar is not None:
        bar.close()
    return BCResult(cfg, seeds, best_params, normalizer, ds.act_dim, best_ll, best_epoch, e, time.time() - t0, test_idx)


def make_policy(result: BCResult):
    """(params of seed 0, init_carry, policy_fn) with policy_fn(params, carry, obs, key) -> (mean action, carry)."""
    model = GaussianPolicy(result.act_dim, tuple(result.cfg.hidden_sizes))

    def policy_fn(params, carry, obs, key):
        mean, _ = model.apply(params, result.normalizer(obs))
        return mean, carry

    return jax.tree.map(lambda x: x[0], result.params), None, policy_fn
