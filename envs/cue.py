"""Cue: a T-maze memory task. A cue is shown for a few steps; go to the goal it named.

The task. The point mass (``envs/pointmass.py``, velocity commands) starts at rest on a
random spot of the start's disc (S = the hub, radius ``start_radius``), below a stem that
leads to the junction J and three arms with a goal at each end (G0 left, G1 straight on,
G2 right). For the first ``cue_steps`` observations (default 3) the observation carries
the cue, a one-hot of the goal to reach; afterwards those entries read 0. The expert
creeps at ``creep_speed`` (5 cm/s) to the start disc's edge, speeds up the stem (its speed
a function of the height alone, patrol's ``leave_speed``), passes J as patrol's expert
does and turns into the cued arm. The creep makes a random wait (0-4 s, set by the start
spot) that is a function of the state: an earlier version waited at rest for a random
time, which a mean-action policy cannot copy (BC and BC given the cue parked at the start
for good). The episode ends (``done``) when the mass enters any goal's disc
(``goal_radius``); the horizon, 150 steps, leaves room for the executed noise of the demos
(DART: a push down the start disc lengthens the creep; the clean expert takes 30-60 steps)
and for a slower policy than the expert. The creep and the long stem keep the cue's
observability low: only the first steps and the short arms show it.

What is hidden. The stage is the cue. The observation is (x, y, vx, vy, cue[3]) with the
cue zeroed after the first steps, so on the stem and at J, where the choice is made, the
state is the same for every cue (the expert's path does not depend on it until J: it
does not drift towards the goal, which would write the cue into the position). A flat
policy at J cannot know the cue: averaging the three arms takes it straight on (success
1/3, when the cue was G1), guessing gives 1/3 too. Options can carry the cue from the
first steps to J.

Why this design beside patrol (``envs/patrol.py``): patrol's memory is of the agent's own
past (which target it visited last), this task's is of an observation that went away;
each trial is short and the choice is made once.

Success. ``info['success']`` is True once the mass entered the cued goal before any
other (the episode ends at the first goal, so a wrong one cannot be corrected);
``info['pos']`` is the position after the step. Reward +1 for the cued goal, -1 for a
wrong one, 0 otherwise. ``success_from_path`` scores a recorded path the same way.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import State

from envs import pointmass as P
from envs.patrol import SLOW_J, V_PASS, V_TURN, leave_speed

NUM_CUES = 3
#: One line for the dataset card.
MECHANISM = ("cue: which of three goals a one-hot shown only in the first 3 observations named; zeroed "
             "afterwards, needed at the junction")


class Cue(P.PointMassEnv):
    """Cued three-arm maze; obs [7] = (x, y, vx, vy, cue one-hot or zeros), action [2]."""

    num_stages = NUM_CUES

    def __init__(self, episode_length: int = 150, cue_steps: int = 3, maze: P.Maze = P.Maze(),
                 goal_radius: float = 0.1, start_radius: float = 0.1, creep_speed: float = 0.05, **kwargs):
        super().__init__(**kwargs)
        if maze.num_ends != NUM_CUES:
            raise ValueError(f"cue has {NUM_CUES} goals, the maze has {maze.num_ends} ends")
        if not 1 <= cue_steps < episode_length:
            raise ValueError(f"cue_steps {cue_steps}: need 1 <= cue_steps < episode_length ({episode_length})")
        if not 0.0 < creep_speed < 1.0:
            raise ValueError(f"creep_speed {creep_speed}: need a speed in (0, 1) m/s")
        self.episode_length = int(episode_length)
        self.cue_steps = int(cue_steps)
        self.maze = maze
        self.goal_radius, self.start_radius = goal_radius, start_radius
        self.creep_speed = float(creep_speed)

    def _obs(self, ps, cue, step):
        shown = jax.nn.one_hot(cue, NUM_CUES) * (step < self.cue_steps)
        return jnp.concatenate([self._xyv(ps), shown])

    def reset(self, rng: jax.Array) -> State:
        """At rest on a random spot of the start's disc; the cue uniform over the goals."""
        k_pos, k_cue = jax.random.split(rng)
        ps = self._init(jnp.asarray(self.maze.hub) + P.disc_sample(k_pos, self.start_radius))
        cue = jax.random.randint(k_cue, (), 0, NUM_CUES)
        zero = jnp.zeros((), jnp.int32)
        info = {"stage": cue, "reached": jnp.asarray(-1, jnp.int32), "success": jnp.asarray(False), "step": zero,
                "pos": ps.q[:2]}
        return State(ps, self._obs(ps, cue, zero), jnp.zeros(()), jnp.zeros(()), {}, info)

    def step(self, state: State, action: jax.Array) -> State:
        ps = self.pipeline_step(state.pipeline_state, jnp.clip(action, -1.0, 1.0))
        i = state.info
        reached = P.inside(ps.q[:2], jnp.asarray(self.maze.ends), self.goal_radius)
        hit = reached >= 0
        step = i["step"] + 1
        info = {"stage": i["stage"], "reached": reached, "success": reached == i["stage"], "step": step,
                "pos": ps.q[:2]}
        reward = jnp.where(hit, jnp.where(reached == i["stage"], 1.0, -1.0), 0.0)
        return state.replace(pipeline_state=ps, obs=self._obs(ps, i["stage"], step), reward=reward,
                             done=hit.astype(jnp.float32), info=info)

    @functools.cached_property
    def expert(self):
        """(params, init_carry, policy_fn) of the scripted runner, for ``StageObservation(env)``."""
        return (), expert_init_carry, functools.partial(_expert_policy, self)


STEM, ARM = range(2)


def expert_init_carry():
    return {"phase": jnp.asarray(STEM, jnp.int32), "start": jnp.zeros(2), "started": jnp.asarray(False)}


def _expert_policy(env: Cue, params, carry, obs, key):
    """Creep, run up the stem, turn into the cued arm; the cue read from the appended one-hot.
    The stem and J are patrol's way out (its speeds and braking), which BC given the stage
    copies (``envs/patrol.py``); only the arm differs with the cue."""
    del params, key
    pos, vel = obs[:2], obs[2:4]
    cue = jnp.argmax(obs[4 + NUM_CUES:4 + 2 * NUM_CUES]).astype(jnp.int32)
    hub, j, ends = (jnp.asarray(x) for x in (env.maze.hub, env.maze.junction, env.maze.ends))
    start = jnp.where(carry["started"], carry["start"], pos)  # first call: the episode starts at rest
    phase = carry["phase"]
    new_phase = jnp.where((phase == STEM) & (jnp.linalg.norm(pos - j) < 0.1), ARM, phase)
    on_stem = new_phase == STEM
    v_cruise = jnp.where(on_stem, leave_speed(pos[1] - hub[1], env.creep_speed), 1.0)
    act = P.track(pos, vel, jnp.where(on_stem, start, j), jnp.where(on_stem, j, ends[cue]),
                  jnp.minimum(jnp.where(on_stem, V_PASS, V_TURN), v_cruise), v_cruise=v_cruise,
                  slow=jnp.where(on_stem, SLOW_J, 0.15))
    return act, {"phase": new_phase, "start": start, "started": jnp.asarray(True)}


def success_from_path(xy: np.ndarray, cue: int, maze: P.Maze = P.Maze(), goal_radius: float = 0.1) -> dict:
    """Score a recorded path ``xy[T, 2]`` (positions after each step): the first goal entered
    is the cued one. Returns {'reached': goal index or -1, 'step': its step or -1, 'success'}."""
    hits = P.entries(xy, maze.ends, goal_radius)
    step, reached = hits[0] if hits else (-1, -1)
    return {"reached": reached, "step": step, "success": reached == int(cue)}
