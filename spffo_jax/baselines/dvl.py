"""DVL / ReCOIL: dual-RL imitation from expert plus arbitrary suboptimal data.

Sikchi, Zheng, Zhang, Niekum, "Dual RL: Unification and new methods for reinforcement and
imitation learning", ICLR 2024. ReCOIL ("relaxed coverage for off-policy imitation") is
their imitation method for expert data d^E plus suboptimal data d^S. It matches mixtures,
min_pi D_f(beta d^pi + (1-beta) d^S || beta d^E + (1-beta) d^S), whose minimiser is still
d^pi = d^E but whose Lagrangian dual needs samples of d^E and d^S only (no discriminator):

    max_pi min_Q  beta (1-gamma) E_{d0, pi}[Q(s0, a0)]
                  + E_{d^E_mix}[ f*_p(gamma Q(s', pi) - Q(s, a)) ]
                  - (1-beta) E_{d^S}[ gamma Q(s', pi) - Q(s, a) ],   d^E_mix = beta d^E + (1-beta) d^S

(arXiv 2302.08560, the ReCOIL objective), with f*_p the convex conjugate of f restricted to
non-negative ratios. We use the Pearson chi^2 divergence, f(x) = (x-1)^2, so
f*_p(y) = y + y^2/4 for y >= -2 and -1 below. The Q loss of one batch is then

    L_Q = beta E_{d^E}[f*_p(delta)] + (1-beta) E_{d^S}[f*_p(delta)] - (1-beta) E_{d^S}[delta],
    delta = gamma V(s') - Q(s, a)                                  (V(s') held fixed)

(= -beta E_{d^E}[Q] + 1/4 E_{d^E_mix}[(Q - gamma V(s'))^2] + const where delta >= -2), whose
pointwise optimum is Q(s, a) - gamma V(s') = 2 beta d^E / d^E_mix in [0, 2]: an implicit
reward that is largest on expert pairs and 0 where the expert never goes.
tests/test_dvl.py checks that optimum in closed form.

Practical form (each term and where it comes from):
  * Q(s', pi) is V(s'), an implicit maximiser of Q over the data's actions, fitted by the
    Gumbel (reverse-KL, XQL) regression of the official ReCOIL code (critic_imitate.py, the
    path its train script runs): L(V) = E_{d^S}[exp(z) - z - 1], z = (Q(s, a) - V(s)) / T_V,
    z clipped at 7, scaled by exp(-max z) over the batch (their adaptive step); its optimum
    is V(s) = T_V log E_a[exp(Q(s, a) / T_V)]. T_V = 1 (their --temp default).
  * semi-gradient (the paper's choice): V(s') in the Q objective and Q in the V objective
    are held fixed (stop-gradient). The initial-state term then does not depend on Q at
    the data's (s, a) and drops out of the Q update.
  * twin Q networks, the minimum used in the V and policy losses (their double=True).
  * policy extraction by advantage-weighted regression on d^S (their actor.py):
    max_pi E_{d^S}[min(exp(T_pi (Q(s, a) - V(s))), 100) log pi(a | s)], T_pi = 3
    (configs/mujoco_config.py `temperature`), discount gamma = 0.99 (the same config).
  * beta = 1/2: their loss concatenates equal-size expert and suboptimal batches.
  * d^S is the union of the expert's training trajectories and the supplementary ones, as
    their mixed dataset holds the expert trajectories too (dataset_utils.D4RLMixedDataset).
Ours: (1) the official code replaces the chi^2 Q loss by its LS-IQ-style stabilised form,
regressing expert Q to a fixed Q_max = 200 (reward gap 2 over 1 - gamma) and the mixture's Q
to -2 + gamma V(s'); we keep the paper's dual above, whose optimum is that bounded-reward
regression. (2) The official code evaluates Q in the V and policy losses with a
Polyak-averaged copy (tau = 0.005); the shared Adam learner (baselines/_fit.py: one Adam over
one pytree, trajectory batches, held-out early stopping) has no place for one, so the online networks
are used under stop-gradient, which keeps which loss trains which network. (3) Networks are
tanh MLPs of (64, 64) and the policy is BC's Gaussian (theirs: 256 x 256 and a tanh-mean
Gaussian), observations normalised with the union's statistics.

Transitions (s_t, a_t, s_{t+1}) come from obs[t + 1] where mask[t + 1]. The last valid step
of a trajectory that ended before its horizon (a fall: rollouts record up to and including
the first done) is terminal: its successor is the absorbing state, whose value is
`absorbing_value` = 0, the lowest value the chi^2 implicit reward (>= 0) allows, since the
expert never enters it. The last step of a trajectory cut by the time limit has no recorded
successor and is left out of the Q objective (it still enters the V and policy losses).

The held-out measure is BC's: log-likelihood per step of the expert demos' held-out split.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from spffo_jax.baselines import _fit
from spffo_jax.baselines.bc import GaussianPolicy, log_likelihood_per_step
from spffo_jax.baselines.iswbc import UnionBatch, masked_mean, union_batch
from spffo_jax.data import Demonstrations
from spffo_jax.spffo.models import MLP, gaussian_log_prob
from spffo_jax.training.result import FitResult


@dataclasses.dataclass(frozen=True)
class Config(_fit.TrainConfig):
    """The shared training fields (policy (64, 64) as BC, batches of union trajectories, learning
    rate 3e-4: Table 3, and ReCOIL uses it for actor, critic and value), plus the method's own."""

    critic_hidden_sizes: tuple[int, ...] = (64, 64)  # Q and V; ours (theirs: 256 x 256)
    discount: float = 0.99  # ReCOIL configs/mujoco_config.py
    mixture_beta: float = 0.5  # beta of d^E_mix; their equal-size expert/suboptimal batches
    value_temperature: float = 1.0  # T_V of the Gumbel V regression; ReCOIL --temp default
    value_max_clip: float = 7.0  # clip of z = (Q - V) / T_V; ReCOIL --max_clip default
    awr_temperature: float = 3.0  # T_pi in exp(T_pi (Q - V)); ReCOIL mujoco_config temperature
    awr_max_weight: float = 100.0  # ReCOIL actor.py
    absorbing_value: float = 0.0  # V of the absorbing state after a terminal step (see module doc)
    early_end_is_terminal: bool = True  # a trajectory shorter than its horizon ended in a terminal state


def pearson_conjugate(y: jax.Array) -> jax.Array:
    """f*_p(y) for f(x) = (x - 1)^2 with x >= 0: y + y^2/4 for y >= -2, else -1."""
    return jnp.where(y >= -2.0, y + 0.25 * y**2, -1.0)


class Critics:
    """Twin Q(s, a) and V(s) heads (flax MLPs) over normalised observations."""

    def __init__(self, hidden_sizes: Sequence[int]):
        self.q = MLP(tuple(hidden_sizes), 1)
        self.v = MLP(tuple(hidden_sizes), 1)

    def init(self, key, obs_dim: int, act_dim: int) -> dict:
        k1, k2, k3 = jax.random.split(key, 3)
        x = jnp.zeros((1, obs_dim + act_dim))
        return {"q1": self.q.init(k1, x), "q2": self.q.init(k2, x), "v": self.v.init(k3, jnp.zeros((1, obs_dim)))}

    def qs(self, params, obs_n, act):
        x = jnp.concatenate([obs_n, act.astype(obs_n.dtype)], axis=-1)
        return self.q.apply(params["q1"], x)[..., 0], self.q.apply(params["q2"], x)[..., 0]

    def value(self, params, obs_n):
        return self.v.apply(params["v"], obs_n)[..., 0]


def transitions(b: UnionBatch):
    """(next obs [B, T, ds], has_next [B, T], terminal_step [B, T]) of a padded batch.

    has_next: s_{t+1} is recorded (mask[t+1]); terminal_step: the last valid step of a
    trajectory flagged terminal (its successor is absorbing). Valid steps that are neither
    are time-limit ends, with no successor.
    """
    next_obs = jnp.concatenate([b.obs[:, 1:], b.obs[:, -1:]], axis=1)
    has_next = jnp.concatenate([b.mask[:, 1:], jnp.zeros_like(b.mask[:, :1])], axis=1) & b.mask
    last = b.mask & ~has_next
    terminal_step = last & b.terminal[:, None]
    return next_obs, has_next, terminal_step


def recoil_losses(cfg: Config, critics: Critics, model: GaussianPolicy, normalizer, params, b: UnionBatch) -> dict:
    """The three losses of one batch, each a mean over its valid steps (see the module doc).

    q: the chi^2 ReCOIL dual in Q (semi-gradient) for both twins; v: Gumbel regression of
    V on min(Q1, Q2); pi: advantage-weighted log-likelihood. Stop-gradients make each
    network's gradient come from its own loss only, so their sum can be one objective.
    """
    beta, gamma = cfg.mixture_beta, cfg.discount
    obs_n = normalizer(b.obs)
    next_obs, has_next, terminal_step = transitions(b)
    td = has_next | terminal_step  # steps whose successor is known
    td_e = td & b.expert[:, None]

    q1, q2 = critics.qs(params, obs_n, b.act)
    v_next = jax.lax.stop_gradient(critics.value(params, normalizer(next_obs)))
    backup = gamma * jnp.where(terminal_step, cfg.absorbing_value, v_next)

    def q_objective(q):
        delta = backup - q
        fstar = pearson_conjugate(delta)
        return (beta * masked_mean(fstar, td_e) + (1 - beta) * masked_mean(fstar, td)
                - (1 - beta) * masked_mean(delta, td))

    q_min = jax.lax.stop_gradient(jnp.minimum(q1, q2))
    v = critics.value(params, obs_n)
    z = jnp.minimum((q_min - v) / cfg.value_temperature, cfg.value_max_clip)
    z_max = jax.lax.stop_gradient(jnp.maximum(jnp.max(jnp.where(b.mask, z, -jnp.inf)), -1.0))
    gumbel = jnp.exp(z - z_max) - (z + 1.0) * jnp.exp(-z_max)  # (e^z - z - 1) e^{-max z}

    adv = jax.lax.stop_gradient(q_min - v)
    w = jnp.minimum(jnp.exp(cfg.awr_temperature * adv), cfg.awr_max_weight)
    mean, log_std = model.apply(params["pi"], obs_n)
    return {"q": q_objective(q1) + q_objective(q2), "v": masked_mean(gumbel, b.mask),
            "pi": -masked_mean(w * gaussian_log_prob(b.act, mean, log_std), b.mask)}


def fit(ds: Demonstrations, cfg: Config = Config(), seeds: Sequence[int] = (0,),
        supplementary: Demonstrations | None = None, evaluate=None, evaluate_every: int | None = None,
        progress: bool = False, **run) -> FitResult:
    """Fit ReCOIL for every seed at once (seeds vmapped), early stopping on the expert
    demos' held-out log-likelihood per step (BC's measure and split).

    `ds` are the expert demonstrations, `supplementary` the suboptimal trajectories (same
    obs/act dimensions, any horizon). params are {"pi", "q1", "q2", "v"} with a leading
    seed axis; `evaluate(epoch, params)` as in bc.fit.
    """
    seeds = tuple(int(s) for s in seeds)
    if not 0.0 < cfg.mixture_beta < 1.0:
        raise ValueError(f"mixture_beta must be in (0, 1), got {cfg.mixture_beta}")
    if not 0.0 <= cfg.discount < 1.0:
        raise ValueError(f"discount must be in [0, 1), got {cfg.discount}")
    train, split, normalizer = union_batch(ds, supplementary, cfg, cfg.early_end_is_terminal)
    model = GaussianPolicy(ds.act_dim, tuple(cfg.hidden_sizes))
    critics = Critics(cfg.critic_hidden_sizes)

    def init(key):
        k_pi, k_c = jax.random.split(key)
        return {"pi": model.init(k_pi, jnp.zeros((1, ds.obs_dim))), **critics.init(k_c, ds.obs_dim, ds.act_dim)}

    def loss(params, b, key):
        parts = recoil_losses(cfg, critics, model, normalizer, params, b)
        return parts["q"] + parts["v"] + parts["pi"]

    def per_step(params, batch):  # the policy's likelihood, BC's measure
        return log_likelihood_per_step(model, params["pi"], normalizer, batch)

    return _fit.fit("dvl", cfg, ds, seeds, train, init, loss, per_step, normalizer, split, desc="ReCOIL",
                    evaluate=evaluate, evaluate_every=evaluate_every, progress=progress, **run)


def advantage(result: FitResult, obs, act) -> np.ndarray:
    """min(Q1, Q2)(s, a) - V(s) for obs [..., ds], act [..., da]: float [S, ...] (one row per seed)."""
    critics = Critics(result.cfg.critic_hidden_sizes)
    obs_n = result.normalizer(jnp.asarray(obs, jnp.float32))
    act = jnp.asarray(act, jnp.float32)

    def one(p):
        q1, q2 = critics.qs(p, obs_n, act)
        return jnp.minimum(q1, q2) - critics.value(p, obs_n)

    return np.asarray(jax.vmap(one)(result.params))


def make_policy(result: FitResult):
    """(params of seed 0, init_carry, policy_fn) with policy_fn(params, carry, obs, key) -> (mean action, carry).

    `params` is the whole fitted pytree ({"pi", "q1", "q2", "v"}), as `evaluate` receives it.
    """
    model = GaussianPolicy(result.act_dim, tuple(result.cfg.hidden_sizes))

    def policy_fn(params, carry, obs, key):
        mean, _ = model.apply(params["pi"], result.normalizer(obs))
        return mean, carry

    return None if result.params is None else jax.tree.map(lambda x: x[0], result.params), None, policy_fn
