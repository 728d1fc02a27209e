"""HIPS: subgoal detection, a VQ-VAE over subgoals and a subgoal-conditioned policy
(Kujanpää, Pajarinen, Ilin, "Hierarchical Imitation Learning with Vector Quantized Models",
ICML 2023), as an offline baseline for continuous control.

The paper's four learned components, and what this module does with each:

1. Detector d_xi(s_g | s_i). From a segment start i it scores every candidate subgoal
   s_{i+j}, j = 1..H, with a network of the pair (s_i, s_{i+j}) and a softmax over the
   candidates (as in the authors' code, reinforce.py); i+j starts the next segment. A
   segmentation tau = (i_0 = 0 < i_1 < ...) is an episode of that decision process, rewarded
   per segment k by how predictable its actions are given its subgoal, less a penalty alpha
   per segment (the paper's reward; their reinforce.py: r = -loss - alpha):

       r_k = sum_{t = i_k}^{i_{k+1} - 1} log pi_theta(a_t | s_t, g_k) - alpha.

   Default (`detector_gradient="reinforce"`), as the paper: tau is sampled from d_xi, d_xi is
   updated by REINFORCE on the discounted returns of its decisions (gamma = 0.99, their code)
   against a learned baseline v_phi(s_i) fitted with a smooth-L1 loss (their code; their
   baseline is per candidate, ours per state so that the estimator stays unbiased), and
   pi_theta by maximum likelihood on the sampled segmentation, each step drawing its samples
   with the step's own key from the host loop.
   Option `detector_gradient="exact"` (ours) maximises the same objective, undiscounted,
   J = E_{tau ~ d_xi}[sum_k r_k], with its exact gradient instead of a sampled one: the
   reward is additive over segments and a segment depends only on its two ends, so J is a
   backward recursion over segment starts (a semi-Markov dynamic program),

       V(i) = sum_j d_xi(i+j | s_i) [r(i, i+j) + V(i+j)],   V(L-1) = 0,   J = V(0),

   and autodiff through it gives grad_xi J (what REINFORCE estimates, without its variance)
   and grad_theta J = E_tau[grad_theta sum_t log pi_theta] (the maximum-likelihood update, in
   expectation). It costs O(T H^2) policy evaluations per trajectory against O(T), so it is
   an option, not the default; tests/test_hips.py checks the recursion against enumeration.

2. VQ-VAE q(e | s_g, s_i), p(s_g | e, s_i). The encoder maps (s_i, s_g) to z_e, quantised to
   the nearest of K codebook vectors e; the decoder reconstructs s_g from (e, s_i). Loss of
   van den Oord et al. (2017, eq. 3), with the straight-through estimator:

       ||s_g - s_hat_g||^2 + ||sg[z_e] - e||^2 + beta ||z_e - sg[e]||^2,   beta = 0.25 (theirs).

   The codebook is learned by that codebook term, not by an exponential moving average: an
   EMA update needs state outside the optimiser, which the shared Adam learner
   (baselines/_fit.py) does not carry.
3. Low-level policy pi_theta(a | s, g): a Gaussian MLP as `bc.GaussianPolicy` on (s, g - s).
   Changed from the paper: g is the segment's subgoal state passed through the VQ-VAE
   (encode, quantise, decode; no gradient into the VQ-VAE), in training as at test time,
   where the authors' code trains on the raw subgoal state (utils.get_acts) and only the
   search uses decoded ones. Why: a raw future state of a continuous system gives the
   action away (for the step before the subgoal, s_{t+1} - s_t nearly determines a_t), the
   policy learns to read it off, and then fails on decoded subgoals, which are only
   approximately right. Trained on raw subgoals (a three-mode `synthetic.switching_linear`
   problem, 300 epochs), its held-out log-likelihood per step rose to +1.3 given the raw
   subgoals while it fell to -4.5, the untrained level, given the decoded ones. In the
   paper's discrete puzzles a decoded subgoal is the exact state, so there the two agree.
4. Prior p_psi(e | s_i): cross-entropy on the codes of the detector's segments (their
   prior.py); at test time it generates the subgoals.

Adapted for continuous control:

* Test time. The paper searches over generated subgoals with PHS*/A* (a learned dynamics
  model, a value or distance heuristic, the puzzle's goal test). In continuous control there
  is no goal test to search for, and `envs.rollout` runs a policy as one jitted scan with a
  fixed-shape carry, where no tree search fits. So the high level is the prior's most likely
  code, decoded into a subgoal, followed by the low-level mean action; a new subgoal is
  generated when the current one is reached (RMS distance in normalised observation units
  below `reach_tolerance`) or after `max_segment_length` steps, the longest segment the
  detector can produce.
* One training program. The paper trains in stages (detector and policy; then the VQ-VAE on
  the detector's segments; then the prior on the VQ-VAE's codes). Here all are trained
  together, by Adam under the shared host loop like every baseline, with stop-gradients between the
  stages: the VQ-VAE and the prior see the detector's current segments (sampled, or in
  exact mode every candidate weighted by its probability under d_xi), and no gradient flows
  from a later stage into an earlier one.
* Demonstrations have no state after their last valid step, so segment ends are chosen in
  1..L-1 and the segment ending at L-1 also holds step L-1 (subgoal s_{L-1}).
* All networks see normalised observations (`Normalizer`, as the other baselines); subgoals
  are stored and compared in normalised units.

Held-out score (`heldout_log_likelihood`: the selection score on the validation split, and the
held-out and test log-likelihood of the result): the log-likelihood per valid step of a
split's actions under pi_theta, on the detector's greedy segmentation
(argmax j from each start), each segment's subgoal passed through the VQ-VAE as in training
and at test time. Like the other baselines' numbers it scores actions only, but it is
*conditional* on the detector's subgoals, which look at future states (through log2 K bits
per segment): it bounds what the prior-driven policy can do, it is not a marginal likelihood.

Defaults and their sources: max_segment_length H = 10 and alpha = 0.1 (their reinforce.py
defaults), codebook_size K = 64 (their prior.py default), beta = 0.25 (van den Oord et al.),
gamma = 0.99 and the unweighted sum of the detector's policy and value losses (their
reinforce.py); learning rate, batch, epochs, clipping, patience and split as `bc.Config`
(the optimiser every baseline shares; their code uses Adam at 1e-3 and clips the detector's
gradients at 0.5); min_segment_length 1 (their code's candidate set); code_dim, hidden sizes,
the VQ-VAE and prior loss weights, the codebook initialisation and reach_tolerance are ours.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from spffo_jax.baselines import _fit
from spffo_jax.baselines.bc import GaussianPolicy
from spffo_jax.data import DemoBatch, Demonstrations
from spffo_jax.spffo.models import MLP, Normalizer, gaussian_log_prob
from spffo_jax.training import split as splits
from spffo_jax.training.result import FitResult

_NEG = -1e9  # masked logit: finite, so an all-masked row gives zeros, not NaN gradients


@dataclasses.dataclass(frozen=True)
class Config(_fit.TrainConfig):
    codebook_size: int = 64  # K, their prior.py
    code_dim: int = 16  # ours (theirs 128, for images)
    min_segment_length: int = 1  # their reinforce.py: candidates j = 1..H
    max_segment_length: int = 10  # H, their reinforce.py
    segment_penalty: float = 0.1  # alpha, their reinforce.py
    commitment: float = 0.25  # beta, van den Oord et al. (2017)
    vq_weight: float = 1.0  # ours
    prior_weight: float = 1.0  # ours (their prior.py adds its cross-entropies unweighted)
    detector_gradient: str = "reinforce"  # the paper's estimator, or "exact" (ours; module docstring)
    discount: float = 0.99  # gamma of "reinforce", their reinforce.py
    value_weight: float = 1.0  # baseline loss of "reinforce", their reinforce.py (unweighted sum)
    reach_tolerance: float = 0.1  # ours: RMS distance, normalised units, at which a subgoal counts as reached

    def __post_init__(self):
        super().__post_init__()

        def need(ok, field, what):
            if not ok:
                raise ValueError(f"hips.Config.{field} {what}, got {getattr(self, field)!r}")

        need(self.codebook_size >= 1, "codebook_size", "must be >= 1")
        need(self.code_dim >= 1, "code_dim", "must be >= 1")
        need(self.max_segment_length >= 1, "max_segment_length", "must be >= 1")
        need(1 <= self.min_segment_length <= self.max_segment_length, "min_segment_length",
             f"must be in [1, max_segment_length = {self.max_segment_length}]")
        need(self.segment_penalty >= 0, "segment_penalty", "must be >= 0")
        need(self.commitment >= 0, "commitment", "must be >= 0")
        need(self.detector_gradient in ("exact", "reinforce"), "detector_gradient", "must be 'exact' or 'reinforce'")
        need(0 < self.discount <= 1, "discount", "must be in (0, 1]")
        need(self.reach_tolerance >= 0, "reach_tolerance", "must be >= 0")
        for field in ("vq_weight", "prior_weight", "value_weight"):
            need(getattr(self, field) >= 0, field, "must be >= 0")


class HIPSNets(nn.Module):
    """Detector, value baseline, low-level policy, VQ-VAE and prior, over normalised observations.

    Methods take arrays with any leading shape [...]: `detector(s, g) -> [...]` logits,
    `value(s) -> [...]`, `low(s, g) -> (mean, log_std) [..., da]`, `quantize(s, g) ->
    (z_e [..., dc], code [...], e [..., dc])`, `decode(z, s) -> s_g [..., ds]`,
    `prior(s) -> log p(code | s) [..., K]`.
    """

    obs_dim: int
    act_dim: int
    hidden_sizes: Sequence[int] = (64, 64)
    codebook_size: int = 64
    code_dim: int = 16

    def setup(self):
        hs = tuple(self.hidden_sizes)
        # Small last layers: the detector starts uniform over segment lengths, the prior over codes.
        self.detector_net = MLP(hs, 1, out_scale=0.01)
        self.value_net = MLP(hs, 1)
        self.low_net = GaussianPolicy(self.act_dim, hs)
        self.encoder = MLP(hs, self.code_dim)
        self.decoder = MLP(hs, self.obs_dim)
        self.prior_net = MLP(hs, self.codebook_size, out_scale=0.01)
        # Unit-scale codes, like the encoder's outputs at init, so that many codes are nearest
        # to something from the start (the usual uniform(+-1/K) init leaves most of them dead).
        self.codebook = self.param("codebook", nn.initializers.normal(1.0), (self.codebook_size, self.code_dim))

    def detector(self, s, g):
        return self.detector_net(jnp.concatenate([s, g - s], -1))[..., 0]

    def value(self, s):
        return self.value_net(s)[..., 0]

    def low(self, s, g):
        return self.low_net(jnp.concatenate([s, g - s], -1))

    def quantize(self, s, g):
        z_e = self.encoder(jnp.concatenate([s, g - s], -1))
        dist = jnp.sum((z_e[..., None, :] - self.codebook) ** 2, -1)
        code = jnp.argmin(dist, -1)
        return z_e, code, self.codebook[code]

    def decode(self, z, s):
        # The decoder predicts the displacement s_g - s_i: subgoals lie near their start.
        return s + self.decoder(jnp.concatenate([z, s], -1))

    def embed(self, code):
        return self.codebook[code]

    def prior(self, s):
        return jax.nn.log_softmax(self.prior_net(s), -1)

    def __call__(self, s, g):
        _, _, e = self.quantize(s, g)
        return self.detector(s, g), self.value(s), self.low(s, g), self.decode(e, s), self.prior(s)


def _model(cfg: Config, obs_dim: int, act_dim: int) -> HIPSNets:
    return HIPSNets(obs_dim, act_dim, tuple(cfg.hidden_sizes), cfg.codebook_size, cfg.code_dim)


# ----------------------------------------------------------------------------- one trajectory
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
    logits = model.apply(params, jnp.broadcast_to(ns[:, None], fut.shape), fut, method=HIPSNets.detector)
    log_p = jnp.where(cand, jax.nn.log_softmax(jnp.where(cand, logits, _NEG), -1), _NEG)
    return Detector(log_p, jnp.where(cand, jnp.exp(log_p), 0.0), fut, length)


def _subgoal(model: HIPSNets, params, s, g):
    """Encode, quantise, decode: (code [...], decoded subgoal [..., ds]) as the policy sees it."""
    _, code, e = model.apply(params, s, g, method=HIPSNets.quantize)
    return code, model.apply(params, e, s, method=HIPSNets.decode)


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
    mean, log_std = model.apply(params, ns[t], sub[:, j_idx - 1], method=HIPSNets.low)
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
    mean, log_std = model.apply(params, ns, jax.lax.stop_gradient(sub), method=HIPSNets.low)
    return code, sub, gaussian_log_prob(act, mean, log_std)


def _vq_terms(cfg: Config, model: HIPSNets, params, s, g):
    """Per pair (s_i, s_g): VQ-VAE loss (van den Oord et al. eq. 3) and log p_psi(code | s_i)."""
    z_e, code, e = model.apply(params, s, g, method=HIPSNets.quantize)
    z_q = z_e + jax.lax.stop_gradient(e - z_e)  # straight-through
    recon = model.apply(params, z_q, s, method=HIPSNets.decode)
    vq = (jnp.sum((recon - g) ** 2, -1) + jnp.sum((jax.lax.stop_gradient(z_e) - e) ** 2, -1)
          + cfg.commitment * jnp.sum((z_e - jax.lax.stop_gradient(e)) ** 2, -1))
    log_prior = model.apply(params, s, method=HIPSNets.prior)
    return vq, jnp.take_along_axis(log_prior, code[..., None], -1)[..., 0]


def _single_step_log_likelihood(model, params, ns, act, length):
    """log pi of the one step of an L = 1 trajectory (its own state as subgoal), else 0."""
    _, sub = _subgoal(model, params, ns[0], ns[0])
    mean, log_std = model.apply(params, ns[0], jax.lax.stop_gradient(sub), method=HIPSNets.low)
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
    baseline = model.apply(params, ns, method=HIPSNets.value)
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


# ------------------------------------------------------------------------------------- fit


def fit(ds: Demonstrations, cfg: Config = Config(), seeds: Sequence[int] = (0,), evaluate=None,
        evaluate_every: int | None = None, progress: bool = False, **run) -> FitResult:
    """Fit HIPS for every seed at once (seeds vmapped), early stopping on the validation score.

    `evaluate(epoch, params)` as in `bc.fit`.
    """
    seeds = tuple(int(s) for s in seeds)
    split = splits.of(ds, cfg)
    train = ds.subset(split.train).to_jax()
    normalizer = Normalizer.fit(train.obs, train.mask)
    model = _model(cfg, ds.obs_dim, ds.act_dim)

    def init(key):
        zeros = jnp.zeros((1, ds.obs_dim))
        return model.init(key, zeros, zeros)

    return _fit.fit("hips", cfg, ds, seeds, train, init, lambda p, b, key: training_loss(cfg, model, p, normalizer, b, key),
                    lambda p, batch: heldout_log_likelihood(cfg, model, p, normalizer, batch), normalizer, split,
                    desc="HIPS", evaluate=evaluate, evaluate_every=evaluate_every, progress=progress, **run)


def _result_model(result: FitResult) -> HIPSNets:
    return _model(result.cfg, int(result.normalizer.mean.shape[-1]), result.act_dim)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _greedy_all(cfg: Config, model: HIPSNets, params, normalizer: Normalizer, batch: DemoBatch):
    ns, act = _inputs(normalizer, batch)
    return jax.vmap(lambda o, a, m: _greedy(cfg, model, params, o, a, m))(ns, act, batch.mask)


def _greedy_batch(result: FitResult, ds: Demonstrations, seed_index: int):
    params = jax.tree.map(lambda x: x[seed_index], result.params)
    return _greedy_all(result.cfg, _result_model(result), params, result.normalizer, ds.to_jax())


def segment(result: FitResult, ds: Demonstrations, seed_index: int = 0) -> jax.Array:
    """Per-step code labels [N, T] (int32): the VQ code of each step's segment, (s_start, s_subgoal)
    of the detector's greedy segmentation; -1 on padding. Score with `metrics.option_recovery`."""
    _, code, _, _ = _greedy_batch(result, ds, seed_index)
    return jnp.where(jnp.asarray(ds.mask), code, -1).astype(jnp.int32)


def boundaries(result: FitResult, ds: Demonstrations, seed_index: int = 0) -> jax.Array:
    """bool [N, T]: a detected segment starts at step t (t = 0 included when L > 1; segments
    start at t < L-1 only, so False at t >= L-1 and on padding)."""
    path, _, _, _ = _greedy_batch(result, ds, seed_index)
    return path.is_start & jnp.asarray(ds.mask)


# ---------------------------------------------------------------------------------- policy
class Carry(NamedTuple):
    subgoal: jax.Array  # [ds] float32, normalised units
    steps: jax.Array  # int32: steps taken towards it; -1 before the first subgoal
    code: jax.Array  # int32: its code


def make_policy(result: FitResult):
    """(params of seed 0, init_carry, policy_fn(params, carry, obs[ds], key) -> (mean action, carry)).

    At a replanning step (first step, subgoal reached within `reach_tolerance`, or
    `max_segment_length` steps spent on it) the subgoal becomes decode(argmax_e p_psi(e | s), s);
    the action is the mean of pi_theta(. | s, subgoal). Deterministic; the key is unused.
    """
    model, cfg = _result_model(result), result.cfg
    obs_dim = int(result.normalizer.mean.shape[-1])

    def init_carry():
        return Carry(jnp.zeros(obs_dim, jnp.float32), jnp.asarray(-1, jnp.int32), jnp.asarray(-1, jnp.int32))

    def policy_fn(params, carry, obs, key):
        ns = result.normalizer(obs)
        code = jnp.argmax(model.apply(params, ns, method=HIPSNets.prior), -1).astype(jnp.int32)
        proposal = model.apply(params, model.apply(params, code, method=HIPSNets.embed), ns, method=HIPSNets.decode)
        reached = jnp.sqrt(jnp.mean((ns - carry.subgoal) ** 2)) < cfg.reach_tolerance
        replan = (carry.steps < 0) | (carry.steps >= cfg.max_segment_length) | reached
        subgoal = jnp.where(replan, proposal, carry.subgoal).astype(jnp.float32)
        mean, _ = model.apply(params, ns, subgoal, method=HIPSNets.low)
        steps = jnp.where(replan, 0, carry.steps) + 1
        return mean, Carry(subgoal, steps.astype(jnp.int32), jnp.where(replan, code, carry.code))

    return None if result.params is None else jax.tree.map(lambda x: x[0], result.params), init_carry, policy_fn

