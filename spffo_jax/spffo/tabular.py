"""Tabular SPFFO: discrete states and actions, exact EM with a closed-form M-step.

The model is docs/design.md section 2 with categorical tables in place of networks:

    pi_H(o_t | s_t, o_{t-1}) = exp(log_pi_h[s_t, o_{t-1}, o_t]),  o_{-1} = start = index K
    pi_L(a_t | s_t, o_t)     = exp(log_pi_l[s_t, o_t, a_t])
    p(a_{0:T-1}, o_{0:T-1} | s) = prod_t pi_H(o_t | s_t, o_{t-1}) pi_L(a_t | s_t, o_t).

It is the discrete-problem reference for the neural SPFFO: the E-step is the library's
one forward-backward (`spffo_jax.inference.forward_backward`, gathered from the tables
here, never re-implemented), and the M-step is the exact maximiser of the EM bound Q,
so EM's log-likelihood is non-decreasing, which the tests check. Data sampled from known
tables, and learned options matched to the true ones, are in tabular_data.py.

Shapes: N trajectories, T steps, S states, A actions, K options. Trajectories are
padded to T with `mask[N, T]` (valid steps first); a padded step's obs/act may hold
any integer and changes nothing.
"""

from __future__ import annotations

from functools import partial
from typing import Callable, NamedTuple, Optional, Union

import jax
import jax.numpy as jnp
from jax import lax

from spffo_jax.inference import Posterior, forward_backward

Array = jax.Array
# Signature of forward_backward (or forward_backward_parallel), for one trajectory:
# (log_init[K], log_trans[T,K,K], log_emit[T,K], mask[T]) -> Posterior
Smoother = Callable[[Array, Array, Array, Array], Posterior]


class TabularParams(NamedTuple):
    """Log-probability tables.

    log_pi_h: [S, K+1, K]  log pi_H(o | s, o'), row o' = K is the start symbol.
    log_pi_l: [S, K, A]    log pi_L(a | s, o).
    """

    log_pi_h: Array
    log_pi_l: Array


class SufficientStats(NamedTuple):
    """Expected counts under the posterior (valid steps only).

    counts_h: [S, K+1, K]  counts_h[s, o', o] = sum_{n, t>=1} xi_t(o', o) [s_t = s]   (o' < K)
                           counts_h[s, K, o]  = sum_n gamma_0(o) [s_0 = s]           (start row)
    counts_l: [S, K, A]    counts_l[s, o, a]  = sum_{n, t} gamma_t(o) [s_t = s, a_t = a]
    """

    counts_h: Array
    counts_l: Array


class TabularResult(NamedTuple):
    """Result of `fit` (the best restart).

    params:                  TabularParams of the best restart (highest final objective).
    log_likelihood_history:  [num_iters] log p(a | s; theta_i) summed over trajectories, where
                             theta_i are the parameters *entering* EM iteration i.
    objective_history:       [num_iters] log-likelihood + log Dirichlet prior of theta_i: the
                             quantity MAP-EM provably never decreases (equal to the log-likelihood
                             when pseudocount = 0).
    log_likelihood:          scalar, log-likelihood of the returned params.
    num_iters_run:           int, M-steps applied before `tol` froze the parameters.
    restart_objectives:      [num_restarts] final objective of every restart.
    best_restart:            int, index of the restart returned.
    """

    params: TabularParams
    log_likelihood_history: Array
    objective_history: Array
    log_likelihood: Array
    num_iters_run: Array
    restart_objectives: Array
    best_restart: Array


# ----------------------------------------------------------------------------------------
# Numerics, once.


def _log_normalise(counts: Array, pseudocount: Union[float, Array]) -> Array:
    """log of (counts + c) / sum_last(counts + c); an all-zero row (unvisited, c = 0) -> uniform."""
    num = counts + pseudocount
    den = jnp.sum(num, axis=-1, keepdims=True)
    probs = jnp.where(den > 0, num / jnp.where(den > 0, den, 1.0), 1.0 / counts.shape[-1])
    return jnp.log(probs)


def _xlogy(count: Array, log_p: Array) -> Array:
    """count * log_p with 0 * log 0 = 0 (a zero-probability entry that is never used costs nothing)."""
    return jnp.where(count > 0, count * log_p, 0.0)


def _sanitise(obs: Array, act: Array, mask: Array) -> tuple[Array, Array, Array]:
    # Padded steps may hold any integer (-1, out of range). Pinning them to index 0, where their
    # weight is zero anyway, keeps results independent of JAX's out-of-bounds rules (gathers
    # clamp, scatters drop).
    mask = jnp.asarray(mask, bool)
    return jnp.where(mask, obs, 0), jnp.where(mask, act, 0), mask


# ----------------------------------------------------------------------------------------
# Random tables: EM's initialisations, and the true models of tabular_data.sample.


@partial(jax.jit, static_argnames=("num_states", "num_actions", "num_options"))
def random_params(
    key: Array,
    num_states: int,
    num_actions: int,
    num_options: int,
    concentration: float = 1.0,
    stickiness: float = 0.0,
) -> TabularParams:
    """Every row drawn i.i.d. from a symmetric Dirichlet(concentration), pi_H optionally sticky.

    pi_H(. | s, o')    = (1 - stickiness) Dir(concentration 1_K) + stickiness onehot(o')   (o' < K)
    pi_H(. | s, start) ~ Dir(concentration 1_K)
    pi_L(. | s, o)     ~ Dir(concentration 1_A)
    Small concentrations give peaked rows; probabilities are floored at 1e-30 so logs stay finite.
    """
    S, A, K = num_states, num_actions, num_options
    kh, kl = jax.random.split(key)
    pi_h = jax.random.dirichlet(kh, jnp.full((K,), concentration), shape=(S, K + 1))
    keep = jnp.concatenate([jnp.eye(K), jnp.zeros((1, K))])  # no "staying" from the start symbol
    pi_h = jnp.where(keep.sum(-1, keepdims=True) > 0, (1 - stickiness) * pi_h + stickiness * keep, pi_h)
    pi_l = jax.random.dirichlet(kl, jnp.full((A,), concentration), shape=(S, K))
    floor = lambda p: _log_normalise(jnp.maximum(p, 1e-30), 0.0)
    return TabularParams(floor(pi_h), floor(pi_l))


# ----------------------------------------------------------------------------------------
# E-step: gather the tables into forward-backward potentials.


def potentials(params: TabularParams, obs: Array, act: Array) -> tuple[Array, Array, Array]:
    """Per-trajectory inputs of `forward_backward`, for obs/act [..., T] (already sanitised).

    log_init[..., K]        = log pi_H(o_0 = k | s_0, start)
    log_trans[..., T, K, K] = log pi_H(o_t = j | s_t, o_{t-1} = i)   (row t = 0 unused)
    log_emit[..., T, K]     = log pi_L(a_t | s_t, o_t = k)
    """
    K = params.log_pi_l.shape[1]
    log_init = params.log_pi_h[obs[..., 0], K]
    log_trans = params.log_pi_h[obs, :K]
    log_emit = jnp.swapaxes(params.log_pi_l, 1, 2)[obs, act]
    return log_init, log_trans, log_emit


@partial(jax.jit, static_argnames=("smoother",))
def e_step(
    params: TabularParams, obs: Array, act: Array, mask: Array, smoother: Optional[Smoother] = None
) -> Posterior:
    """SPFFO E-step (docs/design.md section 2) on a batch: forward-backward vmapped over trajectories.

    obs, act: int [N, T]; mask: bool [N, T]. Returns the smoother's Posterior with a leading N
    axis: log_gamma [N, T, K] = log p(o_t | tau), log_xi [N, T, K, K] = log p(o_{t-1}, o_t | tau),
    log_likelihood [N] = log p(a | s) (0 for a trajectory with no valid step).
    """
    smoother = forward_backward if smoother is None else smoother
    obs, act, mask = _sanitise(obs, act, mask)
    log_init, log_trans, log_emit = potentials(params, obs, act)
    post = jax.vmap(smoother)(log_init, log_trans, log_emit, mask)
    # An all-padding row is "no data": it must add nothing to the likelihood whatever the smoother
    # returns for it.
    return post._replace(log_likelihood=jnp.where(mask.any(-1), post.log_likelihood, 0.0))


# ----------------------------------------------------------------------------------------
# M-step: closed form.


def expected_counts(
    posterior: Posterior, obs: Array, act: Array, mask: Array, num_states: int, num_actions: int, num_options: int
) -> SufficientStats:
    """Expected sufficient statistics of the complete-data likelihood (see SufficientStats).

    Scatter-adds (segment_sum) of gamma and xi over the visited (s, a) cells: O(N T K^2), no
    [N, T, S] one-hot.
    """
    S, A, K = num_states, num_actions, num_options
    obs, act, mask = _sanitise(obs, act, mask)
    # `where`, not multiply: padded posteriors are -inf by contract, but a NaN there must not leak.
    gamma = jnp.where(mask[..., None], jnp.exp(posterior.log_gamma), 0.0)  # [N, T, K]
    # xi_t couples steps t-1 and t; it counts only if both are valid, and never at t = 0.
    pair = jnp.concatenate([jnp.zeros_like(mask[:, :1]), mask[:, 1:] & mask[:, :-1]], axis=1)
    xi = jnp.where(pair[..., None, None], jnp.exp(posterior.log_xi), 0.0)  # [N, T, K, K]

    counts_l = jax.ops.segment_sum(
        gamma.reshape(-1, K), (obs * A + act).reshape(-1), num_segments=S * A
    )  # [S*A, K]
    counts_l = jnp.swapaxes(counts_l.reshape(S, A, K), 1, 2)
    trans = jax.ops.segment_sum(xi.reshape(-1, K * K), obs.reshape(-1), num_segments=S).reshape(S, K, K)
    start = jax.ops.segment_sum(gamma[:, 0], obs[:, 0], num_segments=S)  # [S, K]
    counts_h = jnp.concatenate([trans, start[:, None, :]], axis=1)
    return SufficientStats(counts_h, counts_l)


def m_step_from_counts(stats: SufficientStats, pseudocount: Union[float, Array] = 1e-2) -> TabularParams:
    """pi = (counts + c) / row-sum(counts + c); see `m_step` for the derivation."""
    return TabularParams(
        _log_normalise(stats.counts_h, pseudocount), _log_normalise(stats.counts_l, pseudocount)
    )


@partial(jax.jit, static_argnames=("num_states", "num_actions", "num_options"))
def m_step(
    posterior: Posterior,
    obs: Array,
    act: Array,
    mask: Array,
    num_states: int,
    num_actions: int,
    num_options: int,
    pseudocount: Union[float, Array] = 1e-2,
) -> TabularParams:
    """Closed-form SPFFO M-step: argmax_theta Q(theta) + log Dir(theta; 1 + c).

    Q (docs/design.md section 2), with gamma, xi the posteriors of the current parameters:
        Q = sum_{n,t,o} gamma_t(o) log pi_L(a_t | s_t, o)
          + sum_{n,t>=1,o',o} xi_t(o', o) log pi_H(o | s_t, o')
          + sum_{n,o} gamma_0(o) log pi_H(o | s_0, start).
    Grouping by table cell, Q = sum_{s,o',o} C_H[s,o',o] log pi_H(o|s,o') + sum_{s,o,a} C_L[s,o,a]
    log pi_L(a|s,o) with the expected counts C of `expected_counts`. A Dirichlet(1 + c) prior on
    every row adds sum c log pi (the pseudocount c). Lagrangian with one multiplier per row,
    enforcing sum_o pi_H(o|s,o') = 1 and sum_a pi_L(a|s,o) = 1:
        L = sum (C_H + c) log pi_H + sum (C_L + c) log pi_L
          - sum_{s,o'} lam_{s,o'} (sum_o pi_H(o|s,o') - 1) - sum_{s,o} mu_{s,o} (sum_a pi_L(a|s,o) - 1).
    Stationarity dL/dpi_H(o|s,o') = (C_H[s,o',o] + c) / pi_H(o|s,o') - lam_{s,o'} = 0 gives
    pi_H proportional to C_H + c, and the constraint fixes lam_{s,o'} = sum_o (C_H[s,o',o] + c):
        pi_H(o | s, o') = (sum_t xi_t(o', o)[s_t = s] + c) / (sum_t gamma_{t-1}(o')[s_t = s] + K c),
        pi_H(o | s, start) = (sum_n gamma_0(o)[s_0 = s] + c) / (sum_n [s_0 = s] + K c),
        pi_L(a | s, o) = (sum_t gamma_t(o)[s_t = s, a_t = a] + c) / (sum_t gamma_t(o)[s_t = s] + A c),
    using sum_o xi_t(o', o) = gamma_{t-1}(o') (so the row sum of C_H is that denominator; it is
    computed as the row sum, which normalises exactly in floating point). Each term is concave in
    its row, so this stationary point is the global maximiser. c > 0 (MAP) keeps an unvisited row
    uniform and every probability positive, so the next E-step never sees log 0; with c = 0 this is
    the maximum-likelihood M-step and an unvisited row is set uniform by convention.

    posterior: log_gamma [N, T, K], log_xi [N, T, K, K] (from `e_step`). Returns TabularParams.
    """
    stats = expected_counts(posterior, obs, act, mask, num_states, num_actions, num_options)
    return m_step_from_counts(stats, pseudocount)


def expected_complete_log_likelihood(params: TabularParams, stats: SufficientStats) -> Array:
    """Q(theta) = sum C_H log pi_H + sum C_L log pi_L (the EM bound, up to the posterior entropy)."""
    return jnp.sum(_xlogy(stats.counts_h, params.log_pi_h)) + jnp.sum(_xlogy(stats.counts_l, params.log_pi_l))


def log_prior(params: TabularParams, pseudocount: Union[float, Array]) -> Array:
    """log Dir(theta; 1 + c) up to a constant: c (sum log pi_H + sum log pi_L); 0 when c = 0."""
    total = jnp.sum(params.log_pi_h) + jnp.sum(params.log_pi_l)
    # With c = 0 the tables may hold log 0 = -inf; 0 * -inf must read as 0, not NaN.
    return jnp.where(pseudocount > 0, pseudocount * jnp.where(pseudocount > 0, total, 0.0), 0.0)


# ----------------------------------------------------------------------------------------
# EM.


@partial(jax.jit, static_argnames=("num_states", "num_actions", "num_options", "num_iters", "smoother"))
def _fit(init, obs, act, mask, tol, pseudocount, *, num_states, num_actions, num_options, num_iters, smoother):
    """EM from each restart's init (leading axis of `init`), then the best restart."""
    S, A, K = num_states, num_actions, num_options
    obs, act, mask = _sanitise(obs, act, mask)
    # tol is per valid step so that one setting suits any dataset size.
    min_gain = tol * jnp.maximum(mask.sum(), 1)

    def run(params):
        def _step(carry, i):
            params, prev_obj, done, n_run = carry
            post = e_step(params, obs, act, mask, smoother)
            ll = jnp.sum(post.log_likelihood)
            obj = ll + log_prior(params, pseudocount)
            # Freeze once the objective stops rising by min_gain: the history then stays flat and
            # the scan keeps one static length (vmappable over restarts), at the cost of idle work.
            # The extra last iteration only scores the final parameters (one E-step in the
            # program instead of two: half the compile time).
            done = done | (obj - prev_obj <= min_gain) | (i == num_iters)
            new = m_step(post, obs, act, mask, S, A, K, pseudocount)
            params = jax.tree.map(lambda n, o: jnp.where(done, o, n), new, params)
            return (params, obj, done, n_run + (~done).astype(jnp.int32)), (ll, obj)

        init = (params, jnp.asarray(-jnp.inf), jnp.asarray(False), jnp.asarray(0, jnp.int32))
        (params, _, _, n_run), (ll_hist, obj_hist) = lax.scan(_step, init, jnp.arange(num_iters + 1))
        return params, ll_hist[:-1], obj_hist[:-1], ll_hist[-1], obj_hist[-1], n_run

    params, ll_hist, obj_hist, ll, obj, n_run = jax.vmap(run)(init)
    best = jnp.argmax(jnp.where(jnp.isnan(obj), -jnp.inf, obj))
    pick = lambda x: x[best]
    return TabularResult(
        params=jax.tree.map(pick, params),
        log_likelihood_history=ll_hist[best],
        objective_history=obj_hist[best],
        log_likelihood=ll[best],
        num_iters_run=n_run[best],
        restart_objectives=obj,
        best_restart=best,
    )


def init_restarts(
    seed: int,
    num_states: int,
    num_actions: int,
    num_options: int,
    num_restarts: int = 1,
    concentration: float = 1.0,
    stickiness: float = 0.5,
) -> TabularParams:
    """`fit`'s initial parameters: `random_params` of key r of `split(PRNGKey(seed), R)`, stacked.

    Returns TabularParams with a leading [num_restarts] axis. Drawn one restart at a time by the
    jitted `random_params`, whose Dirichlet (gamma) sampler is slow to compile: this way it
    compiles once per (S, A, K), however many data shapes and restart counts are fitted.
    """
    keys = jax.random.split(jax.random.PRNGKey(seed), num_restarts)
    draws = [
        random_params(k, num_states, num_actions, num_options, concentration, stickiness) for k in keys
    ]
    return jax.tree.map(lambda *x: jnp.stack(x), *draws)


def fit(
    obs: Array,
    act: Array,
    mask: Array,
    num_states: int,
    num_actions: int,
    num_options: int,
    num_iters: int = 200,
    seed: int = 0,
    tol: Optional[float] = 1e-7,
    num_restarts: int = 1,
    pseudocount: float = 1e-2,
    init_concentration: float = 1.0,
    init_stickiness: float = 0.5,
    init: Optional[TabularParams] = None,
    smoother: Optional[Smoother] = None,
) -> TabularResult:
    """Tabular SPFFO by EM, theta_{i+1} = m_step(e_step(theta_i)), as one compiled program.

    obs, act: int [N, T]; mask: bool [N, T] (valid steps first).

    Restarts are a leading vmap axis over the whole EM run; each runs `num_iters` iterations
    under `lax.scan`, and the restart with the highest final objective (log-likelihood + log
    prior) is returned, because EM on a latent-option model has local optima.

    Initialisation (`init_restarts`, or `init` with a leading restart axis): random Dirichlet
    rows break the option symmetry that a uniform start would never leave, and a sticky pi_H
    (each option first keeps itself w.p. >= init_stickiness) starts EM among temporally
    extended options, which is what options are for. On the tests' option chain, EM from fully
    random pi_H rows (init_stickiness=0) reaches the global optimum from ~1 in 4 starts, from
    init_stickiness=0.5 from ~15 in 16. The init depends on (seed, S, A, K) only, never on the
    data's shape, so padding the data changes nothing.

    Stopping: once an iteration's objective gain is <= tol * (number of valid steps), the
    parameters are frozen for the rest of the scan (the history stays flat; the scan keeps
    its static length so restarts stay vmappable). tol=None runs every iteration.
    `pseudocount` is the M-step's Dirichlet MAP pseudocount (see `m_step`); 0 gives ML-EM.
    `smoother` swaps the E-step kernel, e.g. `inference.forward_backward_parallel`.
    """
    smoother = forward_backward if smoother is None else smoother
    obs, act = jnp.asarray(obs, jnp.int32), jnp.asarray(act, jnp.int32)
    mask = jnp.asarray(mask, bool)
    if obs.ndim != 2 or obs.shape != act.shape or obs.shape != mask.shape:
        raise ValueError(f"obs, act, mask must all be [N, T]; got {obs.shape}, {act.shape}, {mask.shape}")
    if init is None:
        init = init_restarts(seed, num_states, num_actions, num_options, num_restarts,
                             init_concentration, init_stickiness)
    expected = (num_states, num_options + 1, num_options), (num_states, num_options, num_actions)
    if init.log_pi_h.shape[1:] != expected[0] or init.log_pi_l.shape[1:] != expected[1]:
        raise ValueError(
            f"init tables must be [R, *{expected[0]}] and [R, *{expected[1]}]; "
            f"got {init.log_pi_h.shape} and {init.log_pi_l.shape}"
        )
    return _fit(
        init, obs, act, mask,
        jnp.asarray(-jnp.inf if tol is None else tol, jnp.float32),
        jnp.asarray(pseudocount, jnp.float32),
        num_states=num_states, num_actions=num_actions, num_options=num_options,
        num_iters=num_iters, smoother=smoother,
    )
