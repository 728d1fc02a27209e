"""Option-GAIL: adversarial option-aware hierarchical imitation, online in the MJX env.

Jing, Huang, Sun, Ji, Kong, Gan, Zhu, "Adversarial option-aware hierarchical imitation
learning", ICML 2021; reference code github.com/id9502/Option-GAIL (cited by file below).

The policy has SPFFO's option structure (models.OptionPolicy): pi_H(o_t | s_t, o_{t-1}) over
K+1 previous options (index K the start symbol o_{-1}) and a Gaussian pi_L(a_t | s_t, o_t)
per option. It starts from option-aware BC (the reference's H-BC pretraining): SPFFO's own EM
fit (spffo.fit) for `pretrain_epochs` epochs. Each training iteration, one compiled program:

  1. rollout    num_envs x rollout_length steps (lax.scan over time, vmap over envs, the env
                reset inside the scan when an episode ends): o_t ~ pi_H(. | s_t, o_{t-1}),
                a_t ~ pi_L(. | s_t, o_t), o_{t-1} = K after a reset.
  2. E-step     Viterbi option labels of the demonstrations under the current policy
                (inference.viterbi), giving expert tuples (s, a, o_{t-1}, o_t).
  3. reward     r = -log sigmoid(d(s, a, o_{t-1}, o_t)), d the discriminator's logit of
                "policy sample", i.e. r = -log(1 - D) with D = P(expert | s, a, o_{t-1}, o_t):
                the reference's form (model/option_gail.py, original_gail_reward), taken from
                the discriminator before this iteration's update, as there.
  4. discriminator  binary cross-entropy, policy tuples labelled 1 and expert tuples 0
                (model/option_gail.py, step_original_gan): `disc_passes` = 10 passes over the
                samples in minibatches of 64 policy + 64 expert tuples, 3 Adam steps on each.
  5. option-PPO both levels (model/option_ppo.py, OptionPPO): a critic V(s, o) [K]; the high
                level's value v_H(s_t, o_{t-1}) = sum_o pi_H(o | s_t, o_{t-1}) V(s_t, o), the low
                level's v_L = V(s_t, o_t); GAE (gamma 0.99, lambda 0.95) of each; one clipped
                surrogate (eps 0.2) per level,
                    L_H = -E[min(rho_H A_H, clip(rho_H) A_H)] + 0.5 L_V(v_H) - 0.01 H(pi_H(. | s, o_{t-1}))
                    L_L = -E[min(rho_L A_L, clip(rho_L) A_L)] + 0.5 L_V(v_L)
                with rho_H = pi_H(o_t | s_t, o_{t-1}) / pi_H_old and rho_L = pi_L(a_t | s_t, o_t) / pi_L_old,
                advantages normalised per minibatch, log-ratios capped at 15, clipped value
                losses against discounted returns; 10 epochs of minibatches of 64.
  6. normaliser the running observation mean / variance takes in the rollout's states.

The reference trains the two levels with two surrogates, each on its own advantage, and
so does this module: a single surrogate on the joint ratio rho_H rho_L with one advantage
would be a different estimator from the reference's.

Hyper-parameters and where the reference sets them:
  samples per iteration 4096          default_config.py n_sample (here num_envs x rollout_length)
  iterations 4000                     option_gail_learn.py --n_epoch
  K = 4 options                       default_config.py dim_c
  policy, option, critic (64, 64)     hidden_policy, hidden_option, hidden_critic
  PPO lr 3e-4 (both levels, critic)   optimizer_lr_policy / _option / _critic
  minibatch 64 (PPO, discriminator)   mini_batch_size
  gamma 0.99, GAE lambda 0.95         gamma, gae_tau
  clip 0.2, value coefficient 0.5     clip_eps; model/option_ppo.py
  option entropy 1e-2, action 0       lambda_entropy_option, lambda_entropy_policy
  PPO epochs 10, Adam eps 1e-5, weight decay 1e-3, no gradient clipping, fresh Adam state
      at every update                 model/option_ppo.py (_step_elem builds its optimisers)
  discriminator (256, 256), 10 passes, 3 steps per minibatch, Adam lr 1e-3, weight
      decay 1e-3                      hidden_discriminator; option_gail_learn.py train_d(n_step=10);
                                      model/option_gail.py (its Adam gets no lr: torch's default 1e-3;
                                      default_config's optimizer_lr_discriminator = 3e-4 is not used)
  observation clip +-5                the StateFilter that utils/agent.py imports (running mean /
                                      variance, clamp (-5, 5); read from a copy of the class, as
                                      the repository's utils/state_filter.py is not in our index)

Where this module departs from the reference, and why:
  * networks: SPFFO's OptionPolicy (tanh MLPs; a log-std head per option, clipped to
    [-5, 2]; a stay bias on o_t = o_{t-1}; no clamp on the mean) rather than their ReLU MLPs
    with a free log-std per option clamped to (-20, 0) and the mean to +-10, so that H-BC is
    SPFFO's own fit and the policy is SPFFO's function class. The critic is one tanh MLP
    with K outputs (the reference's OptionCritic file is not in our index). The
    discriminator is one tanh MLP on [s, a, onehot(o_{t-1}), onehot(o_t)] (the paper's
    form) rather than (K+1) K separate ReLU MLPs, one per (o_{t-1}, o_t).
  * pretraining: the reference's Option-GAIL runs default to use_pretrain=False and its
    pretraining loss (pre_train.py, policy_loss_option_v3) is not the likelihood; ours is
    SPFFO's EM on the training demos (the H-BC initialisation the paper describes); pretrain_epochs=0 gives the
    reference's random initialisation.
  * sampling: vectorised envs step in lock step for rollout_length steps, so the last step
    of a segment bootstraps with v_H of the next state (for both levels: o_T is not drawn
    yet), instead of whole episodes from worker processes. An episode end (termination or
    the time limit, `episode_length`, default the demonstrations' horizon; the reference:
    the env's 1000) has value 0, as in the reference. Each env draws one reset state per
    iteration, reused if it ends two episodes within that iteration.
  * o_t is drawn from pi_H itself; the reference draws it from
    gumbel_softmax(log pi_H, hard=False) probabilities, a noisier draw.
  * the observation statistics start from the demonstrations' (count = their valid steps,
    so the pretrained policy sees the inputs it was fitted on) and take in each
    iteration's states once, after the update; the reference starts them empty and updates
    them at every visited state. The minimum std is 1e-3 (models.Normalizer's) instead of
    adding 1e-8.
  * one Adam step per PPO minibatch on L_H + L_L (the two levels' parameters are disjoint;
    the critic gets both value losses in one step) instead of two optimisers stepping in
    turn; expert minibatches for the discriminator are drawn with replacement.

The rollout, GAE, option-PPO update and running statistics (steps 1, 5 and 6) live in
option_ppo.py, the discriminator in option_gail_disc.py; this module holds the E-step, the
iteration and the fit.

Use: `fit(ds, cfg, seeds, env=envs.make(task), evaluate=..., evaluate_every=..., progress=...)`.
The expert tuples come from the training split (training/split.py, SPFFO's); the validation
and test splits give the reported log-likelihoods. The fitted params of each
seed are {"policy", "critic", "disc", "obs_rms"} (leading seed axis): the final ones, as
GAIL has no held-out criterion to select by. The policy normalises observations with its
own running statistics `obs_rms`, so `make_policy` needs only a result's cfg and act_dim.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Int

from spffo_jax import inference, spffo
from spffo_jax.baselines import _fit
from spffo_jax.baselines.option_gail_disc import disc_input, disc_update, expert_probability, gail_reward
from spffo_jax.baselines.option_ppo import EnvCarry, Networks, RunningStats, adam, ppo_batch, ppo_update, rollout
from spffo_jax.data import DemoBatch, Demonstrations
from spffo_jax.spffo.models import MLP, Normalizer
from spffo_jax.training import checks as training_checks, loop, split as splits
from spffo_jax.training.result import FitResult, from_loop


@dataclasses.dataclass(frozen=True)
class Config(_fit.TrainConfig):
    """Option-GAIL settings (defaults: the reference's, see the module docstring).

    Shared fields mean: max_epochs = training iterations (the reference's epochs),
    eval_every = iterations per compiled chunk, hidden_sizes = pi_H, pi_L and the critic,
    learning_rate = PPO's (and H-BC's), batch_size = PPO and discriminator minibatch (and
    H-BC's trajectory batch); grad_clip and the splits' fields are H-BC's (SPFFO's).
    patience is accepted and unused: GAIL has no held-out measure to stop on, and the
    final parameters are returned.
    """

    max_epochs: int = 4000
    num_options: int = 4
    num_envs: int = 32
    rollout_length: int = 128  # 32 x 128 = 4096 samples per iteration
    episode_length: int | None = None  # None: the demonstrations' horizon
    pretrain_epochs: int = 200  # H-BC (SPFFO EM) epochs; 0: random init (ours, see docstring)
    stay_bias: float = 2.0  # OptionPolicy's persistence prior, as SPFFO
    disc_hidden_sizes: tuple[int, ...] = (256, 256)
    disc_learning_rate: float = 1e-3
    disc_passes: int = 10
    disc_steps_per_batch: int = 3
    weight_decay: float = 1e-3  # L2 in the gradient (torch Adam), PPO and discriminator
    ppo_epochs: int = 10
    clip_eps: float = 0.2
    gamma: float = 0.99
    gae_lambda: float = 0.95
    value_coef: float = 0.5
    option_entropy: float = 1e-2
    action_entropy: float = 0.0
    adam_eps: float = 1e-5

    def __post_init__(self):
        checks = {
            **training_checks.shared(self),
            "num_envs": self.num_envs >= 1,
            "rollout_length": self.rollout_length >= 1,
            "batch_size": 1 <= self.batch_size <= self.num_envs * self.rollout_length,
            "episode_length": self.episode_length is None or self.episode_length >= 1,
            "pretrain_epochs": self.pretrain_epochs >= 0,
            "disc_passes": self.disc_passes >= 1,
            "disc_steps_per_batch": self.disc_steps_per_batch >= 1,
            "ppo_epochs": self.ppo_epochs >= 1,
            "gamma": 0.0 <= self.gamma <= 1.0,
            "gae_lambda": 0.0 <= self.gae_lambda <= 1.0,
        }
        training_checks.require(self, checks, "option_gail.Config")

    @property
    def num_samples(self) -> int:
        return self.num_envs * self.rollout_length


def _spffo_config(cfg: Config, max_epochs: int = 1) -> spffo.Config:
    """The SPFFO config whose model is this policy and whose fit is the H-BC pretraining."""
    return spffo.Config(restarts=1, num_options=cfg.num_options, hidden_sizes=tuple(cfg.hidden_sizes),
                        learning_rate=cfg.learning_rate, batch_size=cfg.batch_size, max_epochs=max_epochs,
                        grad_clip=cfg.grad_clip, patience=None, eval_every=min(10, max_epochs),
                        validation_fraction=cfg.validation_fraction, test_fraction=cfg.test_fraction,
                        split_seed=cfg.split_seed, stay_bias=cfg.stay_bias)


# --------------------------------------------------------------------------- networks


def networks(cfg: Config, act_dim: int) -> Networks:
    """SPFFO's option policy, the option critic and the discriminator (option_ppo.Networks)."""
    return Networks(spffo.make_model(_spffo_config(cfg), act_dim), MLP(tuple(cfg.hidden_sizes), cfg.num_options),
                    MLP(tuple(cfg.disc_hidden_sizes), 1), cfg.num_options)


# --------------------------------------------------------------------------- E-step on the demonstrations


def expert_labels(cfg: Config, policy_params, obs_rms: RunningStats, expert: DemoBatch) -> Int[Array, "N T"]:
    """Viterbi option path of each demonstration under the current policy; -1 on padding."""
    chain = spffo.potentials(_spffo_config(cfg), policy_params, obs_rms, expert)
    return jax.vmap(inference.viterbi)(chain.log_init, chain.log_trans, chain.log_emit, expert.mask)


def previous_options(labels: Int[Array, "N T"], num_options: int) -> Int[Array, "N T"]:
    """o_{t-1} of every step: the start symbol K at t = 0, then the labels shifted by one."""
    start = jnp.full(labels.shape[:1] + (1,), num_options, labels.dtype)
    return jnp.concatenate([start, labels[:, :-1]], axis=1)


# --------------------------------------------------------------------------- one training iteration


class TrainState(NamedTuple):
    params: dict  # {"policy", "critic", "disc", "obs_rms"}
    disc_opt: Any  # the discriminator's Adam persists across iterations (the reference's)
    envs: EnvCarry


def _strong(tree):
    """Drop weak types, so the state a reset makes and the one a step makes compile once."""
    return jax.tree.map(lambda x: jax.lax.convert_element_type(x, x.dtype), tree)


def init_state(cfg: Config, env, nets: Networks, policy_params, obs_rms: RunningStats, obs_dim: int, act_dim: int,
               key) -> TrainState:
    """A fresh state for one seed around (pretrained) policy params."""
    k_critic, k_disc, k_env = jax.random.split(key, 3)
    dummy = jnp.zeros((1, obs_dim))
    disc_params = nets.disc.init(k_disc, jnp.zeros((1, obs_dim + act_dim + 2 * cfg.num_options + 1)))
    params = {"policy": policy_params, "critic": nets.critic.init(k_critic, dummy), "disc": disc_params,
              "obs_rms": obs_rms}
    env_state = jax.vmap(env.reset)(jax.random.split(k_env, cfg.num_envs))
    envs = EnvCarry(env_state, jnp.full((cfg.num_envs,), cfg.num_options, jnp.int32),
                    jnp.zeros((cfg.num_envs,), jnp.int32), jnp.zeros((cfg.num_envs,), jnp.float32))
    opt = adam(cfg.disc_learning_rate, cfg.weight_decay)
    return _strong(TrainState(params, opt.init(disc_params), envs))


def make_iteration(cfg: Config, env, expert: DemoBatch, episode_length: int) -> Callable:
    """`iteration(state, key) -> (state, metrics)` for one seed: rollout, E-step, discriminator,
    option-PPO, statistics (the module docstring's steps 1-6). Un-jitted, for lax.scan."""
    act_dim = expert.act.shape[-1]
    nets = networks(cfg, act_dim)
    k = cfg.num_options
    valid = np.flatnonzero(np.asarray(expert.mask).reshape(-1))  # expert tuples: valid steps only
    disc_opt = adam(cfg.disc_learning_rate, cfg.weight_decay)

    def flat(x):
        return x.reshape((-1,) + x.shape[2:])

    def iteration(state: TrainState, key):
        k_roll, k_disc, k_ppo = jax.random.split(key, 3)
        p = state.params
        rms = p["obs_rms"]
        envs, traj = rollout(env, nets, cfg, episode_length, p["policy"], rms, state.envs, k_roll)

        labels = expert_labels(cfg, p["policy"], rms, expert)
        expert_x = flat(disc_input(rms(expert.obs), expert.act, previous_options(labels, k), labels, k))[valid]
        policy_x = flat(disc_input(traj.obs_n, traj.action, traj.prev, traj.option, k))
        reward = gail_reward(nets, p["disc"], policy_x).reshape(traj.done.shape)
        disc_params, disc_opt_state, disc_loss = disc_update(cfg, nets, disc_opt, p["disc"], state.disc_opt,
                                                             policy_x, expert_x, k_disc)

        batch = ppo_batch(cfg, nets, p, traj, envs, reward)
        ac, ppo_metrics = ppo_update(cfg, nets, {"policy": p["policy"], "critic": p["critic"]}, batch, k_ppo)

        params = {**ac, "disc": disc_params, "obs_rms": rms.update(flat(traj.obs))}
        episodes = jnp.sum(traj.done)
        metrics = {
            "disc_loss": disc_loss,
            "d_expert": jnp.mean(expert_probability(nets, disc_params, expert_x)),
            "d_policy": jnp.mean(expert_probability(nets, disc_params, policy_x)),
            "gail_reward": jnp.mean(reward),
            "env_reward": jnp.mean(traj.env_reward),
            "env_return": jnp.where(episodes > 0, jnp.sum(traj.episode_return) / jnp.maximum(episodes, 1), jnp.nan),
            "episodes": episodes.astype(jnp.float32),
            **ppo_metrics,
        }
        return TrainState(params, disc_opt_state, envs), metrics

    return iteration


# --------------------------------------------------------------------------- fitting


def check_env(ds: Demonstrations, env) -> None:
    """ValueError naming the problem if `env` cannot be imitated from `ds`."""
    if env is None:
        raise ValueError("Option-GAIL learns online: pass the task's env (envs.make(task)) as env=")
    sizes = {"observation": (ds.obs_dim, env.observation_size), "action": (ds.act_dim, env.action_size)}
    for name, (mine, theirs) in sizes.items():
        if mine != theirs:
            raise ValueError(f"the demonstrations' {name} size is {mine} but the env's {name}_size is {theirs}; "
                             f"both must come from the same task")


def initial_policy(cfg: Config, ds: Demonstrations, seeds: Sequence[int] = (0,), progress: bool = False):
    """(policy params [S, ...], Normalizer of the training demos): H-BC by SPFFO's fit on the
    training split, or (pretrain_epochs = 0) the init of OptionPolicy with PRNGKey(seed)."""
    if cfg.pretrain_epochs > 0:
        fitted = spffo.fit(ds, _spffo_config(cfg, cfg.pretrain_epochs), seeds=seeds, progress=progress)
        return fitted.params, fitted.normalizer
    model = spffo.make_model(_spffo_config(cfg), ds.act_dim)
    params = jax.vmap(lambda key: model.init(key, jnp.zeros((1, ds.obs_dim))))(
        jnp.stack([jax.random.PRNGKey(s) for s in seeds]))
    train = ds.subset(splits.of(ds, cfg).train)
    return params, Normalizer.fit(train.obs, train.mask)


def _demo_batch(ds: Demonstrations) -> DemoBatch:
    """Demos as float32 JAX arrays, padded steps zeroed (no nan reaches a product)."""
    m = ds.mask[..., None]
    return DemoBatch(jnp.asarray(np.where(m, ds.obs, 0), jnp.float32),
                     jnp.asarray(np.where(m, ds.act, 0), jnp.float32), jnp.asarray(ds.mask))


def fit(ds: Demonstrations, cfg: Config = Config(), seeds: Sequence[int] = (0,), env=None, evaluate=None,
        evaluate_every: int | None = None, progress: bool = False,
        callback: Callable[[int, dict], None] | None = None, **run) -> FitResult:
    """H-BC, then Option-GAIL in `env` for every seed at once (seeds vmapped, one program).

    `env`: a Brax-API env (envs.make(task)) whose observation and action sizes are the
    demonstrations'. An epoch of the host loop is one iteration (loop.run with no data
    batches); `eval_every` iterations run per compiled chunk; between chunks,
    `evaluate(iteration, params)` (params with the leading seed axis, every `evaluate_every`
    iterations and after the last) returns floats for the progress bar, and
    `callback(iteration, summary)` receives the chunk's last metrics averaged over seeds. The
    result holds the final parameters (no selection on held-out data: the adversarial
    objective is not the likelihood); `history` has every metric per iteration and seed.
    """
    check_env(ds, env)
    seeds = loop.check_seeds(seeds)  # before the H-BC pretraining, which would fit them first
    if cfg.restarts != 1:
        raise ValueError(f"Option-GAIL starts each seed from its H-BC fit, so restarts must be 1, got {cfg.restarts}")
    split = splits.of(ds, cfg)
    train = ds.subset(split.train)
    t0 = time.time()
    policy_params, normalizer = initial_policy(cfg, ds, seeds, progress)
    obs_rms = RunningStats.from_normalizer(normalizer, int(train.mask.sum()))
    expert = _demo_batch(train)
    validation = _demo_batch(ds.subset(split.validation))
    test = _demo_batch(ds.subset(split.test)) if len(split.test) else None
    episode_length = cfg.episode_length or ds.horizon
    nets = networks(cfg, ds.act_dim)
    iteration = make_iteration(cfg, env, expert, episode_length)
    learner = loop.Learner(
        init=lambda key, policy: init_state(cfg, env, nets, policy, obs_rms, ds.obs_dim, ds.act_dim, key),
        step=lambda state, _batch, key: iteration(state, key),
        score=lambda state: _log_likelihood_per_step(cfg, state.params, validation),
        params=lambda state: state.params)
    out = loop.run(learner, None, loop.LoopConfig.of(cfg, batch_size=None, patience=None, select_best=False), seeds,
                   progress=progress, desc="Option-GAIL", evaluate=evaluate, evaluate_every=evaluate_every,
                   callback=callback, init_inputs=policy_params, show=("disc_loss", "d_policy", "env_return"), **run)
    result = from_loop(out, method="option_gail", cfg=cfg, normalizer=normalizer, obs_dim=ds.obs_dim,
                       act_dim=ds.act_dim, split=split, validation=validation, test=test,
                       log_likelihood=lambda params, batch: _log_likelihood_per_step(cfg, params, batch))
    return result._replace(wall_time_s=time.time() - t0)  # the H-BC pretraining included


def _log_likelihood_per_step(cfg: Config, params, batch: DemoBatch) -> Array:
    """log p(a | s) per valid step of `batch` under one seed's policy (SPFFO's marginal
    likelihood, the measure every method reports)."""
    return spffo.log_likelihood_per_step(_spffo_config(cfg), params["policy"], params["obs_rms"], batch)


# --------------------------------------------------------------------------- using a fit


def segment(result: FitResult, ds: Demonstrations, index: int = 0) -> Int[Array, "N T"]:
    """The Viterbi option path of every trajectory under seed `index`'s policy; -1 on padding."""
    params = jax.tree.map(lambda x: x[index], result.params)
    return _segment_jit(result.cfg, params["policy"], params["obs_rms"], _demo_batch(ds))


_segment_jit = jax.jit(expert_labels, static_argnums=0)


def make_policy(result, sample: bool = True):
    """(params of seed 0, init_carry, policy_fn) with policy_fn(params, carry, obs, key) -> (action, carry):
    o_t ~ pi_H(. | s_t, o_{t-1}) (with sample=False the most likely option of the filtered chain,
    spffo.choose_option, as SPFFO), then the mean of pi_L(. | s_t, o_t),
    on observations normalised by params["obs_rms"]. Needs only result.cfg and result.act_dim."""
    nets = networks(result.cfg, result.act_dim)
    k = result.cfg.num_options

    def init_carry():
        return spffo.initial_carry(k)

    def policy_fn(params, carry, obs, key):
        log_pi_h, mean, _ = nets.policy.apply(params["policy"], params["obs_rms"](obs))
        option, carry = spffo.choose_option(log_pi_h, carry, key, sample)
        return mean[option], carry

    return None if result.params is None else jax.tree.map(lambda x: x[0], result.params), init_carry, policy_fn
