"""SPFFO's nine tasks on MuJoCo MJX, and jitted vmapped rollouts.

    env = envs.make("hopper")            # Brax Env API, MJX backend
    env.episode_length                   # 1000
    out = envs.rollout(env, policy_fn, params, rng, num_episodes=8, episode_length=1000)
"""

from envs.registry import EPISODE_LENGTH, NAMES, make
from envs.rollout import Rollout, rollout

__all__ = ["EPISODE_LENGTH", "NAMES", "make", "Rollout", "rollout"]
