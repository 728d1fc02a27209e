"""Evaluation rollouts: one jitted program, ``vmap`` over episodes, ``lax.scan`` over time.

Policies follow SPFFO's ``make_policy`` signature and may carry state (the previous
option, a gait clock, ...):

    policy_fn(params, carry, obs[ds], key) -> (action[da], carry)
    init_carry: () -> carry        (None for stateless policies: the carry is ())

Conventions for one episode of T = episode_length steps:
    obs[t]    observation the policy saw at step t (obs[0] comes from env.reset)
    act[t]    its action;  reward[t], done[t] the env's response to it
    mask[t]   True for steps before and including the first done
    return    sum_t mask[t] * reward[t];  length = sum_t mask[t]  (T if never done)
After the first done the env state is frozen (the step is still computed, because
the batch runs in lock step, but its result is discarded), so a fallen robot's
physics cannot blow up into NaNs that would leak into later obs.

Compilation is cached: the jitted program is keyed on (env, policy_fn, init_carry,
num_episodes, episode_length, return_trajectory) by identity plus the shapes of
params and rng, so repeated calls with the same objects do not re-trace. Pass the
same function objects each call (not a fresh lambda) to benefit.
"""

from __future__ import annotations

from functools import partial
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
from brax.envs.base import Env

PolicyFn = Callable[[Any, Any, jax.Array, jax.Array], tuple[jax.Array, Any]]


class Rollout(NamedTuple):
    """Per-episode results; trajectory fields are None unless requested.

    returns [E] float, lengths [E] int32;
    obs [E,T,ds], act [E,T,da], reward [E,T], done [E,T], mask [E,T] bool,
    info: dict of [E,T,...] (the env's ``state.metrics`` and ``state.info`` after
    each step; ``info`` entries win on a name clash).
    """

    returns: jax.Array
    lengths: jax.Array
    obs: Optional[jax.Array] = None
    act: Optional[jax.Array] = None
    reward: Optional[jax.Array] = None
    done: Optional[jax.Array] = None
    mask: Optional[jax.Array] = None
    info: Optional[dict] = None


def _episode(env: Env, policy_fn: PolicyFn, init_carry, episode_length: int, return_trajectory: bool, params, key):
    """One episode from ``key``; see the module docstring for the conventions."""
    reset_key, policy_key = jax.random.split(key)
    state = env.reset(reset_key)
    carry = init_carry() if init_carry is not None else ()

    def body(c, step_key):
        state, carry, alive, ret, length = c
        action, carry = policy_fn(params, carry, state.obs, step_key)
        nxt = env.step(state, action)
        # `alive` = no done before this step, so this step (the first done included) counts.
        reward = jnp.where(alive, nxt.reward, 0.0)
        ret = ret + reward
        length = length + alive.astype(jnp.int32)
        new_alive = alive & (nxt.done == 0)
        # Freeze the state once done (see module docstring); keeps shapes static.
        state_out = jax.tree.map(lambda n, o: jnp.where(new_alive, n, o), nxt, state)
        # ...but the done step's obs/reward/done must be the real ones, which `nxt` holds.
        ys = None
        if return_trajectory:
            info = {**nxt.metrics, **nxt.info}
            ys = (state.obs, action, nxt.reward, nxt.done, alive, info)
        return (state_out, carry, new_alive, ret, length), ys

    c0 = (state, carry, jnp.asarray(True), jnp.zeros((), jnp.float32), jnp.zeros((), jnp.int32))
    keys = jax.random.split(policy_key, episode_length)
    (_, _, _, ret, length), ys = jax.lax.scan(body, c0, keys)
    if not return_trajectory:
        return Rollout(ret, length)
    obs, act, reward, done, mask, info = ys
    return Rollout(ret, length, obs, act, reward, done, mask, info)


@partial(
    jax.jit,
    static_argnames=("env", "policy_fn", "init_carry", "num_episodes", "episode_length", "return_trajectory"),
)
def _rollout_jit(env, policy_fn, init_carry, num_episodes, episode_length, return_trajectory, params, rng):
    keys = jax.random.split(rng, num_episodes)
    run = partial(_episode, env, policy_fn, init_carry, episode_length, return_trajectory)
    # params are shared by all episodes (in_axes=None), keys are per episode.
    return jax.vmap(run, in_axes=(None, 0))(params, keys)


def rollout(
    env: Env,
    policy_fn: PolicyFn,
    params: Any,
    rng: jax.Array,
    num_episodes: int,
    episode_length: Optional[int] = None,
    init_carry: Optional[Callable[[], Any]] = None,
    return_trajectory: bool = False,
) -> Rollout:
    """Run ``num_episodes`` (E) episodes of ``episode_length`` (T) steps in one jitted program.

    Args:
      env: Brax-API env (e.g. from ``envs.make``), unwrapped: the horizon is handled here.
      policy_fn: ``(params, carry, obs[ds], key) -> (action[da], carry)``.
      params: pytree passed unchanged to every call of ``policy_fn``.
      rng: PRNG key; episode e uses ``split(rng, E)[e]`` for its reset and policy keys.
      num_episodes: E.
      episode_length: T; defaults to ``env.episode_length`` (1000 for ``envs.make`` envs).
      init_carry: ``() -> carry`` for stateful policies, None for stateless ones (carry ``()``).
      return_trajectory: also return obs/act/reward/done/mask/info of shape [E, T, ...].

    Returns:
      ``Rollout`` with ``returns [E]`` (reward summed up to and including the first
      done) and ``lengths [E]`` (steps up to and including the first done, T if none).
    """
    if episode_length is None:
        episode_length = getattr(env, "episode_length", None)
        if episode_length is None:
            raise ValueError("episode_length not given and env has no episode_length field")
    return _rollout_jit(
        env, policy_fn, init_carry, int(num_episodes), int(episode_length), bool(return_trajectory), params, rng
    )
