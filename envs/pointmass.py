"""What the staged memory tasks share: a point mass on MJX, a forked maze, a path tracker.

The tasks (``envs/patrol.py``, ``envs/cue.py``) are built so that the expert's next move
depends on history the observation does not show, and so that success, not only the
return, needs that history. Both use one geometry, a *trident*: a hub (or start) at the
origin, a straight stem up to a junction J, and ``K`` short arms from J to the ends
(targets or goals), spread at ``arm_angles`` from the stem's direction:

                 T0   T1   T2
                   \\   |   /
                    \\  |  /
                       J
                       |          stem: shared by every trip, whatever the hidden stage
                       |
                       H

Why a shared stem rather than targets all around the hub: on a spoke that leads to one
target only, the position names the target, so a classifier reads the hidden stage off
the state wherever the mass is on its way. On the shared stem (and at the hub) every
stage looks the same; only the short arms reveal it. The choice the hidden stage decides
is taken at J, where the state (position J, velocity up the stem) is the same for every
stage: a flat policy there can only average the arms (it goes straight on, to the middle
end) or guess.

Model: ``envs/assets/pointmass.xml``, a 1 kg ball on two slide joints, each with a velocity
servo (the action is the commanded velocity in m/s, [-1, 1] per axis; at most 4 N), no
contacts, no gravity, 25 ms Euler steps, 4 per control step (``dt`` = 0.1 s). Observation
of the base env: (x, y, vx, vy).

``StageObservation`` appends the true stage (``state.info['stage']``) as a one-hot: the
env of the Markov control data, of the oracle, and of the scripted experts, which read
the stage from it (the demonstrations then drop those entries, as the speed-command
tasks drop their command).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import PipelineEnv, State, Wrapper
from brax.io import mjcf
from etils import epath

from envs.brax_tasks import FastObservationSize

XML = epath.Path(__file__).parent / "assets" / "pointmass.xml"


@dataclasses.dataclass(frozen=True)
class Maze:
    """The trident: hub at the origin, stem up the y axis to J, arms from J to the ends."""

    stem: float = 1.5
    arm: float = 0.35
    arm_angles: tuple[float, ...] = (-np.pi / 4, 0.0, np.pi / 4)  # from the stem's direction (+y)

    @property
    def num_ends(self) -> int:
        return len(self.arm_angles)

    @property
    def hub(self) -> np.ndarray:
        return np.zeros(2, np.float32)

    @property
    def junction(self) -> np.ndarray:
        return np.array([0.0, self.stem], np.float32)

    @property
    def ends(self) -> np.ndarray:
        """[K, 2]: arm k ends at J + arm * (sin, cos)(angle_k); angle < 0 is to the left (-x)."""
        a = np.asarray(self.arm_angles)
        return (self.junction + self.arm * np.stack([np.sin(a), np.cos(a)], -1)).astype(np.float32)


class PointMassEnv(FastObservationSize, PipelineEnv):
    """The ball on MJX; subclasses add the task (reset, step, info)."""

    def __init__(self, n_frames: int = 4, backend: str = "mjx", **kwargs):
        if backend != "mjx":
            raise ValueError(f"the point-mass tasks run on backend='mjx' only, got {backend!r}")
        super().__init__(sys=mjcf.load(XML), backend=backend, n_frames=n_frames, **kwargs)

    def _init(self, pos: jax.Array):
        return self.pipeline_init(pos, jnp.zeros(2))

    @staticmethod
    def _xyv(pipeline_state) -> jax.Array:
        return jnp.concatenate([pipeline_state.q[:2], pipeline_state.qd[:2]])


class StageObservation(Wrapper):
    """obs ++ one_hot(info['stage'], num_stages): the hidden stage made observable."""

    @property
    def num_stages(self) -> int:
        return self.env.num_stages

    @property
    def observation_size(self) -> int:
        return self.env.observation_size + self.num_stages

    @property
    def hidden_size(self) -> int:
        """Trailing observation entries that a non-Markov demonstration drops."""
        return self.num_stages

    def _obs(self, state: State) -> State:
        hot = jax.nn.one_hot(state.info["stage"], self.num_stages, dtype=state.obs.dtype)
        return state.replace(obs=jnp.concatenate([state.obs, hot]))

    def reset(self, rng: jax.Array) -> State:
        return self._obs(self.env.reset(rng))

    def step(self, state: State, action: jax.Array) -> State:
        inner = state.replace(obs=state.obs[: self.env.observation_size])
        return self._obs(self.env.step(inner, action))


def disc_sample(key: jax.Array, radius: float) -> jax.Array:
    """A point uniform in the disc of ``radius`` around the origin."""
    k_r, k_a = jax.random.split(key)
    r = radius * jnp.sqrt(jax.random.uniform(k_r))
    a = 2 * jnp.pi * jax.random.uniform(k_a)
    return r * jnp.stack([jnp.cos(a), jnp.sin(a)])


def inside(pos: jax.Array, centres: jax.Array, radius: float) -> jax.Array:
    """Index of the disc (``radius`` around a row of ``centres``) holding ``pos``, or -1."""
    hit = jnp.linalg.norm(centres - pos, axis=-1) < radius
    return jnp.where(hit.any(), jnp.argmax(hit), -1)


def entries(xy: np.ndarray, centres: np.ndarray, radius: float) -> list[tuple[int, int]]:
    """(step, disc) for every entry of the path ``xy[T, 2]`` into a disc: the numpy
    counterpart of the envs' in-loop bookkeeping, for scoring a recorded path."""
    d = np.linalg.norm(np.asarray(xy, np.float64)[:, None] - np.asarray(centres)[None], axis=-1)
    hit = d < radius
    cur = np.where(hit.any(1), hit.argmax(1), -1)
    prev = np.concatenate([[-1], cur[:-1]])
    return [(int(t), int(cur[t])) for t in np.flatnonzero((cur >= 0) & (cur != prev))]


def _unit(x: jax.Array) -> jax.Array:
    n = jnp.linalg.norm(x)
    return jnp.where(n > 1e-6, x / jnp.maximum(n, 1e-6), jnp.zeros_like(x))


def track(pos, vel, a, b, v_end, v_cruise=1.0, slow=0.3, lookahead: float = 0.15) -> jax.Array:
    """Velocity command [2] that follows the segment a -> b and arrives at b at speed ``v_end``.

    A carrot ``lookahead`` ahead of the projection of ``pos`` on the segment pulls any
    sideways error back onto the line within a few tenths of a metre, so the path along a
    segment hardly depends on how the mass entered it (what keeps the stem uninformative
    about the arm just left). The speed ramps from ``v_cruise`` to ``v_end`` over the last
    ``slow`` metres; with ``v_end = 0`` and a = b it holds the point (a P law). ``vel`` is
    unused (the actuator is a velocity servo) but kept so experts see the whole state.
    """
    del vel
    seg = b - a
    length = jnp.linalg.norm(seg)
    u = _unit(seg)
    s = jnp.clip(jnp.dot(pos - a, u) + lookahead, 0.0, length)
    carrot = a + s * u
    remaining = jnp.linalg.norm(b - pos)
    speed = v_end + (v_cruise - v_end) * jnp.clip(remaining / slow, 0.0, 1.0)
    return jnp.clip(speed * _unit(carrot - pos), -1.0, 1.0)


def episode_success(info: dict, mask) -> np.ndarray:
    """bool [..., E]: the episode succeeded at some valid step (``info['success']`` from a
    rollout, [..., E, T]: a leading seed axis allowed)."""
    return np.any(np.asarray(info["success"]) & np.asarray(mask), axis=-1)
