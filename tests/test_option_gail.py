"""Option-GAIL: the pieces against independent computations, a tiny two-seed run in MJX, and
imitation of a point-mass expert from the discriminator's reward alone."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from brax.envs.base import State

import envs
from spffo_jax.baselines import option_gail as og
from spffo_jax.baselines import option_ppo
from spffo_jax.data import Demonstrations

# ----------------------------------------------------------------------------- a point-mass task

DT, HORIZON, TARGET = 0.1, 20, 0.5


def expert_action(x):
    return TARGET - x


class PointMass:
    """A Brax-API env in pure JAX: x' = clip(x + DT clip(a, -2, 2), -2, 2), reward -(x' - TARGET)^2,
    x_0 ~ U(-1, 1). The expert drives x to TARGET with a = TARGET - x; the learner never sees the reward.
    """

    observation_size = 1
    action_size = 1
    episode_length = HORIZON

    def reset(self, rng):
        x = jax.random.uniform(rng, (1,), minval=-1.0, maxval=1.0)
        zero = jnp.zeros(())
        return State(pipeline_state=x, obs=x, reward=zero, done=zero, metrics={}, info={})

    def step(self, state, action):
        x = jnp.clip(state.pipeline_state + DT * jnp.clip(action, -2.0, 2.0), -2.0, 2.0)
        return state.replace(pipeline_state=x, obs=x, reward=-jnp.sum((x - TARGET) ** 2), done=jnp.zeros(()))


def point_mass_demos(num=32, seed=0) -> Demonstrations:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, size=(num, 1))
    obs, act = np.empty((num, HORIZON, 1)), np.empty((num, HORIZON, 1))
    for t in range(HORIZON):
        a = expert_action(x) + 0.05 * rng.normal(size=x.shape)
        obs[:, t], act[:, t] = x, a
        x = np.clip(x + DT * np.clip(a, -2, 2), -2, 2)
    return Demonstrations.create(obs.astype(np.float32), act.astype(np.float32), meta={"task": "point_mass"})


# ----------------------------------------------------------------------------- cheap checks


@pytest.mark.parametrize("field,value", [("num_envs", 0), ("batch_size", 10_000), ("gamma", 1.5)])
def test_config_rejects_bad_values_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        og.Config(**{field: value})


def test_env_must_match_the_demonstrations():
    ds = point_mass_demos(num=4)
    wide = Demonstrations.create(np.zeros((4, 5, 3), np.float32), np.zeros((4, 5, 1), np.float32))
    with pytest.raises(ValueError, match="observation size is 3 but the env's observation_size is 1"):
        og.fit(wide, og.Config(), env=PointMass())
    two_d = Demonstrations.create(ds.obs, np.zeros((4, HORIZON, 2), np.float32))
    with pytest.raises(ValueError, match="action size is 2 but the env's action_size is 1"):
        og.fit(two_d, og.Config(), env=PointMass())
    with pytest.raises(ValueError, match="pass the task's env"):
        og.fit(ds, og.Config())


def test_running_stats_merge_equals_the_moments_of_all_the_data():
    rng = np.random.default_rng(0)
    first, second, third = (rng.normal(loc=3.0, scale=2.0, size=(n, 4)) for n in (50, 7, 300))
    stats = option_ppo.RunningStats(jnp.asarray(first.mean(0)), jnp.asarray(first.var(0)), jnp.asarray(50.0))
    stats = stats.update(jnp.asarray(second)).update(jnp.asarray(third))
    every = np.concatenate([first, second, third])
    np.testing.assert_allclose(stats.mean, every.mean(0), rtol=1e-5)
    np.testing.assert_allclose(stats.var, every.var(0), rtol=1e-4)
    assert float(stats.count) == 357
    far = jnp.full((4,), 1e6)
    np.testing.assert_allclose(stats(far), option_ppo.OBS_CLIP)  # the reference filter's clamp


def test_gae_matches_the_per_episode_recursion():
    """The reference's per-trajectory loop (value 0 after an episode end), written out per env."""
    rng = np.random.default_rng(1)
    T, E, gamma, lam = 9, 3, 0.9, 0.8
    reward, v_hi, v_lo = (rng.normal(size=(T, E)) for _ in range(3))
    done = rng.random((T, E)) < 0.3
    bootstrap = rng.normal(size=E)
    adv_hi, adv_lo, ret = (np.asarray(x) for x in option_ppo.gae(jnp.asarray(reward), jnp.asarray(done), jnp.asarray(v_hi),
                                                          jnp.asarray(v_lo), jnp.asarray(bootstrap), gamma, lam))
    for e in range(E):
        a_h = a_l = 0.0
        r_acc = bootstrap[e]
        for t in reversed(range(T)):
            last = done[t, e]
            nh = 0.0 if last else (v_hi[t + 1, e] if t + 1 < T else bootstrap[e])
            nl = 0.0 if last else (v_lo[t + 1, e] if t + 1 < T else bootstrap[e])
            a_h = reward[t, e] + gamma * nh - v_hi[t, e] + (0.0 if last else gamma * lam * a_h)
            a_l = reward[t, e] + gamma * nl - v_lo[t, e] + (0.0 if last else gamma * lam * a_l)
            r_acc = reward[t, e] + (0.0 if last else gamma * r_acc)
            np.testing.assert_allclose([adv_hi[t, e], adv_lo[t, e], ret[t, e]], [a_h, a_l, r_acc], rtol=1e-5, atol=1e-5)


def test_discriminator_separates_expert_from_random_tuples():
    # the expert's tuples lie on a ridge a = -s, slow to carve: more passes than one iteration's 10
    cfg = og.Config(num_options=2, disc_hidden_sizes=(32,), num_envs=8, rollout_length=64, disc_passes=60)
    nets = og.networks(cfg, act_dim=1)
    rng = np.random.default_rng(2)

    def tuples(n, expert):
        s = rng.uniform(-1, 1, size=(n, 1))
        a = -s + 0.05 * rng.normal(size=(n, 1)) if expert else rng.uniform(-2, 2, size=(n, 1))
        prev, option = rng.integers(0, 3, n), rng.integers(0, 2, n)
        return og.disc_input(jnp.asarray(s, jnp.float32), jnp.asarray(a, jnp.float32), prev, option, 2)

    random_x, expert_x = tuples(cfg.num_samples, False), tuples(cfg.num_samples, True)
    opt = optax.adam(1e-3)
    params = nets.disc.init(jax.random.PRNGKey(0), random_x[:1])
    update = jax.jit(lambda p, o, k: og.disc_update(cfg, nets, opt, p, o, random_x, expert_x, k))
    params, _, loss = update(params, opt.init(params), jax.random.PRNGKey(1))
    fresh_expert, fresh_random = tuples(2000, True), tuples(2000, False)
    d_expert = float(og.expert_probability(nets, params, fresh_expert).mean())
    d_random = float(og.expert_probability(nets, params, fresh_random).mean())
    assert d_expert > 0.75 and d_random < 0.25, (d_expert, d_random)
    # the reward -log(1 - D) is higher on expert tuples
    assert og.gail_reward(nets, params, fresh_expert).mean() > og.gail_reward(nets, params, fresh_random).mean() + 1.0
    assert np.isfinite(float(loss))


# ----------------------------------------------------------------------------- a tiny MJX run


@pytest.fixture(scope="module")
def swimmer():
    env = envs.make("swimmer")
    rng = np.random.default_rng(0)
    lengths = np.array([10, 7, 10, 5, 10, 10])
    mask = np.arange(10)[None] < lengths[:, None]
    obs = rng.normal(size=(6, 10, env.observation_size)).astype(np.float32)
    act = rng.uniform(-1, 1, size=(6, 10, env.action_size)).astype(np.float32)
    obs[~mask], act[~mask] = np.nan, np.nan  # padding may hold anything (data/demonstrations.py)
    return env, Demonstrations.create(obs, act, mask)


@pytest.fixture(scope="module")
def swimmer_fit(swimmer):
    env, ds = swimmer
    cfg = og.Config(num_options=2, hidden_sizes=(16,), disc_hidden_sizes=(16,), num_envs=4, rollout_length=8,
                    batch_size=8, max_epochs=2, eval_every=1, pretrain_epochs=2, disc_passes=2, ppo_epochs=2,
                    episode_length=6)
    calls = []
    result = og.fit(ds, cfg, seeds=(0, 1), env=env, callback=lambda it, summary: calls.append((it, summary)))
    return result, calls


@pytest.mark.slow
def test_tiny_swimmer_run_is_finite_for_a_vmapped_seed_axis(swimmer, swimmer_fit):
    env, ds = swimmer
    result, calls = swimmer_fit
    cfg = result.cfg
    assert [it for it, _ in calls] == [1, 2] and result.epochs_run == 2
    leaves = jax.tree.leaves(result.params)
    assert all(x.shape[0] == 2 and np.all(np.isfinite(np.asarray(x))) for x in leaves)
    # the seeds train apart
    assert not np.allclose(*np.asarray(result.params["policy"]["params"]["low"]["Dense_0"]["kernel"]))
    rms = result.params["obs_rms"]
    np.testing.assert_array_equal(rms.count, np.sum(ds.mask[np.sort(
        np.setdiff1d(np.arange(6), np.concatenate([result.validation_indices, result.test_indices])))]) + 2 * cfg.num_samples)
    assert rms.mean.shape == (2, env.observation_size)
    for name, values in result.history.items():
        assert values.shape == (2, 2), name
        assert np.all(np.isfinite(values)), name
    # every episode is cut at episode_length = 6 steps: 4 envs x 8 steps end 4 episodes an iteration
    np.testing.assert_array_equal(result.history["episodes"], 4)
    assert np.all(np.isfinite(result.heldout_ll)) and result.heldout_ll.shape == (2,)

    params, init_carry, policy = og.make_policy(result, sample=False)
    action, carry = jax.jit(policy)(params, init_carry(), jnp.zeros(env.observation_size), jax.random.PRNGKey(0))
    assert action.shape == (env.action_size,) and 0 <= int(carry.option) < cfg.num_options
    labels = np.asarray(og.segment(result, ds, 1))
    assert labels.shape == ds.mask.shape
    assert np.all((labels >= 0) == ds.mask) and labels.max() < cfg.num_options


# ----------------------------------------------------------------------------- learning


@pytest.fixture(scope="module")
def point_mass_fit():
    env, ds = PointMass(), point_mass_demos()
    cfg = og.Config(num_options=2, hidden_sizes=(32,), disc_hidden_sizes=(32,), num_envs=16, rollout_length=64,
                    max_epochs=40, eval_every=10, pretrain_epochs=0)
    evaluated = []
    result = og.fit(ds, cfg, seeds=(0, 1), env=env, evaluate=lambda it, p: evaluated.append(it) or {},
                    evaluate_every=20)
    return env, ds, result, evaluated


def _imitation(env, ds, result, params):
    """(mean squared distance of the deterministic policy's action from the expert's along the
    demonstrations' states, the option carried from step to step; mean return of 32 episodes)."""
    _, init_carry, policy = og.make_policy(result, sample=False)

    def along(obs):
        step = lambda carry, o: policy(params, carry, o, jax.random.PRNGKey(0))[::-1]
        return jax.lax.scan(step, init_carry(), obs)[1]

    obs = jnp.asarray(ds.obs)
    err = jnp.mean((jax.vmap(along)(obs) - expert_action(obs)) ** 2)
    roll = envs.rollout(env, policy, params, jax.random.PRNGKey(7), 32, HORIZON, init_carry=init_carry)
    return float(err), float(roll.returns.mean())


def test_option_gail_moves_the_policy_to_the_expert(point_mass_fit):
    env, ds, result, evaluated = point_mass_fit
    assert evaluated == [20, 40]
    init_policy, normalizer = og.initial_policy(result.cfg, ds, result.seeds)
    start_stats = option_ppo.RunningStats.from_normalizer(normalizer, 1)
    for s in range(len(result.seeds)):
        final = jax.tree.map(lambda x, s=s: x[s], result.params)
        start = {"policy": jax.tree.map(lambda x, s=s: x[s], init_policy), "obs_rms": start_stats}
        err_final, ret_final = _imitation(env, ds, result, final)
        err_start, ret_start = _imitation(env, ds, result, start)
        assert err_final < 0.2 * err_start and err_final < 0.03, (s, err_start, err_final)
        assert ret_final > ret_start, (s, ret_start, ret_final)
    # the discriminator's reward, not the task's, drove it: the task return of the sampled
    # episodes rose over training although the learner never saw it
    returns = result.history["env_return"]
    assert np.all(returns[-1] > returns[0]), returns[[0, -1]]


def test_policy_carry_starts_at_the_start_symbol(point_mass_fit):
    result = point_mass_fit[2]
    params, init_carry, policy = og.make_policy(result, sample=True)
    carry = init_carry()
    assert int(carry.option) == result.cfg.num_options
    for t in range(3):
        action, carry = policy(params, carry, jnp.asarray([0.5]), jax.random.PRNGKey(t))
        assert action.shape == (1,) and 0 <= int(carry.option) < result.cfg.num_options
