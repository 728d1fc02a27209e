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

Here: the config, the networks, the fit, segmentations and the policy; the recursions over one
trajectory's segmentations and the losses built on them are in hips_segments.py.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from spffo_jax.baselines import _fit
from spffo_jax.baselines.bc import GaussianPolicy
from spffo_jax.baselines.hips_segments import _greedy, _inputs, heldout_log_likelihood, training_loss
from spffo_jax.data import DemoBatch, Demonstrations
from spffo_jax.spffo.models import MLP, Normalizer
from spffo_jax.training import split as splits
from spffo_jax.training.result import FitResult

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

