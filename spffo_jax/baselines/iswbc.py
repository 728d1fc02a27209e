"""ISW-BC: importance-sampling-weighted behaviour cloning from expert plus imperfect data.

Li, Xu, Yu, Luo, "Imitation learning from imperfection: theoretical justifications and
algorithms", NeurIPS 2023 (Section 4, "ISW-BC"). Data: expert demonstrations D_E and
supplementary (imperfect) data D_S; the union D_U = D_E u D_S.

A discriminator c(s, a) = sigmoid(l(s, a)) separates expert pairs from union pairs,

    max_c  E_{D_E}[log c(s, a)] + E_{D_U}[log(1 - c(s, a))]                     (paper, eq. 5)

whose optimum is c* = d_E / (d_E + d_U), so c / (1 - c) = d_E / d_U is the importance ratio
of the expert's state-action distribution to the union's. The policy maximises the
weighted likelihood on the union,

    max_pi  E_{D_U}[ w(s, a) 1[w(s, a) >= tau] log pi(a | s) ],   w = c / (1 - c)   (paper, eq. 6)

an unbiased estimate of E_{D_E}[log pi] that also uses the expert-like part of D_S.

What follows the authors' public code (github.com/liziniu/ISWBC, mujoco/iswbc.py and the
run scripts) rather than the paper's text:
  * the weight is their default "v1" form w = 1 / (1/(c + eps) - 1 + eps), eps = 1e-3,
    which is c/(1-c) kept finite at c -> 1 (w <= 1/eps^2) and above eps at c -> 0; it is
    held fixed (stop-gradient) in the policy loss; tau = 0 (their scripts) keeps every pair;
  * a gradient penalty on the discriminator, lambda E[(||grad_x f(x_hat)|| - 1)^2] with
    f = log(1/(c + eps) - 1 + eps) (about -l) at random interpolates x_hat = u x_E + (1-u) x_U
    and u x_U' + (1-u) x_U (x_U' another union pair), u ~ U(0, 1); lambda = 1.0 (their
    `grad_reg_coef` in every run script);
  * expert and union terms are separate means (their minimax loss on separate batches), and
    the discriminator and the policy are updated together at every step, lr 3e-4.
Ours, for parity with the other baselines: BC's Gaussian policy (bc.GaussianPolicy) and
tanh MLPs of (64, 64) for the discriminator (theirs: ReLU 256 x 256 and a tanh-Gaussian),
observations normalised with statistics of the union's training trajectories (theirs: of
D_S), and the shared host loop (trajectory batches, one Adam, held-out early stopping on
the expert demos' held-out log-likelihood, as BC).

Both datasets are fed as one trajectory batch: the expert's training trajectories and the
supplementary ones, padded to one horizon, with a per-trajectory `expert` flag
(`union_batch`), so each step's random minibatch of the union carries its expert part, and
the loss draws the interpolation noise with the step's own key.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from spffo_jax.baselines import _fit
from spffo_jax.baselines.bc import GaussianPolicy, log_likelihood_per_step
from spffo_jax.data import DemoBatch, Demonstrations
from spffo_jax.spffo.models import MLP, Normalizer, gaussian_log_prob
from spffo_jax.training import split as splits
from spffo_jax.training.result import FitResult


@dataclasses.dataclass(frozen=True)
class Config(_fit.TrainConfig):
    """The shared training fields (policy (64, 64) as BC, batches of union trajectories, learning
    rate 3e-4: Table 3, and the ISWBC code uses it for actor and critic), plus the method's own."""

    disc_hidden_sizes: tuple[int, ...] = (64, 64)  # ours (theirs: 256 x 256 ReLU)
    grad_penalty: float = 1.0  # ISWBC code, grad_reg_coef in mujoco/scripts/*.sh
    weight_eps: float = 1e-3  # ISWBC code, EPS2 of the "v1" weight
    weight_threshold: float = 0.0  # ISWBC code, tau: pairs with w < tau are dropped


class UnionBatch(NamedTuple):
    """Expert training trajectories and supplementary trajectories as one padded batch.

    obs [N, T, ds], act [N, T, da], mask [N, T] (valid steps first), expert [N] bool (the
    trajectory is an expert demonstration), terminal [N] bool (it ended before its own
    horizon, i.e. in a terminal state, not at a time limit), ids [N] int32 (0..N-1).
    A pytree whose leaves all lead with N, so the host loop's minibatch indexing applies.
    """

    obs: jax.Array
    act: jax.Array
    mask: jax.Array
    expert: jax.Array
    terminal: jax.Array
    ids: jax.Array


def check_supplementary(ds: Demonstrations, supplementary) -> None:
    """ValueError (TypeError for a non-Demonstrations) naming the problem if `supplementary`
    cannot be pooled with `ds`."""
    if supplementary is None:
        raise ValueError("supplementary data is required: a Demonstrations of imperfect trajectories "
                         "(experiments/make_supplementary.py writes data/demos/<task>_supp.npz)")
    if not isinstance(supplementary, Demonstrations):
        raise TypeError(f"supplementary must be a Demonstrations, got {type(supplementary).__name__}")
    for name in ("obs_dim", "act_dim"):
        mine, theirs = getattr(ds, name), getattr(supplementary, name)
        if mine != theirs:
            raise ValueError(f"supplementary {name} = {theirs} but the expert demonstrations have "
                             f"{name} = {mine}; both must come from the same task")


def union_batch(ds: Demonstrations, supplementary: Demonstrations, cfg, early_end_is_terminal: bool = True):
    """(UnionBatch of the training data, Split of the expert demos, Normalizer).

    The validation and test splits are BC's (`split.of(ds, cfg)`, expert demos only); every
    supplementary trajectory is training data. The normaliser is fitted on the
    union's valid training steps. `terminal` marks trajectories shorter than their own
    dataset's horizon when `early_end_is_terminal` (rollouts record steps up to and
    including the first done, so a short trajectory ended in a terminal state).
    """
    check_supplementary(ds, supplementary)
    split = splits.of(ds, cfg)
    parts = [ds.subset(split.train), supplementary]
    horizon = max(p.horizon for p in parts)

    def pad(x):
        x = np.asarray(x)
        width = [(0, 0), (0, horizon - x.shape[1])] + [(0, 0)] * (x.ndim - 2)
        return np.pad(x, width)

    obs = np.concatenate([pad(np.asarray(p.obs, np.float32)) for p in parts])
    act = np.concatenate([pad(np.asarray(p.act, np.float32)) for p in parts])
    mask = np.concatenate([pad(p.mask) for p in parts])
    expert = np.concatenate([np.ones(parts[0].num_trajectories, bool), np.zeros(parts[1].num_trajectories, bool)])
    terminal = np.concatenate([(p.lengths < p.horizon) & early_end_is_terminal for p in parts])
    # Padded steps may hold anything (data/demonstrations.py); zero them so no nan reaches a masked product.
    obs, act = np.where(mask[..., None], obs, np.float32(0)), np.where(mask[..., None], act, np.float32(0))
    train = UnionBatch(jnp.asarray(obs), jnp.asarray(act), jnp.asarray(mask), jnp.asarray(expert),
                       jnp.asarray(terminal), jnp.arange(len(expert), dtype=jnp.int32))
    normalizer = Normalizer.fit(obs, mask)
    return train, split, normalizer


def masked_mean(x: jax.Array, m: jax.Array) -> jax.Array:
    """Mean of x over the True entries of m (0 if there are none)."""
    return jnp.sum(jnp.where(m, x, 0.0)) / jnp.maximum(jnp.sum(m), 1)


class Discriminator(NamedTuple):
    net: MLP

    def logit(self, params, x):
        return self.net.apply(params, x)[..., 0]


def _cost(disc: Discriminator, params, x, eps):
    """f = log(1/(c + eps) - 1 + eps), c = sigmoid(logit): the code's regularised -logit."""
    return jnp.log(1.0 / (jax.nn.sigmoid(disc.logit(params, x)) + eps) - 1.0 + eps)


def weights_from_logit(logit: jax.Array, eps: float) -> jax.Array:
    """w = exp(-f) = 1 / (1/(c + eps) - 1 + eps), the regularised c / (1 - c)."""
    return 1.0 / (1.0 / (jax.nn.sigmoid(logit) + eps) - 1.0 + eps)


def _uniform_among(key, valid: jax.Array, num: int) -> jax.Array:
    """int [num]: indices drawn uniformly among the True entries of valid [n] (n - 1 if none).

    Via the cumulative count rather than jax.random.categorical, whose [num, n] noise would
    not fit for a batch of long trajectories.
    """
    count = jnp.cumsum(valid.astype(jnp.int32))
    rank = jax.random.randint(key, (num,), 0, jnp.maximum(count[-1], 1))
    return jnp.minimum(jnp.searchsorted(count, rank + 1), valid.shape[0] - 1)


def gradient_penalty(disc: Discriminator, params, x, m, m_e, key, eps) -> jax.Array:
    """E[(||grad f(x_hat)|| - 1)^2] at interpolates of (expert, union) and (union, union) pairs.

    x [B, T, d] pairs with masks m (valid) and m_e (valid expert); each valid pair x_U is
    joined to a partner drawn uniformly among the batch's valid expert pairs, and to one
    among its valid union pairs, at a uniform random point of the segment.
    """
    flat_x, flat_m, flat_e = x.reshape(-1, x.shape[-1]), m.reshape(-1), m_e.reshape(-1)
    k_e, k_u, k_1, k_2 = jax.random.split(key, 4)
    n = flat_x.shape[0]
    partner_e, partner_u = _uniform_among(k_e, flat_e, n), _uniform_among(k_u, flat_m, n)
    u1, u2 = jax.random.uniform(k_1, (n, 1)), jax.random.uniform(k_2, (n, 1))
    x_hat = jnp.concatenate([u1 * flat_x[partner_e] + (1 - u1) * flat_x,
                             u2 * flat_x[partner_u] + (1 - u2) * flat_x])
    # Rows are independent through the network, so the gradient of the sum is per row.
    grads = jax.grad(lambda xs: jnp.sum(_cost(disc, params, xs, eps)))(x_hat)
    norms = jnp.sqrt(jnp.sum(grads**2, axis=-1) + 1e-12)
    gp_mask = jnp.concatenate([flat_m & jnp.any(flat_e), flat_m])  # no expert in the batch: no (E, U) term
    return masked_mean((norms - 1.0) ** 2, gp_mask)


def _pairs(obs_n, act):
    return jnp.concatenate([obs_n, act.astype(obs_n.dtype)], axis=-1)


def fit(ds: Demonstrations, cfg: Config = Config(), seeds: Sequence[int] = (0,),
        supplementary: Demonstrations | None = None, evaluate=None, evaluate_every: int | None = None,
        progress: bool = False, **run) -> FitResult:
    """Fit ISW-BC for every seed at once (seeds vmapped), early stopping on the expert
    demos' held-out log-likelihood per step (BC's measure and split).

    `ds` are the expert demonstrations, `supplementary` the imperfect trajectories (same
    obs/act dimensions, any horizon). `evaluate(epoch, params)` as in bc.fit; params are
    {"pi": policy, "disc": discriminator} with a leading seed axis.
    """
    seeds = tuple(int(s) for s in seeds)
    train, split, normalizer = union_batch(ds, supplementary, cfg)
    model = GaussianPolicy(ds.act_dim, tuple(cfg.hidden_sizes))
    disc = Discriminator(MLP(tuple(cfg.disc_hidden_sizes), 1))
    eps = cfg.weight_eps

    def init(key):
        k_pi, k_d = jax.random.split(key)
        return {"pi": model.init(k_pi, jnp.zeros((1, ds.obs_dim))),
                "disc": disc.net.init(k_d, jnp.zeros((1, ds.obs_dim + ds.act_dim)))}

    def loss(params, b: UnionBatch, key):
        obs_n = normalizer(b.obs)
        x = _pairs(obs_n, b.act)  # [B, T, ds + da]
        m = b.mask
        m_e = m & b.expert[:, None]
        logit = disc.logit(params["disc"], x)
        # eq. 5 as a minimisation: expert pairs labelled 1, union pairs (experts included) 0
        disc_loss = masked_mean(jax.nn.softplus(-logit), m_e) + masked_mean(jax.nn.softplus(logit), m)

        gp = gradient_penalty(disc, params["disc"], x, m, m_e, key, eps) if cfg.grad_penalty else 0.0

        # eq. 6: the weights are targets of the policy, not trained through it
        w = jax.lax.stop_gradient(weights_from_logit(logit, eps))
        w = jnp.where(w >= cfg.weight_threshold, w, 0.0)
        mean, log_std = model.apply(params["pi"], obs_n)
        bc_loss = -masked_mean(w * gaussian_log_prob(b.act, mean, log_std), m)
        return disc_loss + cfg.grad_penalty * gp + bc_loss

    def per_step(params, batch):  # the policy's likelihood, BC's measure
        return log_likelihood_per_step(model, params["pi"], normalizer, batch)

    return _fit.fit("iswbc", cfg, ds, seeds, train, init, loss, per_step, normalizer, split, desc="ISW-BC",
                    evaluate=evaluate, evaluate_every=evaluate_every, progress=progress, **run)


def importance_weights(result: FitResult, demos: Demonstrations | DemoBatch) -> np.ndarray:
    """w(s_t, a_t) of every step, float [S, N, T] (one row per seed; padded steps 0)."""
    batch = demos.to_jax() if isinstance(demos, Demonstrations) else demos
    disc = Discriminator(MLP(tuple(result.cfg.disc_hidden_sizes), 1))
    x = _pairs(result.normalizer(jnp.asarray(batch.obs, jnp.float32)), jnp.asarray(batch.act, jnp.float32))
    logit = jax.vmap(lambda p: disc.logit(p, x))(result.params["disc"])
    return np.asarray(jnp.where(batch.mask, weights_from_logit(logit, result.cfg.weight_eps), 0.0))


def make_policy(result: FitResult):
    """(params of seed 0, init_carry, policy_fn) with policy_fn(params, carry, obs, key) -> (mean action, carry).

    `params` is the whole fitted pytree ({"pi", "disc"}), as `evaluate` receives it.
    """
    model = GaussianPolicy(result.act_dim, tuple(result.cfg.hidden_sizes))

    def policy_fn(params, carry, obs, key):
        mean, _ = model.apply(params["pi"], result.normalizer(obs))
        return mean, carry

    return None if result.params is None else jax.tree.map(lambda x: x[0], result.params), None, policy_fn
