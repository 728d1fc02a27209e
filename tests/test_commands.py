"""Hidden-variable mechanisms of the demonstrations (envs/commands.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import commands


def _run_schedule(schedule, steps, seed=0):
    info = schedule.init(jax.random.PRNGKey(seed))
    modes = [int(info["mode"])]
    step = jax.jit(schedule.advance)
    for _ in range(steps - 1):
        info = step(info)
        modes.append(int(info["mode"]))
    return np.array(modes)


def _segments(modes):
    change = np.flatnonzero(np.diff(modes)) + 1
    bounds = np.concatenate([[0], change, [len(modes)]])
    return np.diff(bounds), modes[bounds[:-1]]


def test_schedule_is_semi_markov_with_bounded_segments():
    sched = commands.Schedule(3, min_steps=5, max_steps=9)
    modes = _run_schedule(sched, 400)
    lengths, values = _segments(modes)
    inner = lengths[1:-1]  # the first and last segments are cut by the window
    assert inner.size > 20
    assert inner.min() >= 5 and inner.max() <= 9
    assert len(np.unique(inner)) > 2  # durations are random, not a fixed period
    assert np.all(values[1:] != values[:-1])  # a switch always changes the value
    assert set(values.tolist()) == {0, 1, 2}


def test_fixed_schedule_never_switches():
    modes = _run_schedule(commands.Schedule(3, min_steps=1, max_steps=2, fixed=2), 50)
    assert np.all(modes == 2)


@pytest.mark.parametrize("kwargs", [dict(num_values=1), dict(num_values=2, min_steps=0),
                                    dict(num_values=2, min_steps=5, max_steps=4), dict(num_values=2, fixed=2)])
def test_schedule_rejects_bad_settings(kwargs):
    with pytest.raises(ValueError):
        commands.Schedule(**kwargs)


def test_unknown_task_has_no_mechanism():
    with pytest.raises(ValueError, match="no hidden-variable mechanism"):
        commands.training_env("reacher", None)


@pytest.fixture(scope="module")
def swimmer():
    return envs.make("swimmer")


def test_speed_command_observation_and_reward(swimmer):
    env = commands.SpeedCommand(swimmer, (0.05, 0.1), commands.Schedule(2, min_steps=3, max_steps=3))
    assert env.observation_size == swimmer.observation_size + 2 and env.hidden_size == 2
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    state = reset(jax.random.PRNGKey(1))
    act = jnp.full((env.action_size,), 0.5)
    modes = []
    for _ in range(7):
        mode = int(state.info["mode"])
        onehot = np.asarray(state.obs[-2:])
        np.testing.assert_array_equal(onehot, np.eye(2)[mode])  # the observed command is the one in force
        nxt = step(state, act)
        v = float(nxt.metrics["x_velocity"])
        target = (0.05, 0.1)[mode]
        expected = float(nxt.metrics["task_reward"]) - v + (target - abs(v - target))
        np.testing.assert_allclose(float(nxt.reward), expected, rtol=1e-5, atol=1e-6)
        assert float(nxt.metrics["command_speed"]) == pytest.approx(target)
        modes.append(mode)
        state = nxt
    assert modes[:3] == [modes[0]] * 3 and modes[3] != modes[0]  # segments of exactly 3 steps


@pytest.mark.slow
def test_hidden_stage_rests_with_zero_action(swimmer):
    env = commands.HiddenStage(swimmer, commands.Schedule(2, min_steps=2, max_steps=2))
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    act = jnp.ones((env.action_size,))
    for _ in range(4):
        mode = int(state.info["mode"])
        nxt = step(state, act)
        plain = jax.jit(swimmer.step)(state, act if mode == 1 else jnp.zeros_like(act))
        np.testing.assert_allclose(np.asarray(nxt.obs), np.asarray(plain.obs), atol=1e-6)
        assert int(nxt.info["step_mode"]) == mode
        state = nxt


def test_demo_env_markov_control_holds_the_middle_speed(swimmer):
    env = commands.demo_env("swimmer", swimmer, markov=True)
    assert env.schedule.fixed == 1
    assert commands.demo_env("pusher", swimmer, markov=True) is swimmer
    assert isinstance(commands.demo_env("pusher", swimmer), commands.HiddenStage)
