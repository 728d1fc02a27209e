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
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from spffo_jax.baselines import _fit
from spffo_jax.data import DemoBatch, Demonstrations
from spffo_jax.training import split as splits
from spffo_jax.training.result import FitResult
from spffo_jax.spffo.models import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    MLP,
    Normalizer,
    beta_weighted_log_prob,
    gaussian_log_prob,
)


@dataclasses.dataclass(frozen=True)
class Config(_fit.WeightedNLLConfig):
    """The shared training fields (policy (64, 64), Table 3's optimiser) and ``nll_beta``."""


class GaussianPolicy(nn.Module):
    act_dim: int
    hidden_sizes: Sequence[int] = (64, 64)

    @nn.compact
    def __call__(self, obs):
        out = MLP(self.hidden_sizes, 2 * self.act_dim, name="low")(obs)
        mean, log_std = jnp.split(out, 2, axis=-1)
        return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


def log_likelihood(model: GaussianPolicy, params, normalizer: Normalizer, batch: DemoBatch) -> jax.Array:
    """Sum of log pi(a_t | s_t) over the valid steps of the batch."""
    mean, log_std = model.apply(params, normalizer(batch.obs))
    return jnp.sum(jnp.where(batch.mask, gaussian_log_prob(batch.act, mean, log_std), 0.0))


def log_likelihood_per_step(model: GaussianPolicy, params, normalizer: Normalizer, batch: DemoBatch) -> jax.Array:
    """log pi(a_t | s_t) per valid step of the batch: the held-out and test log-likelihood."""
    return log_likelihood(model, params, normalizer, batch) / jnp.maximum(jnp.sum(batch.mask), 1)


def fit(ds: Demonstrations, cfg: Config = Config(), seeds: Sequence[int] = (0,), **run) -> FitResult:
    """Fit BC for every seed (and restart) at once, early stopping on the validation likelihood.

    `run`: the host loop's options (out_dir, resume, evaluate, evaluate_every, progress,
    callback; loop.run).
    """
    seeds = tuple(int(s) for s in seeds)
    split = splits.of(ds, cfg)
    train = ds.subset(split.train).to_jax()
    normalizer = Normalizer.fit(train.obs, train.mask)
    model = GaussianPolicy(ds.act_dim, tuple(cfg.hidden_sizes))

    def loss(params, b, key):  # nll_beta = 0: the log-likelihood, value and gradient
        mean, log_std = model.apply(params, normalizer(b.obs))
        weighted = beta_weighted_log_prob(b.act, mean, log_std, cfg.nll_beta)
        return -jnp.sum(jnp.where(b.mask, weighted, 0.0)) / jnp.maximum(jnp.sum(b.mask), 1)

    return _fit.fit("bc", cfg, ds, seeds, train, lambda key: model.init(key, jnp.zeros((1, ds.obs_dim))), loss,
                    lambda params, batch: log_likelihood_per_step(model, params, normalizer, batch), normalizer,
                    split, desc="BC", **run)


def make_policy(result: FitResult):
    """(params of seed 0, init_carry, policy_fn) with policy_fn(params, carry, obs, key) -> (mean action, carry)."""
    model = GaussianPolicy(result.act_dim, tuple(result.cfg.hidden_sizes))

    def policy_fn(params, carry, obs, key):
        mean, _ = model.apply(params, result.normalizer(obs))
        return mean, carry

    return None if result.params is None else jax.tree.map(lambda x: x[0], result.params), None, policy_fn
