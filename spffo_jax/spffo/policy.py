"""Using a fitted SPFFO model: option posteriors, segmentations, and the hierarchical policy.

`posterior`, `log_likelihood` and `segment` run the exact inference of inference/chain.py on the
option chain the fitted heads give each trajectory; `make_policy` turns the heads into a
policy for jitted, vmapped rollouts (envs.rollout): an option from pi_H, then an action
from pi_L. `choose_option` is shared with the other option learners (PFFO, Option-GAIL).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from spffo_jax import inference
from spffo_jax.data import Demonstrations
from spffo_jax.spffo.models import ChainPotentials
from spffo_jax.spffo.objective import heads, make_batch, potentials
from spffo_jax.training.result import FitResult


def _chains(result: FitResult, ds: Demonstrations, index: int) -> tuple[ChainPotentials, Array]:
    if ds.obs_dim != result.obs_dim or ds.act_dim != result.act_dim:
        raise ValueError(
            f"dataset has obs_dim={ds.obs_dim}, act_dim={ds.act_dim}; the model was fitted with "
            f"obs_dim={result.obs_dim}, act_dim={result.act_dim}"
        )
    batch = make_batch(ds, np.arange(ds.num_trajectories))
    return _potentials_jit(result.cfg, result.member(index), result.normalizer, batch), batch.mask


# Jitted once at import, so repeated calls on the same shapes reuse the compiled program.
_potentials_jit = jax.jit(potentials, static_argnums=0)
_posterior_batch = jax.jit(jax.vmap(inference.forward_backward))
_log_likelihood_batch = jax.jit(jax.vmap(inference.log_likelihood))
_viterbi_batch = jax.jit(jax.vmap(inference.viterbi))


def posterior(result: FitResult, ds: Demonstrations, index: int = 0) -> Float[Array, "N T K"]:
    """log p(o_t | tau) for every trajectory of `ds` under seed `index`'s model (-inf on padding)."""
    chain, mask = _chains(result, ds, index)
    return _posterior_batch(*chain, mask).log_gamma


def log_likelihood(result: FitResult, ds: Demonstrations, index: int = 0) -> Float[Array, "N"]:
    """log p(a_{0:L-1} | s) of every trajectory of `ds`."""
    chain, mask = _chains(result, ds, index)
    return _log_likelihood_batch(*chain, mask)


def segment(result: FitResult, ds: Demonstrations, index: int = 0) -> Int[Array, "N T"]:
    """The most probable option path of every trajectory (Viterbi); -1 on padding."""
    chain, mask = _chains(result, ds, index)
    return _viterbi_batch(*chain, mask)


class PolicyCarry(NamedTuple):
    """What the hierarchical policy carries from one step to the next."""

    option: Int[Array, ""]  # o_{t-1}; K (the start symbol) before the first step
    log_belief: Float[Array, "K1"]  # log P(o_{t-1} | s_{0:t-1}) under pi_H; one-hot on K at the start


def initial_carry(num_options: int) -> PolicyCarry:
    """The carry before the first step: o_{-1} = K, the start symbol, with certainty."""
    return PolicyCarry(jnp.asarray(num_options, jnp.int32),
                       jnp.full(num_options + 1, -jnp.inf).at[num_options].set(0.0))


def choose_option(log_trans: Float[Array, "K1 K"], carry: PolicyCarry, key: Array, sample: bool):
    """o_t for acting, and the next carry, from the option chain's transitions at s_t.

    log_trans[o', o] = log P(o_t = o | s_t, o_{t-1} = o'), row K the start symbol.
    sample=True draws o_t from the row of the option actually taken. sample=False takes the
    most likely option, argmax_o P(o_t = o | s_{0:t}): the option chain filtered forward
    (b_t = b_{t-1} P_t, no action evidence: the policy's own actions carry none). Greedy
    chaining, argmax of the row of the previous argmax, is not that: with stay-biased
    transitions it never leaves its first option unless one state alone makes a switch more
    likely than staying (on the biped it fell within 60 steps, the filter walked; see
    results/biped.md).
    """
    log_b = jax.nn.logsumexp(carry.log_belief[:, None] + log_trans, axis=0)
    log_b = log_b - jax.nn.logsumexp(log_b)
    option = jax.random.categorical(key, log_trans[carry.option]) if sample else jnp.argmax(log_b)
    return option.astype(jnp.int32), PolicyCarry(option.astype(jnp.int32), jnp.append(log_b, -jnp.inf))


def make_policy(result: FitResult, index: int = 0, sample_option: bool = True, sample_action: bool = False,
                marginal: bool = False):
    """A hierarchical policy for jitted, vmapped rollouts.

    Returns (params, init_carry(), policy_fn) with
        policy_fn(params, carry, obs[ds], key) -> (action[da], carry):
    o_t ~ pi_H(. | s_t, o_{t-1}) (with sample_option=False, the most likely option under the
    filtered option chain: choose_option), then the mean of pi_L(. | s_t, o_t) (a sample when
    sample_action=True).

    marginal=True (with sample_option=False) acts with the mean of the option-marginal action
    distribution, sum_o P(o_t = o | s_{0:t}) mean_o(s_t), the belief of choose_option: the
    same model, read without committing to one option. Each pi_L head is fitted only where
    the posterior gives it weight, so near a switch, where the belief is split, the argmax
    head acts on states it has little data for; the marginal blends the two there (on the
    biped it walked where the argmax fell: results/biped.md).
    """
    if marginal and sample_option:
        raise ValueError("marginal=True averages over the option belief; it needs sample_option=False")
    cfg, normalizer = result.cfg, result.normalizer
    params = None if result.params is None else result.member(index)

    def init_carry() -> PolicyCarry:
        return initial_carry(cfg.num_options)

    def policy_fn(params, carry: PolicyCarry, obs, key):
        option_key, action_key = jax.random.split(key)
        log_pi_h, mean, log_std = heads(cfg, result.act_dim, params, normalizer, obs)
        option, carry = choose_option(log_pi_h, carry, option_key, sample_option)
        if marginal:
            belief = jnp.exp(carry.log_belief[: cfg.num_options])
            action = belief @ mean
        else:
            action = mean[option]
        if sample_action:
            action = action + jnp.exp(log_std[option]) * jax.random.normal(action_key, action.shape)
        return action, carry

    return params, init_carry, policy_fn
