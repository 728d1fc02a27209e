"""Patrol: visit three targets in a fixed cyclic order, through a shared hub and stem.

The task. A point mass (``envs/pointmass.py``, velocity commands) lives in a trident: hub
H at the origin, a stem up to the junction J, three short arms from J to the targets T0
(left), T1 (straight on), T2 (right). The expert patrols the targets in the order
T0 -> T1 -> T2 -> T0 -> ..., each trip going H -> J -> T_k -> J -> H. Back at the hub it
stops on a random parking spot (uniform in a 0.1 m disc) and waits: it creeps at 5 cm/s
to the hub's edge before it speeds up the stem, so the wait lasts 0-4 s depending on the
spot (a random dwell, semi-Markov in time). Episodes last 500 steps (50 s; about 6 trips).

What is hidden. The stage is the *leg*: the target the current trip is for. It advances
to the next target in the cycle when the mass comes back to the hub (within
``hub_radius``) after a visit. The observation is (x, y, vx, vy) only. At the hub, while
waiting, and on the whole stem the state is the same whatever the leg. That is why the
targets hang off one shared stem rather than each on a spoke of its own (there the
position would name the leg), and why the expert stops on a fresh random spot (stopping
erases the arm it came from). Only the arms show the leg; the hub and the stem take most
of the time, which keeps the leg's observability low (``spffo_jax/evaluation/observability.py``). The
choice the leg decides is taken at J on the way out, so a flat policy there must guess or
average (the mean of left, straight and right is straight: it visits T1 every time).

Why the expert moves as it does (each choice fixed a way in which BC given the true leg,
the oracle, failed to copy it, while the flat policy's failure must come from the leg alone):
the wait is a creep, a function of the state, not a rest for a random time (a mean-action
policy cannot copy a random time at rest: it parked for good); at a target it U-turns at
speed instead of stopping and reversing (near rest, arriving and leaving look alike and the
copy turned back before it was in); it passes J at a moderate speed (faster, its turns were
too wide to copy; a long slow approach made going out and coming back alike).

Success. ``state.info`` keeps the env's own bookkeeping: ``next_target`` (the successor in
the cycle of the last target visited; at reset, the leg), ``visits``, ``prefix`` (how many
of the first visits were each in order), ``success`` = the first ``n_required`` (default 4)
visits are all in order, and ``pos`` (the position after the step). A visit is in order
when it is the successor of the previous one; the first visit of an episode always is. The
first leg is drawn at reset and shown to no policy but the expert and the oracle, and no
history precedes it, so no imitator could know it: demanding it would cap every policy
without the stage at 1/3 whatever it remembers. What success measures is the memory: each
later trip must go to the successor of the last target visited. A visit is the first entry
into a target's disc (``visit_radius``) after being at the hub: jitter at a disc's edge is
one visit. A policy that picks a target uniformly at random succeeds with probability
3^-3 ~ 4%; one that always goes straight on never does. Reward: +1 for a visit in order,
-1 for one out of order, 0 otherwise (sparse, so the stored rewards compress well).

``success_from_path`` scores a recorded path the same way, without the env.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import State

from envs import pointmass as P

NUM_TARGETS = 3
#: One line for the dataset card.
MECHANISM = ("patrol leg: which of three targets (visited in a fixed cyclic order through a shared hub and "
             "stem, with a random wait at the hub) the current trip is for; not in the observation")


class Patrol(P.PointMassEnv):
    """Cyclic patrol of the trident's three targets; obs [4] = (x, y, vx, vy), action [2]."""

    num_stages = NUM_TARGETS

    def __init__(self, episode_length: int = 500, n_required: int = 4, maze: P.Maze = P.Maze(),
                 visit_radius: float = 0.1, hub_radius: float = 0.15, park_radius: float = 0.1,
                 creep_speed: float = 0.05, scale: float = 1.0, **kwargs):
        super().__init__(**kwargs)
        if maze.num_ends != NUM_TARGETS:
            raise ValueError(f"patrol has {NUM_TARGETS} targets, the maze has {maze.num_ends} ends")
        if not 0.0 < creep_speed < 1.0:
            raise ValueError(f"creep_speed {creep_speed}: need a speed in (0, 1) m/s")
        self.episode_length = int(episode_length)
        self.n_required = int(n_required)
        self.maze = maze
        self.visit_radius, self.hub_radius, self.park_radius = visit_radius, hub_radius, park_radius
        self.creep_speed = float(creep_speed)
        # The expert's lengths (braking distances, U-turn radius, switching tolerances) times
        # `scale`, its speeds unchanged: with a maze and radii `scale` times the shipped ones the
        # same patrol, slowed down in time `scale` times (patrol_far, envs/registry.py).
        if not scale > 0:
            raise ValueError(f"scale {scale}: need a length factor > 0")
        self.scale = float(scale)

    def reset(self, rng: jax.Array) -> State:
        """At rest on a random spot of the hub's disc, the first leg uniform over the targets."""
        k_pos, k_leg = jax.random.split(rng)
        ps = self._init(jnp.asarray(self.maze.hub) + P.disc_sample(k_pos, self.park_radius))
        leg = jax.random.randint(k_leg, (), 0, NUM_TARGETS)
        minus1 = jnp.asarray(-1, jnp.int32)
        zero = jnp.zeros((), jnp.int32)
        info = {"stage": leg, "next_target": leg, "visits": zero, "prefix": zero, "armed": jnp.asarray(True),
                "visit": minus1, "success": jnp.asarray(False), "step": zero, "pos": ps.q[:2]}
        return State(ps, self._xyv(ps), jnp.zeros(()), jnp.zeros(()), {"in_order_visits": zero}, info)

    def step(self, state: State, action: jax.Array) -> State:
        """Physics, then the bookkeeping of the module docstring (visits, prefix, leg)."""
        ps = self.pipeline_step(state.pipeline_state, jnp.clip(action, -1.0, 1.0))
        pos, i = ps.q[:2], state.info
        now = P.inside(pos, jnp.asarray(self.maze.ends), self.visit_radius)
        # A visit is the first entry into a target on a trip: re-entering (jitter at the edge
        # of the disc) before the hub is one visit, not an out-of-order second one.
        visit = jnp.where((now >= 0) & i["armed"], now, -1)
        visited = visit >= 0
        in_order = visited & ((visit == i["next_target"]) | (i["visits"] == 0))  # the first is free
        prefix = i["prefix"] + (in_order & (i["prefix"] == i["visits"])).astype(jnp.int32)
        next_target = jnp.where(visited, (visit + 1) % NUM_TARGETS, i["next_target"])
        at_hub = jnp.linalg.norm(pos - jnp.asarray(self.maze.hub)) < self.hub_radius
        info = {"stage": jnp.where(at_hub, next_target, i["stage"]), "next_target": next_target,
                "visits": i["visits"] + visited.astype(jnp.int32), "prefix": prefix,
                "armed": at_hub | (i["armed"] & ~visited), "visit": visit, "success": prefix >= self.n_required,
                "step": i["step"] + 1, "pos": pos}
        reward = jnp.where(visited, jnp.where(in_order, 1.0, -1.0), 0.0)
        metrics = {"in_order_visits": state.metrics["in_order_visits"] + in_order.astype(jnp.int32)}
        return state.replace(pipeline_state=ps, obs=self._xyv(ps), reward=reward, metrics=metrics, info=info)

    @functools.cached_property
    def expert(self):
        """(params, init_carry, policy_fn) of the scripted patroller, for ``StageObservation(env)``.

        Cached, so every call hands ``envs.rollout`` the same function objects (one compile).
        """
        return (), expert_init_carry, functools.partial(_expert_policy, self)


# Expert phases: stem out (from the parking spot), arm out, U-turn round the target, arm back,
# stem back (to a new parking spot).
OUT_STEM, OUT_ARM, UTURN, IN_ARM, IN_STEM = range(5)
V_PASS = 0.6  # through J, braking over the last SLOW_J metres only: a long slow approach to J made
SLOW_J = 0.15  # going out and coming back look alike; a faster pass turned too wide to be imitated
# At a target the expert does not stop and reverse (near rest, arriving and leaving look alike,
# and BC turned back before it was in): it slows to V_TURN and U-turns clockwise on a circle of
# R_TURN whose top passes R_TURN beyond the target, coming back on a lane 2 R_TURN to the right.
V_TURN, R_TURN = 0.5, 0.07
RAMP = 4.0  # 1/s: leaving the hub, the speed grows with the height above the hub's edge


def leave_speed(y, creep: float, scale: float = 1.0):
    """Cruise speed on the way out, a function of the height alone: a creep of ``creep`` m/s
    up to the hub's edge (y = park radius), then a ramp to 1 m/s. Because it depends on the
    state only, a Markov policy can copy the wait; a wait at rest for a random time it could
    not (the mean of staying and going is a push the damping cancels: BC parked for good)."""
    return jnp.clip(creep + RAMP / scale * (y - 0.1 * scale), creep, 1.0)


def _uturn(pos, centre, speed=V_TURN, radius=R_TURN, gain=4.0):
    """Velocity command circling ``centre`` clockwise at ``speed``, held on ``radius``."""
    rel = pos - centre
    rho = jnp.maximum(jnp.linalg.norm(rel), 1e-6)
    radial = rel / rho
    tangent = jnp.stack([radial[1], -radial[0]])  # clockwise
    return jnp.clip(speed * tangent + gain * (radius - rho) * radial, -1.0, 1.0)


def expert_init_carry():
    return {"phase": jnp.asarray(OUT_STEM, jnp.int32), "park": jnp.zeros(2), "target": jnp.asarray(0, jnp.int32),
            "started": jnp.asarray(False)}


def _expert_policy(env: Patrol, params, carry, obs, key):
    """The patroller: reads the leg from the one-hot that ``StageObservation`` appends."""
    pos, vel = obs[:2], obs[2:4]
    leg = jnp.argmax(obs[4:4 + NUM_TARGETS]).astype(jnp.int32)
    hub, j, ends = (jnp.asarray(x) for x in (env.maze.hub, env.maze.junction, env.maze.ends))
    c = dict(carry)
    c["park"] = jnp.where(c["started"], c["park"], pos)  # first call: the episode starts parked
    phase, target, park = c["phase"], c["target"], c["park"]

    def turn_geometry(k):
        u = (ends[k] - j) / jnp.linalg.norm(ends[k] - j)
        right = jnp.stack([u[1], -u[0]])
        return u, right, ends[k] + R_TURN * env.scale * right  # arm direction, its right normal, U-turn centre

    k = env.scale  # every length below; 1.0 multiplies exactly, so the shipped demos are unchanged
    u, right, centre = turn_geometry(target)
    near_j = jnp.linalg.norm(pos - j) < 0.1 * k
    go = {OUT_STEM: near_j, OUT_ARM: jnp.dot(pos - ends[target], u) >= -0.02 * k,
          UTURN: (jnp.dot(pos - centre, right) > 0) & (jnp.dot(pos - centre, u) <= 0), IN_ARM: near_j,
          IN_STEM: jnp.linalg.norm(pos - park) < 0.03 * k}
    switch = jnp.select([phase == p for p in go], list(go.values()), False)
    new_phase = jnp.where(switch, (phase + 1) % 5, phase)
    target = jnp.where(switch & (phase == OUT_STEM), leg, target)  # the leg chooses the arm at J
    u, right, centre = turn_geometry(target)
    # The next parking spot is drawn on leaving a target; its height sets the next wait.
    park = jnp.where(switch & (phase == UTURN), hub + P.disc_sample(key, env.park_radius), park)
    # Segment (a -> b, cruise speed, speed at b, braking distance) of each phase but the U-turn.
    lane = ends[target] + 2 * R_TURN * k * right
    a = jnp.stack([park, j, j, lane, j])[new_phase]
    b = jnp.stack([j, ends[target], ends[target], j, park])[new_phase]
    v_cruise = jnp.where(new_phase == OUT_STEM, leave_speed(pos[1] - hub[1], env.creep_speed, k), 1.0)
    v_end = jnp.asarray([V_PASS, V_TURN, V_TURN, V_PASS, 0.0])[new_phase]
    slow = jnp.asarray([SLOW_J * k, 0.15 * k, 0.15 * k, SLOW_J * k, 0.3 * k])[new_phase]
    act = P.track(pos, vel, a, b, jnp.minimum(v_end, v_cruise), v_cruise=v_cruise, slow=slow, lookahead=0.15 * k)
    act = jnp.where(new_phase == UTURN, _uturn(pos, centre, radius=R_TURN * k, gain=4.0 / k), act)
    return act, {"phase": new_phase, "park": park, "target": target, "started": jnp.asarray(True)}


def visit_steps(xy: np.ndarray, maze: P.Maze = P.Maze(), visit_radius: float = 0.1,
                hub_radius: float = 0.15) -> list[tuple[int, int]]:
    """(step, target) of every visit of a recorded path ``xy[T, 2]`` (positions after each step),
    as the env counts them: the first entry into a target's disc after the path was last in
    the hub's disc (the start counts as at the hub)."""
    xy = np.asarray(xy, np.float64)
    d = np.linalg.norm(xy[:, None] - np.asarray(maze.ends)[None], axis=-1)
    at_hub = np.linalg.norm(xy - np.asarray(maze.hub), axis=-1) < hub_radius
    visits, armed = [], True
    for t in range(len(xy)):
        if armed and (d[t] < visit_radius).any():
            visits.append((t, int(np.argmax(d[t] < visit_radius))))
            armed = False
        armed = armed or bool(at_hub[t])
    return visits


def success_from_path(xy: np.ndarray, n_required: int = 4, **geometry) -> dict:
    """Score a recorded path ``xy[T, 2]`` (positions after each step) as the env does.

    Returns {'visits': [target, ...] in order (``visit_steps``), 'prefix': how many leading
    visits were each the successor of the previous (the first always counts), 'success':
    prefix >= n_required}. ``geometry``: visit_steps' maze and radii.
    """
    visits = [k for _, k in visit_steps(xy, **geometry)]
    expected, prefix = None, 0
    for k in visits:
        if expected is not None and k != expected:
            break
        prefix, expected = prefix + 1, (k + 1) % NUM_TARGETS
    return {"visits": visits, "prefix": prefix, "success": prefix >= n_required}


def next_target_labels(ds, maze: P.Maze = P.Maze(), visit_radius: float = 0.1, hub_radius: float = 0.15) -> np.ndarray:
    """int [N, T]: the env's ``next_target`` at every step of patrol demos (the successor of the
    last target visited; before the first visit, the leg the episode starts with, ``ds.mode[:, 0]``).

    The demos' mode is the leg, which advances back at the hub; this one advances on the visit,
    at a target's disc: a state that names the target, so the switch is a function of the
    state alone, which pi_H(o_t | s_t, o_{t-1}) can express exactly. (The leg's switch comes on
    the first step inside the hub, the same states as the wait that follows: no function of the
    state can tell it.) Diagnostic labels for a fit with options, not a learner's input."""
    out = np.zeros(ds.mask.shape, np.int32)
    for n in range(ds.num_trajectories):
        length = int(ds.mask[n].sum())
        label, start = int(ds.mode[n, 0]), 0
        # obs[t] is the position before step t; the visit at step t is seen in obs[t + 1].
        for t, k in visit_steps(ds.obs[n, 1:length, :2], maze, visit_radius, hub_radius):
            out[n, start:t + 1] = label
            label, start = (k + 1) % NUM_TARGETS, t + 1
        out[n, start:length] = label
    return out


def memory_spans(xy: np.ndarray, maze: P.Maze = P.Maze(), margin: float = 0.05, hub_radius: float = 0.15) -> list[int]:
    """Steps a policy must carry the leg across, per trip of a recorded path ``xy[T, 2]``.

    Only an arm shows the leg (beyond J by more than ``margin``, in y); the stem and the hub
    show none. A span is a stretch off the arms that passes through the hub, between two
    stretches on them: from leaving the arm of one target to entering the next arm, which is
    where the leg's choice is seen. A policy whose memory is shorter than a span (a flat one,
    or HIPS, whose subgoal lasts at most ``max_segment_length`` steps and is drawn from the
    current state) reaches J knowing nothing of the last target. Stretches that skip the hub
    (jitter about J's height) are not trips and do not count."""
    xy = np.asarray(xy, np.float64)
    on_arm = xy[:, 1] > float(maze.junction[1]) + margin
    at_hub = np.linalg.norm(xy - np.asarray(maze.hub), axis=-1) < hub_radius
    arm_steps = np.flatnonzero(on_arm)
    return [int(b - a - 1) for a, b in zip(arm_steps[:-1], arm_steps[1:]) if b - a > 1 and at_hub[a + 1:b].any()]
