"""SPFFO's nine tasks (NAMES), the staged memory tasks (STAGED_NAMES) and their harder variants
with an env of their own (VARIANT_NAMES) on MuJoCo MJX, and jitted vmapped rollouts.

    env = envs.make("hopper")            # Brax Env API, MJX backend
    env.episode_length                   # 1000
    out = envs.rollout(env, policy_fn, params, rng, num_episodes=8, episode_length=1000)
"""

from envs import _quiet

_quiet.install()  # before mujoco.mjx and brax are first imported

from envs.registry import ALL_NAMES, EPISODE_LENGTH, NAMES, STAGED_NAMES, VARIANT_NAMES, make  # noqa: E402
from envs.rollout import Rollout, rollout  # noqa: E402

__all__ = ["ALL_NAMES", "EPISODE_LENGTH", "NAMES", "STAGED_NAMES", "VARIANT_NAMES", "make", "Rollout", "rollout"]
