"""Option-GAIL's discriminator over (s, a, o_{t-1}, o_t): its input, the reward it gives the
policy and its Adam update against expert tuples (option_gail.py's iteration calls them).

Labels follow the reference: policy tuples 1, expert tuples 0, so the logit d is large for
the policy's and D(x) = P(expert | x) = sigmoid(-d).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import optax
from jaxtyping import Array

from spffo_jax.baselines.option_ppo import Networks

if TYPE_CHECKING:  # annotations only: option_gail.py imports this module
    from spffo_jax.baselines.option_gail import Config


def disc_input(obs_n, act, prev, option, num_options: int) -> Array:
    """[..., ds + da + (K+1) + K]: normalised state, action, onehot(o_{t-1}), onehot(o_t)."""
    return jnp.concatenate([obs_n, act, jax.nn.one_hot(prev, num_options + 1), jax.nn.one_hot(option, num_options)],
                           axis=-1)


def gail_reward(nets: Networks, disc_params, x: Array) -> Array:
    """r = -log sigmoid(d) = -log(1 - D(x)), D = P(expert | x): the reference's reward [...]."""
    return -jax.nn.log_sigmoid(nets.disc.apply(disc_params, x)[..., 0])


def expert_probability(nets: Networks, disc_params, x: Array) -> Array:
    """D(x) = P(expert | s, a, o_{t-1}, o_t) = sigmoid(-d) [...]."""
    return jax.nn.sigmoid(-nets.disc.apply(disc_params, x)[..., 0])


def disc_update(cfg: Config, nets: Networks, opt, disc_params, opt_state, policy_x: Array, expert_x: Array, key):
    """`disc_passes` passes over policy_x [n, F] in minibatches, each joined by as many expert
    tuples drawn from expert_x [M, F]; `disc_steps_per_batch` Adam steps per minibatch.
    Returns (params, opt_state, mean loss)."""
    bs = cfg.batch_size
    num_batches = policy_x.shape[0] // bs
    labels = jnp.concatenate([jnp.ones(bs), jnp.zeros(bs)])  # policy 1, expert 0 (the reference's)

    def loss_fn(p, x):
        return jnp.mean(optax.sigmoid_binary_cross_entropy(nets.disc.apply(p, x)[:, 0], labels))

    def _minibatch(c, idx):
        x = jnp.concatenate([policy_x[idx[0]], expert_x[idx[1]]])

        def _adam_step(c, _):
            p, o = c
            loss, grad = jax.value_and_grad(loss_fn)(p, x)
            updates, o = opt.update(grad, o, p)
            return (optax.apply_updates(p, updates), o), loss

        c, losses = jax.lax.scan(_adam_step, c, None, length=cfg.disc_steps_per_batch)
        return c, losses.mean()

    def _pass(c, pass_key):
        k_perm, k_exp = jax.random.split(pass_key)
        order = jax.random.permutation(k_perm, policy_x.shape[0])[: num_batches * bs].reshape(num_batches, bs)
        experts = jax.random.randint(k_exp, (num_batches, bs), 0, expert_x.shape[0])
        return jax.lax.scan(_minibatch, c, jnp.stack([order, experts], axis=1))

    (disc_params, opt_state), losses = jax.lax.scan(_pass, (disc_params, opt_state),
                                                    jax.random.split(key, cfg.disc_passes))
    return disc_params, opt_state, losses.mean()
