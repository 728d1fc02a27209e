"""The seven SPFFO tasks that Brax 0.14.2 already provides on MJX.

``make_brax_task(name, **kw)`` builds the class that
``brax.envs.get_environment(name, backend='mjx', **kw)`` would build (Brax's default
backend is 'generalized', so 'mjx' is passed explicitly). All seven construct and
step on MJX in brax 0.14.2; the swimmer does not (see ``envs/swimmer.py``). Models,
rewards, observations and termination are Brax's, unchanged. The one addition is
``FastObservationSize``: Brax's ``observation_size`` property runs an eager
(op-by-op, unjitted) MJX reset, about 20 s per call on this CPU; tracing the same
reset abstractly with ``jax.eval_shape`` gives the same shape in under a second.

Termination: hopper, walker2d, ant and humanoid set ``done`` when unhealthy (Brax
defaults); pusher, halfcheetah and humanoidstandup never terminate (horizon only).

Contacts (checked on Brax's MJCFs, geom pairs MJX will test after contype/
conaffinity and parent filtering; no <pair>/<exclude> in any):

    task             geoms  pairs  which
    hopper             5      1    foot-floor
    walker2d           8      3    both feet / legs - floor
    halfcheetah        9      5    feet / shins / thighs / head - floor
    ant               18      4    the 4 feet - floor
    humanoid          18      2    the 2 feet - floor (MJX solver 1 iteration, 4 ls)
    humanoidstandup   18      9    all body parts - floor (needed: it starts lying down)
    pusher            21      6    3 floor + 3 wrist-object (the pushing contacts)

No model has self-collision pairs (capsule-capsule between body parts), so none
pays for contacts it doesn't need, and no model was changed.

Speed on this project's 2-core CPU, MJX, 16 envs, zero actions, jitted ``lax.scan``
after compilation (``steps_per_second``, 100 steps; re-measure with
``python -m envs.brax_tasks``), measured with no other job on the machine:

    task             control dt   env steps/s (16 envs)
    swimmer            0.040         24172   (no contacts)
    ant                0.050          6064
    hopper             0.008          6035
    humanoid           0.015          4155
    halfcheetah        0.050          3974
    walker2d           0.008          3142
    humanoidstandup    0.015          1799
    pusher             0.050            17

An earlier table here showed hopper, walker2d and ant at 17-25 steps/s: the timed call
was compiling a second time (a stepped state differs from a reset one in weak types), now
warmed up twice. Pusher's slowness is real (about 0.9 s per step of 16 envs, no
recompilation; nv 11, 21 geoms, solver iterations 20, ls_iterations 50); its cause (its
collision pairs or solver settings) is not pinned down, and nothing was changed.
"""

from __future__ import annotations

import time
from typing import Any

import jax
import jax.numpy as jnp
from brax.envs.ant import Ant
from brax.envs.base import Env
from brax.envs.half_cheetah import Halfcheetah
from brax.envs.hopper import Hopper
from brax.envs.humanoid import Humanoid
from brax.envs.humanoidstandup import HumanoidStandup
from brax.envs.pusher import Pusher
from brax.envs.walker2d import Walker2d


class FastObservationSize:
    """Mixin: ``observation_size`` from an abstract trace of ``reset`` (no eager MJX)."""

    @property
    def observation_size(self):
        obs = jax.eval_shape(self.unwrapped.reset, jax.random.PRNGKey(0)).obs
        if isinstance(obs, jax.ShapeDtypeStruct):
            return obs.shape[-1]
        return jax.tree.map(lambda x: x.shape, obs)


def _fast(cls: type) -> type:
    return type(cls.__name__, (FastObservationSize, cls), {"__doc__": cls.__doc__})


#: Our task name -> Brax's class (the one brax.envs.get_environment(name) builds).
BRAX_CLASSES: dict[str, type] = {
    "humanoid": Humanoid,
    "pusher": Pusher,
    "walker2d": Walker2d,
    "humanoidstandup": HumanoidStandup,
    "ant": Ant,
    "hopper": Hopper,
    "halfcheetah": Halfcheetah,
}
BRAX_TASKS: tuple[str, ...] = tuple(BRAX_CLASSES)
_FAST = {name: _fast(cls) for name, cls in BRAX_CLASSES.items()}


def make_brax_task(name: str, **overrides: Any) -> Env:
    """Brax's env ``name`` on MJX; ``overrides`` go to its constructor."""
    overrides.setdefault("backend", "mjx")
    return _FAST[name](**overrides)


def steps_per_second(env: Env, num_envs: int = 16, num_steps: int = 100, seed: int = 0) -> float:
    """Env (control) steps/s of ``num_envs`` vmapped envs under a jitted scan, after compiling."""
    reset = jax.jit(jax.vmap(env.reset))
    zero = jnp.zeros((num_envs, env.action_size))

    @jax.jit
    def run(state):
        def body(s, _):
            s = jax.vmap(env.step)(s, zero)
            return s, ()

        return jax.lax.scan(body, state, None, length=num_steps)[0]

    state = reset(jax.random.split(jax.random.PRNGKey(seed), num_envs))
    # Two warm-up calls: a stepped state can differ from a reset one in weak types, which
    # compiles `run` a second time; timing the second call would time that compile.
    state = jax.block_until_ready(run(state))
    state = jax.block_until_ready(run(state))
    t0 = time.perf_counter()
    jax.block_until_ready(run(state))
    return num_envs * num_steps / (time.perf_counter() - t0)


if __name__ == "__main__":
    import sys

    import envs

    for name in sys.argv[1:] or [n for n in envs.NAMES if n != "biped"]:
        env = envs.make(name)
        print(f"{name:16s} {float(env.dt):.3f} s  {steps_per_second(env):8.0f}", flush=True)
