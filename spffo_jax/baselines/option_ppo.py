"""Option-PPO, the reinforcement-learning half of Option-GAIL (option_gail.py): the running
observation statistics, the rollout of the option policy in vectorised MJX envs, GAE of both
levels, and the clipped update of pi_H, pi_L and the option critic. The module docstring of
option_gail.py describes the algorithm and where it follows or departs from the reference;
here are its steps 1, 5 and 6. `cfg` is an option_gail.Config throughout.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float

from spffo_jax.spffo.models import MLP, Normalizer, gaussian_log_prob

if TYPE_CHECKING:
    from spffo_jax.baselines.option_gail import Config

OBS_CLIP = 5.0  # the reference StateFilter's clamp
MIN_STD = 1e-3  # models.Normalizer's
MAX_LOG_RATIO = 15.0  # model/option_ppo.py: (logp - old).clamp_max(15)
_HALF_LOG_2PIE = 0.5 * (1.0 + float(np.log(2.0 * np.pi)))

# --------------------------------------------------------------------------- observation statistics


class RunningStats(NamedTuple):
    """Running observation statistics; calling it normalises: clip((s - mean) / std, -5, 5).

    A drop-in for models.Normalizer wherever one is called (spffo.potentials).
    """

    mean: Float[Array, "ds"]
    var: Float[Array, "ds"]
    count: Float[Array, ""]

    @classmethod
    def from_normalizer(cls, normalizer: Normalizer, count) -> RunningStats:
        return cls(normalizer.mean, normalizer.std**2, jnp.asarray(count, jnp.float32))

    def update(self, obs: Float[Array, "n ds"]) -> RunningStats:
        """Merge the batch's moments (Chan et al.'s parallel update): exact for any split."""
        n = jnp.asarray(obs.shape[0], jnp.float32)
        b_mean, b_var = jnp.mean(obs, 0), jnp.var(obs, 0)
        total = self.count + n
        delta = b_mean - self.mean
        mean = self.mean + delta * n / total
        var = (self.var * self.count + b_var * n + delta**2 * self.count * n / total) / total
        return RunningStats(mean, var, total)

    def __call__(self, obs: Array) -> Array:
        std = jnp.maximum(jnp.sqrt(self.var), MIN_STD)
        return jnp.clip((obs - self.mean) / std, -OBS_CLIP, OBS_CLIP)


# --------------------------------------------------------------------------- networks


class Networks(NamedTuple):
    policy: Any  # models.OptionPolicy: (log_pi_h[..., K+1, K], mean, log_std[..., K, da])
    critic: MLP  # V(s, .) [..., K]
    disc: MLP  # logit of "policy sample" [..., 1]
    num_options: int


def _row(table: Array, index: Array) -> Array:
    """table[..., index, :] per batch element: [..., n, m] and int [...] -> [..., m]."""
    return jnp.take_along_axis(table, index[..., None, None], axis=-2)[..., 0, :]


def _entry(vector: Array, index: Array) -> Array:
    """vector[..., index] per batch element: [..., n] and int [...] -> [...]."""
    return jnp.take_along_axis(vector, index[..., None], axis=-1)[..., 0]


# --------------------------------------------------------------------------- rollout


class Transition(NamedTuple):
    """One step of every env (a leading [T, E] after the scan)."""

    obs: Array  # raw s_t [ds], for the running statistics
    obs_n: Array  # normalised s_t, what the networks saw
    prev: Array  # o_{t-1} (K after a reset)
    option: Array  # o_t
    action: Array  # a_t [da], the sampled (unclipped) action
    log_p_hi: Array  # log pi_H(o_t | s_t, o_{t-1}) at sampling time
    log_p_lo: Array  # log pi_L(a_t | s_t, o_t) at sampling time
    done: Array  # the episode ended at this step (termination or time limit)
    env_reward: Array  # the task's reward, for reporting only
    episode_return: Array  # the finished episode's task return where done, else 0


class EnvCarry(NamedTuple):
    """Per-env state between steps and iterations (leading [E])."""

    env_state: Any  # brax State
    prev: Array  # o_{t-1}
    steps: Array  # steps into the current episode
    ret: Array  # task return so far


def _act(nets: Networks, policy_params, obs_n, prev, key):
    """(o_t, a_t, log pi_H(o_t | .), log pi_L(a_t | .)) for one env."""
    k_o, k_a = jax.random.split(key)
    log_pi_h, mean, log_std = nets.policy.apply(policy_params, obs_n)
    logits = log_pi_h[prev]
    option = jax.random.categorical(k_o, logits)
    mu, ls = mean[option], log_std[option]
    action = mu + jnp.exp(ls) * jax.random.normal(k_a, mu.shape)
    return option, action, logits[option], gaussian_log_prob(action, mu, ls)


def _where(flag, new, old):
    """Per-env select over a pytree whose leaves lead with the env axis."""
    return jax.tree.map(lambda n, o: jnp.where(flag.reshape(flag.shape + (1,) * (n.ndim - 1)), n, o), new, old)


def rollout(env, nets: Networks, cfg: Config, episode_length: int, policy_params, obs_rms: RunningStats,
            carry: EnvCarry, key) -> tuple[EnvCarry, Transition]:
    """rollout_length steps of num_envs envs; an env whose episode ends restarts inside the scan."""
    k_reset, k_steps = jax.random.split(key)
    fresh = jax.vmap(env.reset)(jax.random.split(k_reset, cfg.num_envs))
    act = jax.vmap(lambda o, p, k: _act(nets, policy_params, o, p, k))

    def _step(c: EnvCarry, step_key):
        obs_n = obs_rms(c.env_state.obs)
        option, action, lp_hi, lp_lo = act(obs_n, c.prev, jax.random.split(step_key, cfg.num_envs))
        nxt = jax.vmap(env.step)(c.env_state, action)
        steps, ret = c.steps + 1, c.ret + nxt.reward
        done = (nxt.done > 0) | (steps >= episode_length)
        out = Transition(c.env_state.obs, obs_n, c.prev, option, action, lp_hi, lp_lo, done, nxt.reward,
                         jnp.where(done, ret, 0.0))
        new = EnvCarry(_where(done, fresh, nxt), jnp.where(done, nets.num_options, option).astype(jnp.int32),
                       jnp.where(done, 0, steps), jnp.where(done, 0.0, ret))
        return new, out

    return jax.lax.scan(_step, carry, jax.random.split(k_steps, cfg.rollout_length))


# --------------------------------------------------------------------------- advantages


def gae(reward, done, v_hi, v_lo, bootstrap, gamma: float, lam: float):
    """GAE of both levels and the discounted returns, [T, E] each; an episode end has value 0.

    bootstrap [E] is v_H at the state after the last step (the value of both levels there).
    """
    cont = 1.0 - done.astype(reward.dtype)
    next_hi = jnp.concatenate([v_hi[1:], bootstrap[None]])
    next_lo = jnp.concatenate([v_lo[1:], bootstrap[None]])
    delta_hi = reward + gamma * cont * next_hi - v_hi
    delta_lo = reward + gamma * cont * next_lo - v_lo

    def _step(carry, xs):
        adv_hi, adv_lo, ret = carry
        d_hi, d_lo, r, c = xs
        adv_hi = d_hi + gamma * lam * c * adv_hi
        adv_lo = d_lo + gamma * lam * c * adv_lo
        ret = r + gamma * c * ret
        return (adv_hi, adv_lo, ret), (adv_hi, adv_lo, ret)

    zero = jnp.zeros_like(bootstrap)
    _, out = jax.lax.scan(_step, (zero, zero, bootstrap), (delta_hi, delta_lo, reward, cont), reverse=True)
    return out


# --------------------------------------------------------------------------- optimiser


def adam(lr: float, weight_decay: float, eps: float = 1e-8) -> optax.GradientTransformation:
    """torch's Adam(weight_decay=wd): the L2 term enters the gradient before the moments."""
    return optax.chain(optax.add_decayed_weights(weight_decay), optax.adam(lr, eps=eps))


# --------------------------------------------------------------------------- option-PPO update


class PPOBatch(NamedTuple):
    """Flattened samples [n, ...] with what the update holds fixed."""

    obs_n: Array
    prev: Array
    option: Array
    action: Array
    log_p_hi: Array
    log_p_lo: Array
    pi_h: Array  # pi_H(. | s_t, o_{t-1}) [K] at sampling time, weights of v_H
    v_hi: Array
    v_lo: Array
    adv_hi: Array
    adv_lo: Array
    returns: Array


def ppo_batch(cfg: Config, nets: Networks, params, traj: Transition, envs: EnvCarry, reward) -> PPOBatch:
    """Values, advantages and returns of a rollout [T, E] under the pre-update params, flattened.

    v_H(s_t, o_{t-1}) = sum_o pi_H(o | s_t, o_{t-1}) V(s_t, o) and v_L = V(s_t, o_t); after the
    last step, v_H of the carried state (its o_{t-1}) bootstraps both levels.
    """
    policy = lambda obs_n: nets.policy.apply(params["policy"], obs_n)[0]
    pi_h = jnp.exp(_row(policy(traj.obs_n), traj.prev))  # [T, E, K]
    v = nets.critic.apply(params["critic"], traj.obs_n)
    v_hi, v_lo = jnp.sum(v * pi_h, -1), _entry(v, traj.option)
    last_obs_n = params["obs_rms"](envs.env_state.obs)
    last_pi_h = jnp.exp(_row(policy(last_obs_n), envs.prev))
    bootstrap = jnp.sum(nets.critic.apply(params["critic"], last_obs_n) * last_pi_h, -1)
    adv_hi, adv_lo, returns = gae(reward, traj.done, v_hi, v_lo, bootstrap, cfg.gamma, cfg.gae_lambda)
    fields = (traj.obs_n, traj.prev, traj.option, traj.action, traj.log_p_hi, traj.log_p_lo, pi_h, v_hi, v_lo,
              adv_hi, adv_lo, returns)
    return PPOBatch(*(x.reshape((-1,) + x.shape[2:]) for x in fields))


def _surrogate(log_p, log_p_old, adv, clip_eps):
    """The clipped PPO objective (negated), advantages normalised over the minibatch."""
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    ratio = jnp.exp(jnp.minimum(log_p - log_p_old, MAX_LOG_RATIO))
    return -jnp.mean(jnp.minimum(adv * ratio, adv * jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps)))


def _value_loss(v, v_old, returns, clip_eps):
    v_clip = v_old + jnp.clip(v - v_old, -clip_eps, clip_eps)
    return jnp.mean(jnp.maximum((v - returns) ** 2, (v_clip - returns) ** 2))


def ppo_loss(cfg: Config, nets: Networks, params, b: PPOBatch):
    """L_H + L_L of one minibatch (module docstring) and its parts."""
    log_pi_h, mean, log_std = nets.policy.apply(params["policy"], b.obs_n)
    rows = _row(log_pi_h, b.prev)  # log pi_H(. | s, o_{t-1}) [B, K]
    log_p_hi = _entry(rows, b.option)
    option_entropy = -jnp.sum(jnp.exp(rows) * rows, -1)
    mu, ls = _row(mean, b.option), _row(log_std, b.option)
    log_p_lo = gaussian_log_prob(b.action, mu, ls)
    action_entropy = jnp.sum(ls + _HALF_LOG_2PIE, -1)
    v = nets.critic.apply(params["critic"], b.obs_n)  # V(s, .) [B, K]
    v_hi, v_lo = jnp.sum(v * b.pi_h, -1), _entry(v, b.option)
    high = (_surrogate(log_p_hi, b.log_p_hi, b.adv_hi, cfg.clip_eps)
            + cfg.value_coef * _value_loss(v_hi, b.v_hi, b.returns, cfg.clip_eps)
            - cfg.option_entropy * option_entropy.mean())
    low = (_surrogate(log_p_lo, b.log_p_lo, b.adv_lo, cfg.clip_eps)
           + cfg.value_coef * _value_loss(v_lo, b.v_lo, b.returns, cfg.clip_eps)
           - cfg.action_entropy * action_entropy.mean())
    return high + low, {"ppo_high": high, "ppo_low": low, "option_entropy": option_entropy.mean(),
                        "action_log_std": ls.mean()}


def ppo_update(cfg: Config, nets: Networks, params, batch: PPOBatch, key):
    """`ppo_epochs` epochs of minibatches; a fresh Adam each update, as the reference's.
    params: {"policy", "critic"}. Returns (params, mean metrics)."""
    opt = adam(cfg.learning_rate, cfg.weight_decay, cfg.adam_eps)
    n = batch.obs_n.shape[0]
    num_batches = n // cfg.batch_size

    def _minibatch(c, idx):
        p, o = c
        grad, aux = jax.grad(lambda q: ppo_loss(cfg, nets, q, jax.tree.map(lambda x: x[idx], batch)), has_aux=True)(p)
        updates, o = opt.update(grad, o, p)
        return (optax.apply_updates(p, updates), o), aux

    def _epoch(c, epoch_key):
        order = jax.random.permutation(epoch_key, n)[: num_batches * cfg.batch_size]
        return jax.lax.scan(_minibatch, c, order.reshape(num_batches, cfg.batch_size))

    (params, _), aux = jax.lax.scan(_epoch, (params, opt.init(params)), jax.random.split(key, cfg.ppo_epochs))
    return params, jax.tree.map(jnp.mean, aux)
