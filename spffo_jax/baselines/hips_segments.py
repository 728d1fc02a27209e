"""HIPS over one trajectory: the detector's segmentation decision process, its rewards and exact
expectations, greedy and sampled paths, and the training loss and held-out score built on them.

hips.py holds the method (its docstring says what each piece is for), the networks, the fit
and the policy; this module the recursions they run, each for one trajectory (vmapped there).
`cfg` is a hips.Config and `model` a hips.HIPSNets throughout (its methods named, as flax allows,
since hips.py imports this module).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from spffo_jax.data import DemoBatch
from spffo_jax.spffo.models import Normalizer, gaussian_log_prob

if TYPE_CHECKING:  # annotations only: hips.py imports this module
    from spffo_jax.baselines.hips import Config, HIPSNets

_NEG = -1e9  # masked logit: finite, so an all-masked row gives zeros, not NaN gradients


def _future(x: jax.Array, horizon: int) -> jax.Array:
    """[T, ...] -> [T, H, ...] with out[i, j-1] = x[min(i+j, T-1)]."""
    idx = jnp.minimum(jnp.arange(x.shape[0])[:, None] + jnp.arange(1, horizon + 1)[None, :], x.shape[0] - 1)
    return x[idx]


class Detector(NamedTuple):
    """The detector's decisions for one trajectory of horizon T, H candidates per start.

    Index [i, j-1] is the candidate segment [i, i+j) with subgoal s_{i+j}; the segment that
    ends at L-1 also holds step L-1 (see the module docstring).
    """

    log_p: jax.Array  # [T, H] log d_xi(i+j | s_i), -1e9 where not a candidate
    p: jax.Array  # [T, H] its probabilities, 0 where not a candidate
    future: jax.Array  # [T, H, ds] s_{min(i+j, T-1)}
    length: jax.Array  # [] L


def detector(cfg: Config, model: HIPSNets, params, ns: jax.Array, mask: jax.Array) -> Detector:
    """ns [T, ds] normalised observations, mask [T] (a valid prefix of length L)."""
    num_steps, horizon = ns.shape[0], cfg.max_segment_length
    length = jnp.sum(mask).astype(jnp.int32)
    fut = _future(ns, horizon)
    i = jnp.arange(num_steps)[:, None]
    j = jnp.arange(1, horizon + 1)[None, :]
    # Ends inside the trajectory, at least min_segment_length away unless it is the last state.
    cand = (i + j <= length - 1) & ((j >= cfg.min_segment_length) | (i + j == length - 1))
    logits = model.apply(params, jnp.broadcast_to(ns[:, None], fut.shape), fut, method="detector")
    log_p = jnp.where(cand, jax.nn.log_softmax(jnp.where(cand, logits, _NEG), -1), _NEG)
    return Detector(log_p, jnp.where(cand, jnp.exp(log_p), 0.0), fut, length)


def _subgoal(model: HIPSNets, params, s, g):
    """Encode, quantise, decode: (code [...], decoded subgoal [..., ds]) as the policy sees it."""
    _, code, e = model.apply(params, s, g, method="quantize")
    return code, model.apply(params, e, s, method="decode")


def segment_rewards(cfg: Config, model: HIPSNets, params, ns, act, det: Detector) -> jax.Array:
    """[T, H] r(i, i+j) = sum over the segment's steps of log pi(a_t | s_t, decoded subgoal) - alpha.

    The decoded subgoal of a segment depends on its start, so every (start, offset, end)
    triple is evaluated: O(T H^2) policy evaluations. The VQ-VAE gets no gradient from here.
    """
    num_steps, horizon = ns.shape[0], cfg.max_segment_length
    _, sub = _subgoal(model, params, jnp.broadcast_to(ns[:, None], det.future.shape), det.future)
    sub = jax.lax.stop_gradient(sub)  # [T(i), H(j), ds]
    # The (offset m, length j) pairs a segment can hold: m < j, and m = j for the segment
    # ending at L-1, which also holds step L-1. Static, so only these are evaluated.
    m_idx, j_idx = np.array([(m, j) for j in range(1, horizon + 1) for m in range(j + 1)]).T
    t = jnp.minimum(jnp.arange(num_steps)[:, None] + m_idx[None, :], num_steps - 1)  # [T, P]
    mean, log_std = model.apply(params, ns[t], sub[:, j_idx - 1], method="low")
    ll = gaussian_log_prob(act[t], mean, log_std)  # [T(i), P]
    i = jnp.arange(num_steps)[:, None]
    holds = (m_idx < j_idx)[None, :] | ((m_idx == j_idx)[None, :] & (i + j_idx[None, :] == det.length - 1))
    to_j = jnp.asarray(j_idx[:, None] == np.arange(1, horizon + 1)[None, :], ll.dtype)  # [P, H]
    reward = jnp.where(holds, ll, 0.0) @ to_j - cfg.segment_penalty
    return jnp.where(det.p > 0, reward, 0.0)


def expected_return(p: jax.Array, reward: jax.Array, length: jax.Array) -> jax.Array:
    """J = E_{tau ~ d_xi}[sum_k r_k] from p, reward [T, H] by the backward recursion over segment
    starts (module docstring); 0 when L = 1 (no segment to choose)."""
    horizon = p.shape[1]

    def body(buf, i):  # buf[k] = V(i+1+k)
        v = jnp.where(i < length - 1, jnp.sum(p[i] * (reward[i] + buf)), 0.0)
        return jnp.concatenate([v[None], buf[:-1]]), None

    buf, _ = jax.lax.scan(body, jnp.zeros(horizon), jnp.arange(p.shape[0])[::-1])
    return buf[0]


def start_probabilities(p: jax.Array, length: jax.Array) -> jax.Array:
    """[T] P(a segment starts at i) under d_xi with probabilities p [T, H] (forward recursion); 0 from L-1 on."""
    horizon = p.shape[1]

    def body(acc, i):  # acc[k] = probability mass arriving at i+k
        p_i = jnp.where(i < length - 1, acc[0], 0.0)
        acc = acc.at[1:].add(p_i * p[i])
        return jnp.concatenate([acc[1:], jnp.zeros(1)]), p_i

    _, starts = jax.lax.scan(body, jnp.zeros(horizon + 1).at[0].set(1.0), jnp.arange(p.shape[0]))
    return starts


class Path(NamedTuple):
    """One segmentation, per step t: its segment's start and subgoal index."""

    start: jax.Array  # [T] int32
    goal: jax.Array  # [T] int32, <= L-1; the last segment's subgoal is s_{L-1}, and holds step L-1
    is_start: jax.Array  # [T] bool, a segment starts at t (t < L-1)


def decode_path(log_p: jax.Array, length: jax.Array, key: jax.Array | None = None) -> Path:
    """The detector's segmentation from t = 0: argmax j at each start (key None) or j sampled."""
    num_steps = log_p.shape[0]
    if key is None:
        choice = jnp.argmax(log_p, -1)
    else:
        choice = jax.random.categorical(key, log_p, axis=-1)  # one draw per possible start

    def body(c, t):
        start, end = c
        new = (t == end) & (t < length - 1)
        start = jnp.where(new, t, start)
        end = jnp.where(new, t + 1 + choice[t], end)
        return (start, end), (start, end, new)

    zero = jnp.zeros((), jnp.int32)
    _, (start, goal, is_start) = jax.lax.scan(body, (zero, zero), jnp.arange(num_steps, dtype=jnp.int32))
    return Path(start, goal, is_start)


def _path_log_likelihood(model: HIPSNets, params, ns, act, path: Path):
    """(codes [T], decoded subgoals [T, ds], log pi(a_t | s_t, decoded subgoal of t's segment) [T])."""
    code, sub = _subgoal(model, params, ns[path.start], ns[path.goal])
    mean, log_std = model.apply(params, ns, jax.lax.stop_gradient(sub), method="low")
    return code, sub, gaussian_log_prob(act, mean, log_std)


def _vq_terms(cfg: Config, model: HIPSNets, params, s, g):
    """Per pair (s_i, s_g): VQ-VAE loss (van den Oord et al. eq. 3) and log p_psi(code | s_i)."""
    z_e, code, e = model.apply(params, s, g, method="quantize")
    z_q = z_e + jax.lax.stop_gradient(e - z_e)  # straight-through
    recon = model.apply(params, z_q, s, method="decode")
    vq = (jnp.sum((recon - g) ** 2, -1) + jnp.sum((jax.lax.stop_gradient(z_e) - e) ** 2, -1)
          + cfg.commitment * jnp.sum((z_e - jax.lax.stop_gradient(e)) ** 2, -1))
    log_prior = model.apply(params, s, method="prior")
    return vq, jnp.take_along_axis(log_prior, code[..., None], -1)[..., 0]


def _single_step_log_likelihood(model, params, ns, act, length):
    """log pi of the one step of an L = 1 trajectory (its own state as subgoal), else 0."""
    _, sub = _subgoal(model, params, ns[0], ns[0])
    mean, log_std = model.apply(params, ns[0], jax.lax.stop_gradient(sub), method="low")
    return jnp.where(length == 1, gaussian_log_prob(act[0], mean, log_std), 0.0)


def _exact_terms(cfg, model, params, ns, act, mask):
    """(J, VQ loss sum, prior log-lik sum, pair weight sum, 0) of one trajectory, weights = P(segment)."""
    det = detector(cfg, model, params, ns, mask)
    reward = segment_rewards(cfg, model, params, ns, act, det)
    objective = expected_return(det.p, reward, det.length) + _single_step_log_likelihood(model, params, ns, act,
                                                                                           det.length)
    w = jax.lax.stop_gradient(start_probabilities(det.p, det.length)[:, None] * det.p)  # P(segment [i, i+j))
    vq, prior_ll = _vq_terms(cfg, model, params, jnp.broadcast_to(ns[:, None], det.future.shape), det.future)
    return objective, jnp.sum(w * vq), jnp.sum(w * prior_ll), jnp.sum(w), jnp.zeros(())


def _reinforce_terms(cfg, model, params, ns, act, mask, key):
    """The same five terms for one sampled segmentation; the objective's gradient is the paper's
    update: maximum likelihood for pi_theta, REINFORCE with a baseline for d_xi."""
    det = detector(cfg, model, params, ns, mask)
    path = decode_path(jax.lax.stop_gradient(det.log_p), det.length, key)
    t = jnp.arange(ns.shape[0])
    _, _, step_ll = _path_log_likelihood(model, params, ns, act, path)
    step_ll = jnp.where(mask, step_ll, 0.0)
    # Segment rewards sit at their start; discounted returns run backwards over segments.
    r = jnp.zeros(ns.shape[0]).at[path.start].add(jax.lax.stop_gradient(step_ll))
    r = jnp.where(path.is_start, r - cfg.segment_penalty, 0.0)

    def back(g, x):
        r_t, new = x
        g = jnp.where(new, r_t + cfg.discount * g, g)
        return g, g

    _, returns = jax.lax.scan(back, jnp.zeros(()), (r[::-1], path.is_start[::-1]))
    returns = returns[::-1]
    baseline = model.apply(params, ns, method="value")
    j_idx = jnp.clip(path.goal - path.start - 1, 0, cfg.max_segment_length - 1)
    score = det.log_p[t, j_idx] * jax.lax.stop_gradient(returns - baseline)
    detector_term = jnp.sum(jnp.where(path.is_start, score, 0.0))
    value_loss = jnp.sum(jnp.where(path.is_start, _smooth_l1(baseline - jax.lax.stop_gradient(returns)), 0.0))
    w = path.is_start.astype(jnp.float32)
    vq, prior_ll = _vq_terms(cfg, model, params, ns, ns[path.goal])
    return jnp.sum(step_ll) + detector_term, jnp.sum(w * vq), jnp.sum(w * prior_ll), jnp.sum(w), value_loss


def _smooth_l1(x):
    ax = jnp.abs(x)
    return jnp.where(ax < 1.0, 0.5 * x**2, ax - 0.5)


def _inputs(normalizer: Normalizer, b: DemoBatch):
    """Normalised observations and actions [B, T, .], zero on padding: padding may hold NaN
    (data/demonstrations.py), and every candidate segment touches padded steps before it is masked."""
    valid = b.mask[..., None]
    return jnp.where(valid, normalizer(b.obs), 0.0), jnp.where(valid, b.act, 0.0)


def training_loss(cfg: Config, model: HIPSNets, params, normalizer: Normalizer, b: DemoBatch,
                  key: jax.Array | None = None) -> jax.Array:
    """Loss of a batch [B, T]: -(policy and detector objective) per valid step, plus the VQ-VAE,
    prior and (reinforce only) baseline losses per segment. `key` draws the sampled
    segmentations of the reinforce estimator (one per trajectory)."""
    ns, act = _inputs(normalizer, b)
    b = b._replace(act=act)
    if cfg.detector_gradient == "exact":
        terms = jax.vmap(lambda o, a, m: _exact_terms(cfg, model, params, o, a, m))(ns, b.act, b.mask)
    else:
        if key is None:
            raise ValueError("detector_gradient='reinforce' samples segmentations: training_loss needs a key")
        keys = jax.random.split(key, b.obs.shape[0])
        terms = jax.vmap(lambda o, a, m, k: _reinforce_terms(cfg, model, params, o, a, m, k))(ns, b.act, b.mask, keys)
    objective, vq, prior_ll, pairs, value_loss = (jnp.sum(x) for x in terms)
    steps = jnp.maximum(jnp.sum(b.mask), 1)
    pairs = jnp.maximum(pairs, 1e-6)
    return (-objective / steps + cfg.vq_weight * vq / pairs - cfg.prior_weight * prior_ll / pairs
            + cfg.value_weight * value_loss / pairs)


def _greedy(cfg: Config, model: HIPSNets, params, ns, act, mask):
    """One trajectory's greedy segmentation (Path), codes [T], decoded subgoals [T, ds], log pi [T]."""
    det = detector(cfg, model, params, ns, mask)
    path = decode_path(det.log_p, det.length)
    return (path, *_path_log_likelihood(model, params, ns, act, path))


def heldout_log_likelihood(cfg: Config, model: HIPSNets, params, normalizer: Normalizer, batch: DemoBatch) -> jax.Array:
    """Mean over valid steps of log pi(a_t | s_t, decoded subgoal of the detector's greedy segment)."""
    ns, act = _inputs(normalizer, batch)
    _, _, _, ll = jax.vmap(lambda o, a, m: _greedy(cfg, model, params, o, a, m))(ns, act, batch.mask)
    return jnp.sum(jnp.where(batch.mask, ll, 0.0)) / jnp.maximum(jnp.sum(batch.mask), 1)
