"""PFFO: options *with* termination variables, fitted by EM (Daniel et al. 2016; the
probabilistic framework analysed by Zhang & Paschalidis 2021).

Latent per step: the option o_t in {0..K-1} and the termination b_t in {0, 1}.

    b_t ~ pi_B(b_t | s_t, o_{t-1})                          (b_0 = 1: the first option is chosen)
    o_t ~ pi_H(o_t | s_t)         if b_t = 1,   o_t = o_{t-1}   if b_t = 0
    a_t ~ pi_L(a_t | s_t, o_t)

The pair z_t = (o_t, b_t), index z = b K + o, is a Markov chain with 2K states whose
transition depends on s_t and on o_{t-1} only:

    log T_t[(i, b'), (j, 0)] = log(1 - beta_i(s_t)) + log [j = i]
    log T_t[(i, b'), (j, 1)] = log beta_i(s_t) + log pi_H(j | s_t)
    log e_t[(j, b)]          = log pi_L(a_t | s_t, j)

so the E-step is the core library's forward-backward on that chain (tests/test_pffo.py
checks it against brute-force enumeration of every (o, b) sequence), and the M-step
ascends the expected complete-data log-likelihood
Q = sum_t E[log e_t] + sum_t E[log T_t] + E[log init] with the posteriors held fixed,
by Adam (as SPFFO, Table 3's settings), with held-out early stopping and seeds vmapped.
SPFFO differs exactly here: it drops b_t and lets pi_H(o_t | s_t, o_{t-1}) carry the whole
transition.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from spffo_jax import inference, spffo
from spffo_jax.baselines import _fit
from spffo_jax.data import DemoBatch, Demonstrations
from spffo_jax.training import split as splits
from spffo_jax.training.result import FitResult
from spffo_jax.spffo.models import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    MLP,
    ChainPotentials,
    Normalizer,
    beta_weighted_log_prob,
    gaussian_log_prob,
)


@dataclasses.dataclass(frozen=True)
class Config(_fit.WeightedNLLConfig):
    """The shared training fields and ``nll_beta`` (weighing Q's pi_L term only: the E-step and
    the held-out score stay exact, as SPFFO's Config.nll_beta)."""

    num_options: int = 4
    continue_bias: float = 2.0  # prior logit against terminating, the analogue of SPFFO's stay_bias
    parallel_inference: bool | None = None  # None: inference.choose_smoother's pick for 2K states and T


class OptionsWithTermination(nn.Module):
    """(log pi_H[..., K], log beta and log(1 - beta) [..., K] per previous option, mean, log_std [..., K, da])."""

    num_options: int
    act_dim: int
    hidden_sizes: Sequence[int] = (64, 64)
    continue_bias: float = 2.0

    @nn.compact
    def __call__(self, obs):
        k = self.num_options
        log_pi_h = jax.nn.log_softmax(MLP(self.hidden_sizes, k, out_scale=0.01, name="high")(obs), axis=-1)
        term_logit = MLP(self.hidden_sizes, k, out_scale=0.01, name="termination")(obs) - self.continue_bias
        low = MLP(self.hidden_sizes, 2 * k * self.act_dim, name="low")(obs)
        mean, log_std = jnp.split(low.reshape(obs.shape[:-1] + (k, 2 * self.act_dim)), 2, axis=-1)
        return (log_pi_h, jax.nn.log_sigmoid(term_logit), jax.nn.log_sigmoid(-term_logit), mean,
                jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX))


def joint_chain(log_pi_h, log_beta, log_cont, log_emit_o) -> ChainPotentials:
    """The (o, b) chain of one trajectory. Inputs [T, K] (log_emit_o[t, j] = log pi_L(a_t | s_t, j)).

    Returns ChainPotentials with 2K states (z = b K + o): log_init[2K], log_trans[T, 2K, 2K], log_emit[T, 2K].
    """
    num_steps, k = log_emit_o.shape
    neg = jnp.full((num_steps, k, k), -jnp.inf, log_emit_o.dtype)
    stay = jnp.where(jnp.eye(k, dtype=bool)[None], log_cont[:, :, None], neg)  # [T, i, j]: j = i, b = 0
    switch = log_beta[:, :, None] + log_pi_h[:, None, :]  # [T, i, j]: b = 1
    from_i = jnp.concatenate([stay, switch], axis=-1)  # [T, i, 2K]
    log_trans = jnp.concatenate([from_i, from_i], axis=1)  # rows (i, b') for b' = 0, 1: same
    log_init = jnp.concatenate([jnp.full((k,), -jnp.inf, log_emit_o.dtype), log_pi_h[0]])
    return ChainPotentials(log_init, log_trans, jnp.concatenate([log_emit_o, log_emit_o], axis=-1))




def _model(cfg: Config, act_dim: int) -> OptionsWithTermination:
    return OptionsWithTermination(cfg.num_options, act_dim, tuple(cfg.hidden_sizes), cfg.continue_bias)


def chains(cfg: Config, params, normalizer: Normalizer, batch: DemoBatch, nll_beta: float = 0.0) -> ChainPotentials:
    """The joint chains of a batch (leading batch axis on every field); with `nll_beta` > 0 their
    emissions are the beta-weighted log-densities (models.beta_weighted_log_prob), which Q weighs
    in the M-step, instead of the exact ones."""
    return _chains_of(_heads(cfg, params, normalizer, batch), batch.act, nll_beta)


def _heads(cfg: Config, params, normalizer: Normalizer, batch: DemoBatch):
    return _model(cfg, batch.act.shape[-1]).apply(params, normalizer(batch.obs))


def _chains_of(heads, act, nll_beta: float = 0.0) -> ChainPotentials:
    log_pi_h, log_beta, log_cont, mean, log_std = heads
    act = act[..., None, :]
    if nll_beta:
        log_emit = beta_weighted_log_prob(act, mean, log_std, nll_beta)
    else:
        log_emit = gaussian_log_prob(act, mean, log_std)
    return jax.vmap(joint_chain)(log_pi_h, log_beta, log_cont, log_emit)


def _smoother(cfg: Config, horizon: int):
    """The E-step over the 2K states of the (option, termination) chain: as configured, or
    inference.choose_smoother's pick."""
    if cfg.parallel_inference is None:
        return inference.choose_smoother(2 * cfg.num_options, horizon)
    return inference.forward_backward_parallel if cfg.parallel_inference else inference.forward_backward


def _safe_mul(p, log_x):
    """p * log_x with 0 where p = 0 (impossible transitions are -inf and carry no mass)."""
    return jnp.where(p > 0, p * jnp.where(jnp.isfinite(log_x), log_x, 0.0), 0.0)


def expected_log_likelihood(chain: ChainPotentials, post: inference.Posterior) -> jax.Array:
    """Q of one trajectory (fields without a batch axis), the posterior held fixed."""
    gamma, xi = jnp.exp(post.log_gamma), jnp.exp(post.log_xi)
    return (jnp.sum(_safe_mul(gamma, chain.log_emit)) + jnp.sum(_safe_mul(xi, chain.log_trans))
            + jnp.sum(_safe_mul(gamma[0], chain.log_init)))


def option_marginals(post: inference.Posterior, num_options: int) -> jax.Array:
    """log p(o_t | tau) [..., T, K] from the joint posterior over (o, b)."""
    g = post.log_gamma
    return jnp.logaddexp(g[..., :num_options], g[..., num_options:])


def fit(ds: Demonstrations, cfg: Config = Config(), seeds: Sequence[int] = (0,), evaluate=None,
        evaluate_every: int | None = None, progress: bool = False, **run) -> FitResult:
    """EM for every seed at once (seeds vmapped), early stopping on the validation likelihood."""
    seeds = tuple(int(s) for s in seeds)
    split = splits.of(ds, cfg)
    train = ds.subset(split.train).to_jax()
    normalizer = Normalizer.fit(train.obs, train.mask)
    model = _model(cfg, ds.act_dim)

    def loss(params, b, key):
        heads = _heads(cfg, params, normalizer, b)  # once: the E-step's chain and Q's share them
        chain = _chains_of(heads, b.act)
        smoother = jax.vmap(_smoother(cfg, b.mask.shape[-1]))
        post = smoother(*jax.tree.map(jax.lax.stop_gradient, chain), b.mask)  # E-step, no gradient
        if cfg.nll_beta:  # Q weighs the beta-weighted emissions; the E-step above used the exact ones
            chain = _chains_of(heads, b.act, cfg.nll_beta)
        q = jax.vmap(expected_log_likelihood)(chain, post)
        return -jnp.sum(q) / jnp.maximum(jnp.sum(b.mask), 1)

    def per_step(params, batch):
        chain = chains(cfg, params, normalizer, batch)
        ll = jax.vmap(inference.log_likelihood)(chain.log_init, chain.log_trans, chain.log_emit, batch.mask)
        return jnp.sum(ll) / jnp.maximum(jnp.sum(batch.mask), 1)

    return _fit.fit("pffo", cfg, ds, seeds, train, lambda key: model.init(key, jnp.zeros((1, ds.obs_dim))), loss,
                    per_step, normalizer, split, desc="PFFO EM", evaluate=evaluate, evaluate_every=evaluate_every,
                    progress=progress, **run)


def segment(result: FitResult, ds: Demonstrations, index: int = 0) -> jax.Array:
    """Most probable option path [N, T] (Viterbi over (o, b), then o); -1 on padding."""
    params = jax.tree.map(lambda x: x[index], result.params)
    batch = ds.to_jax()
    chain = chains(result.cfg, params, result.normalizer, batch)
    z = jax.vmap(inference.viterbi)(chain.log_init, chain.log_trans, chain.log_emit, batch.mask)
    return jnp.where(z >= 0, z % result.cfg.num_options, -1)


def option_transitions(log_pi_h, log_beta, log_cont):
    """log P(o_t | s_t, o_{t-1}) [K+1, K] with b_t summed out; row K: the first step (b_0 = 1)."""
    k = log_pi_h.shape[-1]
    stay = jnp.where(jnp.eye(k, dtype=bool), log_cont[:, None], -jnp.inf)
    rows = jnp.logaddexp(stay, log_beta[:, None] + log_pi_h[None, :])
    return jnp.concatenate([rows, log_pi_h[None]], axis=0)


def make_policy(result: FitResult, sample: bool = True):
    """(params of seed 0, init_carry, policy_fn): o_t ~ P(o_t | s_t, o_{t-1}) (b_t ~ pi_B, then
    o_t ~ pi_H if b_t = 1), or with sample=False the most likely option under the filtered
    chain (spffo.choose_option, as SPFFO), then the mean action of pi_L(. | s_t, o_t)."""
    model = _model(result.cfg, result.act_dim)

    def init_carry():
        return spffo.initial_carry(result.cfg.num_options)

    def policy_fn(params, carry, obs, key):
        log_pi_h, log_beta, log_cont, mean, _ = model.apply(params, result.normalizer(obs))
        option, carry = spffo.choose_option(option_transitions(log_pi_h, log_beta, log_cont), carry, key, sample)
        return mean[option], carry

    return None if result.params is None else jax.tree.map(lambda x: x[0], result.params), init_carry, policy_fn
