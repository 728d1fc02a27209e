"""The two levels of the option policy: pi_H(o_t | s_t, o_{t-1}) and pi_L(a_t | s_t, o_t).

Both are flax modules over (normalised) observations. The high level emits a K+1 by K table
of logits per state, one row per previous option plus the start symbol (index K), so one
network evaluation gives every transition the E-step needs; a softmax over the last axis
makes the normalisation constraint sum_o pi_H(o | s, o') = 1 hold exactly. The low level is
a diagonal Gaussian per option: a state-dependent mean and a per-option log-std.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
_LOG_2PI = float(np.log(2.0 * np.pi))


class Normalizer(NamedTuple):
    """Observation statistics over the valid steps of the training data: (s - mean) / std."""

    mean: Float[Array, "ds"]
    std: Float[Array, "ds"]

    @classmethod
    def fit(cls, obs: Float[Array, "N T ds"], mask: Bool[Array, "N T"], min_std: float = 1e-3) -> "Normalizer":
        valid = np.asarray(obs, np.float64)[np.asarray(mask, bool)]
        return cls(jnp.asarray(valid.mean(0), jnp.float32), jnp.asarray(np.maximum(valid.std(0), min_std), jnp.float32))

    def __call__(self, obs: Array) -> Array:
        return (obs - self.mean) / self.std


class MLP(nn.Module):
    hidden_sizes: Sequence[int]
    out_size: int
    out_scale: float = 1.0  # a small last layer keeps the initial policy near uniform / near zero

    @nn.compact
    def __call__(self, x):
        for size in self.hidden_sizes:
            x = nn.tanh(nn.Dense(size)(x))
        init = nn.initializers.variance_scaling(self.out_scale, "fan_in", "truncated_normal")
        return nn.Dense(self.out_size, kernel_init=init)(x)


class ChainPotentials(NamedTuple):
    """The option chain of one trajectory, in the form `inference` takes it."""

    log_init: Float[Array, "K"]
    log_trans: Float[Array, "T K K"]
    log_emit: Float[Array, "T K"]


class OptionPolicy(nn.Module):
    """pi_H and pi_L of SPFFO. `__call__(obs[..., ds])` returns the heads for every option.

    Returns (log_pi_h[..., K+1, K], mean[..., K, da], log_std[..., K, da]).
    The log-std is a head of the low-level network rather than a free vector: a free
    parameter moves at most about one learning rate per Adam step (3e-4, Table 3), too slow
    to sharpen pi_L from std 1 to the demonstrations' noise within a few thousand steps.
    `stay_bias` adds a prior for persistence to the logits of o_t = o_{t-1}: without
    termination variables, pi_H alone must express how long an option lasts, and a flat
    initial pi_H makes the first E-steps switch options every step.
    `log_std_min` is the floor of the log-std (Config.min_std raises it).
    """

    num_options: int
    act_dim: int
    hidden_sizes: Sequence[int] = (64, 64)
    stay_bias: float = 2.0
    log_std_min: float = LOG_STD_MIN

    @nn.compact
    def __call__(self, obs):
        k = self.num_options
        logits = MLP(self.hidden_sizes, (k + 1) * k, out_scale=0.01, name="high")(obs)
        logits = logits.reshape(obs.shape[:-1] + (k + 1, k))
        stay = jnp.concatenate([jnp.eye(k), jnp.zeros((1, k))]) * self.stay_bias
        log_pi_h = jax.nn.log_softmax(logits + stay, axis=-1)
        low = MLP(self.hidden_sizes, 2 * k * self.act_dim, name="low")(obs)
        mean, log_std = jnp.split(low.reshape(obs.shape[:-1] + (k, 2 * self.act_dim)), 2, axis=-1)
        return log_pi_h, mean, jnp.clip(log_std, self.log_std_min, LOG_STD_MAX)


def gaussian_log_prob(act: Float[Array, "... da"], mean: Float[Array, "... da"], log_std: Float[Array, "... da"]) -> Array:
    """Sum over action dimensions of log N(act; mean, exp(log_std)^2)."""
    z = (act - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * _LOG_2PI, axis=-1)


def beta_weighted_log_prob(act: Float[Array, "... da"], mean: Float[Array, "... da"], log_std: Float[Array, "... da"],
                           beta: float) -> Array:
    """Sum over action dimensions of sg(sigma^(2 beta)) log N(act; mean, sigma^2), sg = stop-gradient:
    a training objective for the mean and the std (the beta-NLL of Seitzer et al., ICLR 2022).

    Why: under the plain likelihood (beta = 0) a mean's squared error is weighted 1 / sigma^2,
    so where the mean is hard to fit (a sharp turn of a scripted expert) the std grows and
    takes the error, and the mean, the deterministic policy, stays wrong there. On the
    patrol_signal demos, where the expert turns at the junction with an x-velocity of -0.68
    or +0.68 m/s, BC given the true stage put its mean at -0.22 and +0.17 with sigma 0.24-0.26
    (0.02-0.05 on the straight path), and missed the side targets; with beta = 0.5, -0.51 and
    +0.29 (results/README.md). beta = 1 gives the mean the gradient of squared error; the std
    is still fitted by the likelihood.
    Its value is a weighted likelihood, not one: score held-out data with gaussian_log_prob.
    """
    weight = jax.lax.stop_gradient(jnp.exp(2.0 * beta * log_std))
    z = (act - mean) * jnp.exp(-log_std)
    return jnp.sum(weight * (-0.5 * z**2 - log_std - 0.5 * _LOG_2PI), axis=-1)


def chain_potentials(log_pi_h: Array, mean: Array, log_std: Array, act: Float[Array, "T da"]) -> ChainPotentials:
    """Gather the chain of one trajectory from the network heads evaluated on its states.

    log_init = log pi_H(. | s_0, start); log_trans[t] = log pi_H(. | s_t, o') for o' < K;
    log_emit[t, k] = log pi_L(a_t | s_t, k). Shapes: log_pi_h[T, K+1, K], mean and log_std [T, K, da].
    """
    num_options = log_pi_h.shape[-1]
    log_emit = gaussian_log_prob(act[:, None, :], mean, log_std)
    return ChainPotentials(log_pi_h[0, num_options], log_pi_h[:, :num_options], log_emit)
