"""Patrol with a signal: patrol (``envs/patrol.py``) whose expert also signals its next target.

The task is patrol's: the same trident, the same cyclic order, the same success rule and
reward, the same observation (x, y, vx, vy). The action gains two entries: besides the
velocity command (vx, vy) the expert sets a *signal* (sx, sy), the unit vector along the
arm of the target it goes to next, like a driver's indicator set from the moment the
previous target was reached. The signal moves nothing: the physics reads the velocity
command only, and the observation does not show the signal. So the hidden stage, the next
target, decides the whole signal of every step, while it still shows in the state only on
the arms, as in patrol.

Why this variant. On patrol, the next target decides the velocity at the junction only (a
few steps per trip); everywhere else the expert's motion is the same whatever the stage.
Maximum likelihood of the actions then pays little for options that carry the stage (about
log 3 nats per trip) and more for options that cut the trips into motion phases, which is
what EM finds (``results/README.md``). Here the stage is written into every action, as it
is when a demonstrator's hidden intent shows in a channel the state does not record (a turn
signal, a gaze, a gripper command): the case in which a model with options can find the
stage from the demos alone. The pair of tasks separates "the stage decides a rare choice"
from "the stage shows in the actions throughout" with everything else equal.

What is hidden. The stage is ``next_target`` (patrol's own bookkeeping: the successor in
the cycle of the last target visited, the leg at reset), which advances on the visit, at a
target's disc. The expert still chooses the arm at J from it: on the way out it equals
patrol's leg, which advances back at the hub.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from brax.envs.base import State

from envs import patrol

NUM_TARGETS = patrol.NUM_TARGETS
#: One line for the dataset card.
MECHANISM = ("patrol next target, signalled: patrol's cyclic order, with the expert's action also holding a unit "
             "vector along the arm of the next target, jittered by N(0, 0.1^2) (moves nothing, not observed); the "
             "next target is not in the observation")
SIGNAL_SIZE = 2


class PatrolSignal(patrol.Patrol):
    """Patrol with action [4] = (vx, vy, sx, sy); the signal (sx, sy) moves nothing.

    ``signal_noise``: the std of the jitter on the expert's signal (a hand's pointing, not a
    constant). A signal that is exactly the same vector for every step of a stage is a
    deterministic action entry: a Gaussian policy head then shrinks its std there to the
    floor, and the 1/std^2 weight of those entries drowns the velocity's gradient. With the
    signal exact, BC given the true stage succeeded in 0% of episodes (3 seeds) where it
    succeeds in 100% on patrol.
    """

    def __init__(self, signal_noise: float = 0.1, **kwargs):
        super().__init__(**kwargs)
        if not signal_noise >= 0.0:
            raise ValueError(f"signal_noise {signal_noise}: need a std >= 0")
        self.signal_noise = float(signal_noise)

    @property
    def action_size(self) -> int:
        return super().action_size + SIGNAL_SIZE

    def step(self, state: State, action: jax.Array) -> State:
        """Patrol's step on the velocity command; the stage is the next target (patrol's reset
        already starts both at the leg)."""
        nxt = super().step(state, action[:-SIGNAL_SIZE])
        return nxt.replace(info={**nxt.info, "stage": nxt.info["next_target"]})

    @functools.cached_property
    def expert(self):
        """(params, init_carry, policy_fn) of the signalling patroller, for ``StageObservation(env)``."""
        return (), patrol.expert_init_carry, functools.partial(_expert_policy, self)


def signal_of(maze, target: jax.Array) -> jax.Array:
    """[2]: the unit vector along the arm (from J) of ``target``."""
    arm = jnp.asarray(maze.ends)[target] - jnp.asarray(maze.junction)
    return arm / jnp.linalg.norm(arm)


def _expert_policy(env: PatrolSignal, params, carry, obs, key):
    """Patrol's expert (reading the next target where patrol's reads the leg), plus the signal.

    The jitter draws from a key of its own, so the motion is patrol's for the same key."""
    act, carry = patrol._expert_policy(env, params, carry, obs, key)
    target = jnp.argmax(obs[4:4 + NUM_TARGETS])
    jitter = env.signal_noise * jax.random.normal(jax.random.fold_in(key, 1), (SIGNAL_SIZE,))
    return jnp.concatenate([act, signal_of(env.maze, target) + jitter]), carry
