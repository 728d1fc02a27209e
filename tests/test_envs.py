"""Tests for envs/: registry, the eight non-biped MJX tasks, the swimmer port, rollouts.

MJX compiles are slow on CPU, so each task gets ONE compiled program (reset + a
10-step scan for 2 envs, from a reset state optionally perturbed in qpos), shared
by the shape/determinism test and the forced-termination test through a
module-scoped cache. Rollout semantics are tested on a tiny pure-JAX env with
known rewards and termination times (compiles in about a second), plus one real
MJX rollout (hopper).
"""

from __future__ import annotations

import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from brax.envs.base import Env, State

import envs
from brax import envs as brax_envs
from envs import brax_tasks
from envs.rollout import _rollout_jit, rollout

TASKS = ("humanoid", "pusher", "walker2d", "swimmer", "humanoidstandup", "ant", "hopper", "halfcheetah")
N_ENVS, N_STEPS = 2, 10

# A perturbation of the reset qpos that leaves each terminating task's healthy
# region without burying the robot in the floor (which would need the contact
# solver to behave sensibly at 0.5 m penetration):
#   hopper:   torso angle qpos[2] +0.5 rad  (healthy |angle| < 0.2)
#   walker2d: torso angle qpos[2] +1.5 rad  (healthy |angle| < 1.0)
#   ant:      torso z qpos[2] +1.0 m -> 1.75 (healthy z in (0.2, 1.0))
#   humanoid: torso z qpos[2] +1.0 m -> 2.4  (healthy z in (1.0, 2.0))
FALLS = {"hopper": (2, 0.5), "walker2d": (2, 1.5), "ant": (2, 1.0), "humanoid": (2, 1.0)}
NON_TERMINATING = ("pusher", "swimmer", "humanoidstandup", "halfcheetah")


def test_registry_names_and_errors(monkeypatch):
    assert set(envs.NAMES) == set(TASKS) | {"biped"} and len(envs.NAMES) == 9
    with pytest.raises(ValueError, match="valid names: .*hopper"):
        envs.make("cheetah")
    # Simulate a checkout without envs/biped.py: the registry must say so clearly.
    monkeypatch.setitem(sys.modules, "envs.biped", None)
    with pytest.raises(ImportError, match="biped.*not available yet"):
        envs.make("biped")


class _Task:
    """One task's env and its single compiled program ``run(key, dq) -> (obs0, obs, rew, done)``."""

    def __init__(self, name: str):
        self.env = env = envs.make(name)

        def run(key, dq):
            reset_key, act_key = jax.random.split(key)
            state = jax.vmap(env.reset)(jax.random.split(reset_key, N_ENVS))
            ps = state.pipeline_state
            state = state.replace(pipeline_state=ps.replace(qpos=ps.qpos + dq))
            acts = jax.random.uniform(act_key, (N_STEPS, N_ENVS, env.action_size), minval=-1, maxval=1)

            def body(s, a):
                s = jax.vmap(env.step)(s, a)
                return s, (s.obs, s.reward, s.done)

            _, (obs, rew, done) = jax.lax.scan(body, state, acts)
            return state.obs, obs, rew, done

        self.run = jax.jit(run)
        self.nq = env.sys.nq


@pytest.fixture(scope="module")
def tasks():
    cache: dict[str, _Task] = {}

    def get(name):
        if name not in cache:
            cache[name] = _Task(name)
        return cache[name]

    return get


# One Brax task (walker2d) and the swimmer port in the fast suite; every other task is the
# same code path with another model, compiled in the slow suite.
FAST_TASKS = ("walker2d", "swimmer")


def _slow_unless_fast(names):
    return [n if n in FAST_TASKS else pytest.param(n, marks=pytest.mark.slow) for n in names]


@pytest.mark.parametrize("name", _slow_unless_fast(TASKS))
def test_task_reset_step_shapes_finite_deterministic(tasks, name):
    t = tasks(name)
    env = t.env
    assert env.backend == "mjx" and env.episode_length == 1000
    if name in brax_tasks.BRAX_TASKS:  # exactly Brax's env class, on MJX
        assert isinstance(env, type(brax_envs.get_environment(name, backend="mjx")))
    key, dq = jax.random.PRNGKey(0), jnp.zeros(t.nq)
    obs0, obs, rew, done = jax.device_get(t.run(key, dq))
    assert obs0.shape == (N_ENVS, env.observation_size)
    assert obs.shape == (N_STEPS, N_ENVS, env.observation_size)
    assert rew.shape == done.shape == (N_STEPS, N_ENVS)
    assert np.isfinite(obs0).all() and np.isfinite(obs).all() and np.isfinite(rew).all()
    # Reset noise differs between the two envs, and the state evolves.
    assert not np.allclose(obs0[0], obs0[1]) and not np.allclose(obs[-1], obs0)
    # Healthy at reset: nothing terminates on the first step.
    assert (done[0] == 0).all()
    if name in NON_TERMINATING:
        assert (done == 0).all()
    again = jax.device_get(t.run(key, dq))
    for a, b in zip((obs0, obs, rew, done), again):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("name", _slow_unless_fast(sorted(FALLS)))
def test_forced_fall_sets_done(tasks, name):
    t = tasks(name)  # same compiled program as above, perturbed qpos
    idx, delta = FALLS[name]
    dq = jnp.zeros(t.nq).at[idx].set(delta)
    *_, done = jax.device_get(t.run(jax.random.PRNGKey(0), dq))
    assert (done[0] == 1).all(), done


@pytest.mark.slow
def test_swimmer_matches_mujoco_c():
    """MJX swimmer vs mujoco.mj_step on the same MjModel, initial state and controls."""
    env = envs.make("swimmer")
    m = env.sys.mj_model
    rng = np.random.default_rng(0)
    qpos0, qvel0 = rng.uniform(-0.1, 0.1, m.nq), rng.uniform(-0.1, 0.1, m.nv)
    ctrls = rng.uniform(-1, 1, (5, m.nu))

    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = qpos0, qvel0
    ref = []
    for u in ctrls:
        d.ctrl[:] = u
        for _ in range(env._n_frames):  # one control step = n_frames physics steps
            mujoco.mj_step(m, d)
        ref.append(d.qpos.copy())

    state = jax.jit(env.pipeline_init)(jnp.asarray(qpos0, jnp.float32), jnp.asarray(qvel0, jnp.float32))
    step = jax.jit(env.pipeline_step)
    got = []
    for u in ctrls:
        state = step(state, jnp.asarray(u, jnp.float32))
        got.append(np.asarray(state.qpos))
    # float32 MJX vs float64 C over 20 physics steps.
    np.testing.assert_allclose(np.array(got), np.array(ref), atol=2e-4, rtol=1e-3)
    assert np.abs(np.array(ref)[-1] - qpos0).max() > 1e-2  # the comparison is not vacuous


# ---------------------------------------------------------------- rollouts


class CountdownEnv(Env):
    """Pure-JAX env with known answers: obs [2], action [1].

    reset(key): obs = N(0,1)[2], terminates after k = randint(key, 2, 7) steps.
    step: reward = 10 * (t + 1) + action[0]; obs += action; done = (t + 1 >= k).
    Keeps stepping after done (like Brax envs), so the rollout must do the masking.
    """

    def reset(self, rng):
        k1, k2 = jax.random.split(rng)
        obs = jax.random.normal(k1, (2,))
        info = {"t": jnp.zeros((), jnp.int32), "k": jax.random.randint(k2, (), 2, 7)}
        return State(None, obs, jnp.zeros(()), jnp.zeros(()), {"bonus": jnp.zeros(())}, info)

    def step(self, state, action):
        t = state.info["t"] + 1
        reward = 10.0 * t + action[0]
        done = (t >= state.info["k"]).astype(jnp.float32)
        info = dict(state.info, t=t)
        return State(None, state.obs + action[0], reward, done, {"bonus": action[0]}, info)

    @property
    def observation_size(self):
        return 2

    @property
    def action_size(self):
        return 1

    @property
    def backend(self):
        return "none"


COUNTDOWN = CountdownEnv()
T_TOY, E_TOY = 10, 4


def counter_policy(params, carry, obs, key):
    """Stateful: action = params * carry (the step counter); carry += 1."""
    return jnp.array([params * carry]), carry + 1.0


def counter_init():
    return jnp.zeros(())


def noisy_policy(params, carry, obs, key):
    """Stateless and stochastic, to check keys are used and reproducible."""
    return params + jax.random.normal(key, (1,)), carry


@pytest.fixture(scope="module")
def toy_rollout():
    return rollout(COUNTDOWN, counter_policy, 0.5, jax.random.PRNGKey(3), E_TOY, T_TOY,
                   init_carry=counter_init, return_trajectory=True)


def test_rollout_shapes_and_masking(toy_rollout):
    r = jax.device_get(toy_rollout)
    assert r.obs.shape == (E_TOY, T_TOY, 2) and r.act.shape == (E_TOY, T_TOY, 1)
    assert r.reward.shape == r.done.shape == r.mask.shape == (E_TOY, T_TOY)
    assert r.info["bonus"].shape == r.info["t"].shape == (E_TOY, T_TOY)
    # Lengths stop at the first done; the done step itself is inside the mask.
    first_done = np.argmax(r.done > 0, axis=1) + 1
    np.testing.assert_array_equal(r.lengths, first_done)
    np.testing.assert_array_equal(r.mask, np.arange(T_TOY)[None] < first_done[:, None])
    assert len(set(r.lengths.tolist())) > 1  # episodes terminate independently (key 3)
    # Returns are the masked reward sum: reward after done does not count.
    np.testing.assert_allclose(r.returns, (r.reward * r.mask).sum(1), rtol=1e-6)
    assert (r.reward * ~r.mask).sum() > 0  # there were post-done rewards to exclude
    # Analytic check: reward_t = 10 (t+1) + 0.5 t for t < length.
    for L, ret in zip(r.lengths, r.returns):
        t = np.arange(L)
        np.testing.assert_allclose(ret, (10 * (t + 1) + 0.5 * t).sum(), rtol=1e-6)


def test_rollout_threads_policy_carry(toy_rollout):
    r = jax.device_get(toy_rollout)
    # The counter carry appears in the actions: act[t] = 0.5 * t up to the first done...
    for e in range(E_TOY):
        L = r.lengths[e]
        np.testing.assert_allclose(r.act[e, :L, 0], 0.5 * np.arange(L))
    # ...and keeps counting afterwards (the policy still runs, its output is masked).
    np.testing.assert_allclose(r.act[:, :, 0], np.broadcast_to(0.5 * np.arange(T_TOY), (E_TOY, T_TOY)))
    # obs[t] is what the policy saw before act[t]: obs[t+1] = obs[t] + act[t] while alive.
    L = r.lengths[0]
    np.testing.assert_allclose(r.obs[0, 1:L], r.obs[0, : L - 1] + r.act[0, : L - 1], rtol=1e-5)


def test_rollout_deterministic_and_cached():
    key = jax.random.PRNGKey(7)
    a = rollout(COUNTDOWN, noisy_policy, 0.0, key, E_TOY, T_TOY)
    size = _rollout_jit._cache_size()
    b = rollout(COUNTDOWN, noisy_policy, 1.0, key, E_TOY, T_TOY)  # new params value, same shapes
    c = rollout(COUNTDOWN, noisy_policy, 0.0, key, E_TOY, T_TOY)
    assert _rollout_jit._cache_size() == size  # no re-jit for repeated shapes/static args
    np.testing.assert_array_equal(a.returns, c.returns)
    np.testing.assert_array_equal(a.lengths, c.lengths)
    assert not np.allclose(a.returns, b.returns)
    d = rollout(COUNTDOWN, noisy_policy, 0.0, jax.random.PRNGKey(8), E_TOY, T_TOY)
    assert not np.allclose(a.returns, d.returns)
    assert a.obs is None and a.mask is None  # trajectory only on request
    # episode_length defaults to the env's documented field.
    with pytest.raises(ValueError, match="episode_length"):
        rollout(COUNTDOWN, noisy_policy, 0.0, key, E_TOY)


@pytest.mark.slow
def test_rollout_real_env_hopper():
    """A real MJX rollout: random-ish actions make the hopper fall before T."""
    env = envs.make("hopper")
    T = 40

    def policy(params, carry, obs, key):
        return params * jax.random.uniform(key, (env.action_size,), minval=-1, maxval=1), carry

    r = jax.device_get(rollout(env, policy, 1.0, jax.random.PRNGKey(0), 2, T, return_trajectory=True))
    assert r.obs.shape == (2, T, env.observation_size) and np.isfinite(r.obs[r.mask]).all()
    np.testing.assert_allclose(r.returns, (r.reward * r.mask).sum(1), rtol=1e-5)
    done_any = (r.done > 0).any(1)
    first = np.where(done_any, np.argmax(r.done > 0, axis=1) + 1, T)
    np.testing.assert_array_equal(r.lengths, first)
    assert "reward_forward" in r.info or "x_velocity" in r.info
