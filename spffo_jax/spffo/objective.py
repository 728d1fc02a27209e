"""SPFFO's objective and its one train step: E-step, Lagrangian M-step, dual ascent (docs/design.md).

One train step (`make_train_step`) on a batch of trajectories:
  E-step   the network heads give the option chain of each trajectory; forward-backward
           under stop_gradient gives gamma_t(o) = p(o_t | tau) and xi_t(o', o).
  M-step   one Adam step (gradient clipping 1.0) on the Lagrangian
               L(theta, lambda) = -Q(theta) / n + sum_j lambda_j c_j(theta),
               Q = sum_t sum_o gamma_t(o) log pi_L(a_t | s_t, o)
                 + sum_{t>=1} sum_{o',o} xi_t(o', o) log pi_H(o | s_t, o')
                 + sum_o gamma_0(o) log pi_H(o | s_0, start),
           n the number of valid steps in the batch.
  dual     lambda_j <- max(0, lambda_j + eta_j c_j)   (constraints.py).
`learner(cfg, ...)` packs the step for the host loop (training/loop.py), which runs epochs of it under
`lax.scan` with seeds and restarts as one vmap axis; `spffo.fit` composes the two.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Float, Int

from spffo_jax import inference
from spffo_jax.data import Demonstrations
from spffo_jax.spffo import constraints as cons
from spffo_jax.spffo.config import Config
from spffo_jax.spffo.models import (LOG_STD_MIN, ChainPotentials, Normalizer, OptionPolicy, beta_weighted_log_prob,
                                    chain_potentials)
from spffo_jax.training import loop


class Batch(NamedTuple):
    """Trajectories as the learner sees them (never the hidden mode), and what constraints precomputed of them."""

    obs: Float[Array, "B T ds"]
    act: Float[Array, "B T da"]
    mask: Array  # [B, T] bool
    features: dict | None = None  # constraint name -> pytree of [B, T, ...] (Constraint.precompute)
    # [B, L, T] int option labels of L warm starts (Config.label_warmup_steps): one per training
    # seed of Config.init, or one for every member; each member follows its own (TrainState.label_set).
    labels: Array | None = None
    # [B, T] weights of the held-out score's steps, summing to 1 (pieces.decision_weights, with
    # Config.decision_weight); None weighs every valid step the same.
    weights: Array | None = None


class TrainState(NamedTuple):
    """One member's (seed x restart) training state, carried between train steps."""

    params: Any
    opt_state: Any
    duals: cons.DualState
    normalizer: Normalizer
    rng: Array
    step: Int[Array, ""]
    # Adam steps whose M-step weighs Q with the batch's warm-start labels (0: this member starts
    # at random; Config.label_warmup_steps for the members that start from the labels).
    warmup: Int[Array, ""]
    label_set: Int[Array, ""]  # which of the batch's label sets this member follows (Batch.labels)


# --------------------------------------------------------------------------- model pieces


def make_model(cfg: Config, act_dim: int) -> OptionPolicy:
    """The network of pi_H and pi_L (models.OptionPolicy) that `cfg` describes."""
    log_std_min = LOG_STD_MIN if cfg.min_std is None else float(np.log(cfg.min_std))
    return OptionPolicy(cfg.num_options, act_dim, tuple(cfg.hidden_sizes), cfg.stay_bias, log_std_min)


def _optimizer(cfg: Config) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(cfg.grad_clip), optax.adam(cfg.learning_rate))


def constraint_set(cfg: Config) -> tuple[cons.Constraint, ...]:
    """The M-step's constraints under `cfg`: option usage and dwell where set, then the task's."""
    usage = () if cfg.min_usage is None else (cons.min_option_usage(cfg.min_usage, cfg.usage_step_size),)
    dwell = () if cfg.min_dwell is None else (cons.min_option_dwell(cfg.min_dwell),)
    return usage + dwell + tuple(cfg.task_constraints)


def heads(cfg: Config, act_dim: int, params, normalizer: Normalizer, obs: Array):
    """Network heads on raw observations: (log_pi_h[..., K+1, K], mean and log_std [..., K, da])."""
    return make_model(cfg, act_dim).apply(params, normalizer(obs))


def potentials(cfg: Config, params, normalizer: Normalizer, batch: Batch) -> ChainPotentials:
    """The option chain of every trajectory of the batch: fields with a leading batch axis."""
    log_pi_h, mean, log_std = heads(cfg, batch.act.shape[-1], params, normalizer, batch.obs)
    return jax.vmap(chain_potentials)(log_pi_h, mean, log_std, batch.act)


def _smoother(cfg: Config, horizon: int, differentiable: bool = False):
    """The E-step pass: as configured, or inference.choose_smoother's pick for K and T.

    Where the posterior itself is differentiated (`differentiable`: the usage constraint), the
    sequential pass is the log-space one: the scaled pass is faster but its logs of exact
    zeros (padding, structural zeros) have no finite gradient."""
    if cfg.parallel_inference is None:
        fn = inference.choose_smoother(cfg.num_options, horizon)
    else:
        fn = inference.forward_backward_parallel if cfg.parallel_inference else inference.forward_backward
    if differentiable and fn is inference.forward_backward:
        return inference.forward_backward_log
    return fn


def e_step(cfg: Config, chain: ChainPotentials, mask: Array) -> inference.Posterior:
    """Posteriors over options of a batch, with no gradient to the parameters."""
    chain = jax.tree.map(jax.lax.stop_gradient, chain)
    return jax.vmap(_smoother(cfg, mask.shape[-1]))(chain.log_init, chain.log_trans, chain.log_emit, mask)


def expected_log_likelihood(chain: ChainPotentials, post: inference.Posterior,
                            head_smoothing: float = 0.0) -> Float[Array, ""]:
    """Q(theta) summed over the batch, the posteriors held fixed (padding has zero mass).

    head_smoothing eps weighs the pi_L term with (1 - eps) gamma_t(o) + eps / K on valid steps
    (Config.head_smoothing); eps = 0 is EM's Q.
    """
    gamma, xi = jnp.exp(post.log_gamma), jnp.exp(post.log_xi)
    if head_smoothing:
        valid = jnp.sum(gamma, axis=-1, keepdims=True)  # 1 on valid steps, 0 on padding
        gamma_l = (1.0 - head_smoothing) * gamma + head_smoothing * valid / gamma.shape[-1]
    else:
        gamma_l = gamma
    return (
        jnp.sum(gamma_l * chain.log_emit)
        + jnp.sum(xi * chain.log_trans)
        + jnp.sum(gamma[:, 0] * chain.log_init)
    )


def label_posterior(labels: Int[Array, "B T"], mask: Array, num_options: int) -> inference.Posterior:
    """The posterior a warm start puts in the E-step's place: gamma_t the one-hot of the label,
    xi_t = gamma_{t-1} gamma_t^T (the labels' own transitions); -inf on padding and at t = 0, as
    in inference.Posterior. (Config.head_smoothing still spreads the pi_L weight if set.)"""
    gamma = jnp.where(mask[..., None], jax.nn.one_hot(labels, num_options), 0.0)
    pair_valid = jnp.concatenate([jnp.zeros_like(mask[:, :1]), mask[:, 1:] & mask[:, :-1]], axis=1)
    prev = jnp.concatenate([jnp.zeros_like(gamma[:, :1]), gamma[:, :-1]], axis=1)
    xi = jnp.where(pair_valid[..., None, None], prev[..., :, None] * gamma[..., None, :], 0.0)
    return inference.Posterior(jnp.log(gamma), jnp.log(xi), jnp.zeros(labels.shape[0]))


def marginal_log_likelihood(cfg: Config, params, normalizer: Normalizer, batch: Batch) -> Float[Array, "B"]:
    """log p(a_{0:L-1} | s) of each trajectory: the quantity EM ascends."""
    chain = potentials(cfg, params, normalizer, batch)
    return jax.vmap(inference.log_likelihood)(chain.log_init, chain.log_trans, chain.log_emit, batch.mask)


#: Nats per step the held-out score loses per 1 / min_dwell of switches per step above
#: DWELL_SLACK / min_dwell: held-out data need not meet the training constraint exactly.
DWELL_PENALTY, DWELL_SLACK = 10.0, 2.0


def log_likelihood_per_step(cfg: Config, params, normalizer: Normalizer, batch: Batch) -> Float[Array, ""]:
    """log p(a | s) per valid step of `batch`: the held-out and test log-likelihood reported."""
    return jnp.sum(marginal_log_likelihood(cfg, params, normalizer, batch)) / jnp.maximum(jnp.sum(batch.mask), 1)


def _weighed_log_likelihood(chain: ChainPotentials, batch: Batch) -> Float[Array, ""]:
    """The sum of the steps' one-step predictive log-likelihoods weighed by `batch.weights`
    (Config.decision_weight)."""
    steps = jax.vmap(inference.step_log_likelihoods)(chain.log_init, chain.log_trans, chain.log_emit, batch.mask)
    return jnp.sum(steps * batch.weights)


def heldout_score(cfg: Config, params, normalizer: Normalizer, batch: Batch) -> Float[Array, ""]:
    """What early stopping and the choice among restarts rank fits by (higher is better): the
    log-likelihood per valid step of `batch` (with Config.decision_weight, its steps weighed by
    the demos' decisions: `_weighed_log_likelihood`), minus, with cfg.min_dwell = D, DWELL_PENALTY x
    max(0, D r - DWELL_SLACK) for the posterior's switch rate r on `batch`.

    Why: the dwell prior costs likelihood (it forbids the motion-phase options EM prefers), so
    a held-out likelihood alone ranks a restart or an epoch that ignores the prior first, and
    the fit would hand back what the constraint excluded. With the penalty a fit within the
    prior (on data it did not train on) beats one that is not: by 10 nats per step once it
    switches three times as often as the prior allows, by 70 for motion phases (D r ~ 9 on cue).
    The slack keeps a fit that holds the prior in training but a little less on held-out
    trials from being stopped early for it (at slack 1 the cue fits stopped at epoch 410-580)."""
    if cfg.min_dwell is None and batch.weights is None:  # the forward pass alone
        return log_likelihood_per_step(cfg, params, normalizer, batch)
    chain = potentials(cfg, params, normalizer, batch)
    if cfg.min_dwell is None:
        return _weighed_log_likelihood(chain, batch)
    post = e_step(cfg, chain, batch.mask)
    ll = (jnp.sum(post.log_likelihood) / jnp.maximum(jnp.sum(batch.mask), 1) if batch.weights is None
          else _weighed_log_likelihood(chain, batch))
    rate = cons.switch_rate(jnp.exp(post.log_xi), batch.mask)
    return ll - DWELL_PENALTY * jnp.maximum(0.0, cfg.min_dwell * rate - DWELL_SLACK)


def _e_and_constraint_inputs(cfg, params, normalizer, batch):
    """The network heads once, the chain, its posterior, and what each constraint sees.

    The posterior that weights Q is held fixed (EM). A constraint on the posterior itself
    (option usage, `needs_posterior_grad`) needs its gradient through forward-backward; then one
    differentiable pass serves both, Q getting its stop-gradient copy, rather than running the
    E-step twice. Only such constraints see the live posterior: the others (the biped's
    physics limits) see the fixed one, so adding the usage constraint does not change how
    they are differentiated. Returns (the chain Q weighs: the exact one, or with
    cfg.nll_beta its emissions beta-weighted; fixed posterior; inputs per constraint).
    """
    log_pi_h, mean, log_std = heads(cfg, batch.act.shape[-1], params, normalizer, batch.obs)
    chain = jax.vmap(chain_potentials)(log_pi_h, mean, log_std, batch.act)
    constraints = constraint_set(cfg)
    if any(c.needs_posterior_grad for c in constraints):
        smoother = _smoother(cfg, batch.mask.shape[-1], differentiable=True)
        live = jax.vmap(smoother)(chain.log_init, chain.log_trans, chain.log_emit, batch.mask)
        post = jax.tree.map(jax.lax.stop_gradient, live)
    else:
        post = live = e_step(cfg, chain, batch.mask)

    def inputs(posterior):
        return cons.ConstraintInputs(batch.obs, batch.act, batch.mask, jnp.exp(posterior.log_gamma), log_pi_h, mean,
                                     log_std, batch.features, jnp.exp(posterior.log_xi))

    fixed, differentiable = inputs(post), inputs(live)
    if cfg.nll_beta:  # the chain Q weighs: the E-step above used the exact one
        chain = chain._replace(log_emit=beta_weighted_log_prob(batch.act[:, :, None, :], mean, log_std, cfg.nll_beta))
    return chain, post, tuple(differentiable if c.needs_posterior_grad else fixed for c in constraints)


# --------------------------------------------------------------------------- the train step


def init_state(cfg: Config, ds: Demonstrations, key: Array, shape_batch: Batch | None = None,
               normalizer: Normalizer | None = None, warm: bool | Array = True,
               label_set: int | Array = 0) -> TrainState:
    """A fresh train state; `ds` supplies the observation normaliser (unless given) and the shapes.

    `shape_batch`: a small batch of `ds` with its constraint features, to size the multipliers
    (default: one step of two trajectories, with features precomputed for it). `warm`: whether
    this member's first `cfg.label_warmup_steps` steps follow the batch's labels, if it has any;
    `label_set`: which of them (Batch.labels).
    """
    normalizer = Normalizer.fit(ds.obs, ds.mask) if normalizer is None else normalizer
    model = make_model(cfg, ds.act_dim)
    init_key, rng = jax.random.split(key)
    params = model.init(init_key, jnp.zeros((1, ds.obs_dim), jnp.float32))
    batch = shape_batch
    if batch is None:
        batch = jax.tree.map(lambda x: x[:, :1], make_batch(ds, np.arange(min(ds.num_trajectories, 2))))
        batch = with_features(batch, constraint_set(cfg))
    inputs = jax.eval_shape(lambda p: _e_and_constraint_inputs(cfg, p, normalizer, batch)[2], params)
    duals = cons.init_duals(constraint_set(cfg), inputs)
    opt_state = _optimizer(cfg).init(params)
    warmup = jnp.where(jnp.asarray(warm, bool), cfg.label_warmup_steps, 0).astype(jnp.int32)
    return TrainState(params, opt_state, duals, normalizer, rng, jnp.zeros((), jnp.int32), warmup,
                      jnp.asarray(label_set, jnp.int32))


def make_batch(ds: Demonstrations, indices, constraints: Sequence[cons.Constraint] = ()) -> Batch:
    """Trajectories `indices` of `ds` as float32 JAX arrays, with the features `constraints` precompute."""
    idx = np.asarray(indices)
    obs, act, mask = (jnp.asarray(x[idx], dtype) for x, dtype in ((ds.obs, jnp.float32), (ds.act, jnp.float32), (ds.mask, bool)))
    return with_features(Batch(obs, act, mask), constraints)


def with_features(batch: Batch, constraints: Sequence[cons.Constraint]) -> Batch:
    """`batch` with `features` set to what `constraints` precompute of it (an empty dict if none does)."""
    features = {c.name: c.precompute(batch.obs, batch.act, batch.mask) for c in constraints if c.precompute is not None}
    return batch._replace(features=features)


def make_train_step(cfg: Config) -> Callable[[TrainState, Batch], tuple[TrainState, dict]]:
    """`train_step(state, batch) -> (state, metrics)`: E-step, M-step update, dual ascent; jitted."""
    return jax.jit(_train_step_fn(cfg))


def _train_step_fn(cfg: Config):
    optimizer = _optimizer(cfg)
    constraint_fns = constraint_set(cfg)

    def loss_fn(params, state: TrainState, batch: Batch):
        missing = [c.name for c in constraint_fns if c.precompute is not None and c.name not in (batch.features or {})]
        if missing:
            raise ValueError(f"constraints {missing} precompute features the batch lacks: build it with "
                             "spffo.make_batch(ds, indices, spffo.constraint_set(cfg))")
        chain, post, inputs = _e_and_constraint_inputs(cfg, params, state.normalizer, batch)
        if batch.labels is not None and cfg.label_warmup_steps:
            warm = label_posterior(batch.labels[:, state.label_set], batch.mask, cfg.num_options)
            use = state.step < state.warmup
            post = post._replace(log_gamma=jnp.where(use, warm.log_gamma, post.log_gamma),
                                 log_xi=jnp.where(use, warm.log_xi, post.log_xi))
        num_valid = jnp.maximum(jnp.sum(batch.mask), 1)
        q = expected_log_likelihood(chain, post, cfg.head_smoothing) / num_valid
        values = cons.evaluate(constraint_fns, inputs)
        loss = -q + cons.penalty(values, state.duals)
        usage = jnp.sum(jnp.exp(post.log_gamma), axis=(0, 1)) / num_valid
        aux = {"q": q, "log_likelihood": jnp.sum(post.log_likelihood) / num_valid, "usage": usage}
        return loss, (values, aux)

    def train_step(state: TrainState, batch: Batch):
        (loss, (values, aux)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, state, batch)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        duals = cons.dual_ascent(constraint_fns, values, state.duals)
        metrics = dict(aux, loss=loss, grad_norm=optax.tree_utils.tree_norm(grads))
        for c, value, lam, bad in zip(constraint_fns, values, duals.multipliers, cons.violation(constraint_fns, values)):
            metrics[f"constraint/{c.name}"] = value
            metrics[f"multiplier/{c.name}"] = lam
            metrics[f"violation/{c.name}"] = bad
        return state._replace(params=params, opt_state=opt_state, duals=duals, step=state.step + 1), metrics

    return train_step


def make_train_chunk(cfg: Config, num_train: int, num_epochs: int):
    """`chunk(state, data) -> (state, metrics[num_epochs])`: epochs of shuffled batches under scan,
    the permutations drawn from `state.rng`: one member of what `loop.run` compiles.

    Un-jitted and un-vmapped. Each epoch drops the remainder of a random permutation, so every
    step has a full batch.
    """
    chunk = loop.make_chunk(learner(cfg), num_train, cfg.batch_size, num_epochs)

    def run(state: TrainState, data: Batch):
        (state, rng), metrics = chunk((state, state.rng), data)
        return state._replace(rng=rng), metrics

    return run


def learner(cfg: Config, train_ds: Demonstrations | None = None, shape_batch: Batch | None = None,
            validation: Batch | None = None, normalizer: Normalizer | None = None) -> loop.Learner:
    """SPFFO for the host loop: init from `train_ds` (shapes, and the normaliser unless given;
    `shape_batch` sizes the multipliers), the train step, and `heldout_score` of the `validation`
    batch. A learner for `make_train_chunk` alone needs none of them."""
    step = _train_step_fn(cfg)

    def init(key, inputs=(0, 0)):  # loop.run's per-seed and per-restart inputs: (the seed's first
        # label set, this restart's offset from it; -1: no labels, a random start)
        first, offset = inputs
        return init_state(cfg, train_ds, key, shape_batch, normalizer, jnp.asarray(offset) >= 0,
                          first + jnp.maximum(offset, 0))

    def score(state: TrainState):
        return heldout_score(cfg, state.params, state.normalizer, validation)

    return loop.Learner(init=init, step=lambda state, batch, key: step(state, batch), score=score,
                        params=lambda state: state.params)
