"""Swimmer on the MJX backend.

Brax 0.14.2's ``Swimmer`` only accepts ``backend='generalized'``. This is the same
task ported to MJX: the same MJCF (Brax's ``envs/assets/swimmer.xml``, i.e. Gym's
swimmer: 3 capsule links, 2 hinge motors with gear 150, viscosity 0.1 and density
4000 fluid drag, 10 ms timestep), the same 4 physics steps per control step
(dt = 0.04 s), and the same reward, observation and reset distribution as Brax's /
Gym's Swimmer-v4:

    obs    [8] = (qpos[2:5] (rot, rot2, rot3), qvel[0:5])
    action [2] in [-1, 1] (motor torques on rot2, rot3)
    reward     = forward_reward_weight * (x_after - x_before) / dt
                 - ctrl_cost_weight * |action|^2
    done       = 0 always (the swimmer has no failure state; the horizon is the
                 1000-step episode limit, applied by the caller)

Raw MJX simulates this model like MuJoCo C (fluid forces included, see
``tests/test_envs.py`` for the comparison with ``mujoco.mj_step``). The model has no
contacts at all (every swimmer geom has contype = conaffinity = 0), so there is
nothing to prune for MJX speed.
"""

from brax import base
from brax.envs.base import PipelineEnv, State
from brax.io import mjcf
from etils import epath
import jax
from jax import numpy as jp

from envs.brax_tasks import FastObservationSize

# The Gym/Brax asset, not a copy: any upstream fix to the model applies here too.
SWIMMER_XML = epath.resource_path("brax") / "envs/assets/swimmer.xml"


class Swimmer(FastObservationSize, PipelineEnv):
    """Brax/Gym swimmer (obs [8], action [2]) simulated with MJX."""

    def __init__(
        self,
        forward_reward_weight: float = 1.0,
        ctrl_cost_weight: float = 1e-4,
        reset_noise_scale: float = 0.1,
        exclude_current_positions_from_observation: bool = True,
        backend: str = "mjx",
        **kwargs,
    ):
        if backend != "mjx":
            # The point of this class is MJX; Brax's own Swimmer covers 'generalized'.
            raise ValueError(f"envs.swimmer.Swimmer supports backend='mjx' only, got {backend!r}")
        sys = mjcf.load(SWIMMER_XML)
        kwargs["n_frames"] = kwargs.get("n_frames", 4)  # Gym's frame_skip: dt = 0.04 s
        super().__init__(sys=sys, backend=backend, **kwargs)
        self._forward_reward_weight = forward_reward_weight
        self._ctrl_cost_weight = ctrl_cost_weight
        self._reset_noise_scale = reset_noise_scale
        self._exclude_current_positions_from_observation = exclude_current_positions_from_observation

    def reset(self, rng: jax.Array) -> State:
        """qpos = init_q + U(-s, s)[5], qvel = U(-s, s)[5], s = reset_noise_scale."""
        _, rng1, rng2 = jax.random.split(rng, 3)
        qpos = self.sys.init_q + self._noise(rng1)
        qvel = self._noise(rng2)
        pipeline_state = self.pipeline_init(qpos, qvel)
        obs = self._get_obs(pipeline_state)
        reward, done, zero = jp.zeros(3)
        metrics = {
            "reward_fwd": zero,
            "reward_ctrl": zero,
            "x_position": zero,
            "y_position": zero,
            "distance_from_origin": zero,
            "x_velocity": zero,
            "y_velocity": zero,
            "forward_reward": zero,
        }
        return State(pipeline_state, obs, reward, done, metrics)

    def step(self, state: State, action: jax.Array) -> State:
        """One control step (4 physics steps); reward as in the module docstring."""
        pipeline_state0 = state.pipeline_state
        pipeline_state = self.pipeline_step(pipeline_state0, action)
        xy_position = pipeline_state.q[:2]
        x_velocity = (xy_position[0] - pipeline_state0.q[0]) / self.dt
        y_velocity = (xy_position[1] - pipeline_state0.q[1]) / self.dt
        forward_reward = self._forward_reward_weight * x_velocity
        ctrl_cost = self._ctrl_cost_weight * jp.sum(jp.square(action))
        obs = self._get_obs(pipeline_state)
        reward = forward_reward - ctrl_cost
        # A new dict rather than Brax's in-place update, so the input state is untouched.
        metrics = dict(
            state.metrics,
            reward_fwd=forward_reward,
            reward_ctrl=-ctrl_cost,
            x_position=xy_position[0],
            y_position=xy_position[1],
            distance_from_origin=jp.linalg.norm(xy_position),
            x_velocity=x_velocity,
            y_velocity=y_velocity,
            forward_reward=forward_reward,
        )
        return state.replace(pipeline_state=pipeline_state, obs=obs, reward=reward, metrics=metrics)

    def _get_obs(self, pipeline_state: base.State) -> jax.Array:
        """[8] = joint angles (without the x, y slider positions) and all 5 velocities."""
        q, qd = pipeline_state.q, pipeline_state.qd
        if self._exclude_current_positions_from_observation:
            q = q[2:]
        return jp.concatenate((q, qd))

    def _noise(self, rng: jax.Array, dim: int = 5) -> jax.Array:
        s = self._reset_noise_scale
        return jax.random.uniform(rng, (dim,), minval=-s, maxval=s)
