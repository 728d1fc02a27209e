"""Tabular SPFFO against a known model: trajectories sampled from given tables (`sample`), and
learned options matched to the true ones (`match_options`, `relabel_options`), which EM finds
only up to a relabelling. The model, EM and its pieces are in tabular.py.
"""

from __future__ import annotations

from functools import partial
from typing import Callable, Optional, Union

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from spffo_jax.evaluation.metrics import option_recovery
from spffo_jax.spffo.tabular import Array, TabularParams


def sample(
    key: Array,
    params: TabularParams,
    transition: Union[Array, Callable[[Array, Array, Array], Array]],
    num_trajectories: int,
    horizon: int,
    init_state_probs: Optional[Array] = None,
) -> tuple[Array, Array, Array]:
    """Roll out the generative model: vmap over trajectories of a `lax.scan` over time.

    s_0 ~ init_state_probs (uniform by default); for t = 0..T-1:
        o_t ~ pi_H(. | s_t, o_{t-1})  (o_{-1} = start),  a_t ~ pi_L(. | s_t, o_t),
        s_{t+1} ~ P(. | s_t, a_t).
    transition: probabilities [S, A, S], or a rule `(key, s, a) -> s_next` on int scalars
    (a jittable, hashable function; each new one compiles once).
    Returns obs, act, opt: int32 [num_trajectories, horizon].
    """
    num_states = params.log_pi_h.shape[0]
    if init_state_probs is None:
        init_state_probs = jnp.full((num_states,), 1.0 / num_states)
    rule, table = (transition, None) if callable(transition) else (None, jnp.asarray(transition))
    return _sample(key, params, table, jnp.asarray(init_state_probs), rule=rule,
                   num_trajectories=num_trajectories, horizon=horizon)


@partial(jax.jit, static_argnames=("rule", "num_trajectories", "horizon"))
def _sample(key, params, table, init_state_probs, *, rule, num_trajectories, horizon):
    num_options = params.log_pi_h.shape[-1]
    if rule is None:
        log_table = jnp.log(table)
        rule = lambda k, s, a: jax.random.categorical(k, log_table[s, a])

    def rollout(key):
        k0, kt = jax.random.split(key)

        def _step(carry, k):
            s, o_prev = carry
            ko, ka, ks = jax.random.split(k, 3)
            o = jax.random.categorical(ko, params.log_pi_h[s, o_prev])
            a = jax.random.categorical(ka, params.log_pi_l[s, o])
            return (rule(ks, s, a).astype(jnp.int32), o.astype(jnp.int32)), (s, a, o)

        s0 = jax.random.categorical(k0, jnp.log(init_state_probs)).astype(jnp.int32)
        start = jnp.asarray(num_options, jnp.int32)  # o_{-1}: the start row of pi_H
        _, (obs, act, opt) = lax.scan(_step, (s0, start), jax.random.split(kt, horizon))
        return obs, act, opt

    obs, act, opt = jax.vmap(rollout)(jax.random.split(key, num_trajectories))
    return obs.astype(jnp.int32), act.astype(jnp.int32), opt.astype(jnp.int32)


def match_options(true_opt, pred_opt, mask, num_options: int) -> tuple[np.ndarray, float]:
    """Best relabelling of learned options onto true ones (`metrics.option_recovery`'s matching).

    Returns perm (int [K], learned option j <-> true option perm[j]) maximising the agreement
    sum_{valid n,t} [perm[pred_opt] = true_opt], and that accuracy in [0, 1]. Options that never
    occur on a valid step get the true labels left over, so perm is always a permutation.
    """
    rec = option_recovery(pred_opt, true_opt, mask)
    perm = np.full(num_options, -1)
    for option, mode in rec["mapping"].items():
        perm[option] = mode
    leftover = iter(sorted(set(range(num_options)) - set(perm.tolist())))
    perm = np.array([p if p >= 0 else next(leftover) for p in perm])
    return perm, rec["accuracy"]


def relabel_options(params: TabularParams, perm) -> TabularParams:
    """Rename option j as perm[j]: new_pi_H[s, perm[i], perm[j]] = pi_H[s, i, j] (start row stays
    the start row), new_pi_L[s, perm[j], a] = pi_L[s, j, a]."""
    perm = np.asarray(perm)
    K = perm.shape[0]
    inv = np.argsort(perm)
    inv_rows = np.append(inv, K)
    return TabularParams(params.log_pi_h[:, inv_rows][:, :, inv], params.log_pi_l[:, inv])
