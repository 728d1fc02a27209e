"""The seven SPFFO tasks that Brax 0.14.2 already provides on MJX.

``make_brax_task(name, **kw)`` is ``brax.envs.get_environment(name, backend='mjx', **kw)``
(Brax's default backend is 'generalized', so 'mjx' is passed explicitly). All seven
construct and step on MJX in brax 0.14.2; the swimmer does not (see ``envs/swimmer.py``).
Models, rewards, observations and termination are Brax's, unchanged.
"""

from __future__ import annotations

from typing import Any

from brax import envs as brax_envs
from brax.envs.base import Env

#: Our task name -> Brax registry name.
BRAX_TASKS: dict[str, str] = {
    "humanoid": "humanoid",
    "pusher": "pusher",
    "walker2d": "walker2d",
    "humanoidstandup": "humanoidstandup",
    "ant": "ant",
    "hopper": "hopper",
    "halfcheetah": "halfcheetah",
}


def make_brax_task(name: str, **overrides: Any) -> Env:
    """Brax's env ``name`` on MJX; ``overrides`` go to its constructor."""
    overrides.setdefault("backend", "mjx")
    return brax_envs.get_environment(BRAX_TASKS[name], **overrides)
