"""Task registry: ``make(name, **overrides)`` for the nine SPFFO tasks and the staged ones.

``NAMES`` are the nine tasks of Table 2 (other code derives Table 2's columns from it);
``STAGED_NAMES`` are the point-mass memory tasks (``envs/patrol.py``, ``envs/cue.py``,
``envs/patrol_signal.py``),
whose hidden stage is needed for success and barely visible in the state;
``VARIANT_NAMES`` are harder variants of a staged task with an env of their own;
``ALL_NAMES`` is all three. ``make`` accepts any of ``ALL_NAMES``.

Every env returned follows Brax's ``Env`` API on the MJX backend
(``reset(rng) -> State``, ``step(state, action) -> State``, ``observation_size``,
``action_size``) with the task's standard termination in ``state.done``.

Episode length. ``make`` returns the *unwrapped* env and records the horizon in
the documented field ``env.episode_length`` (1000 for every task, as in Gym/Brax).
It is not baked in as a wrapper because the two consumers want it differently:
``envs.rollout.rollout`` scans a fixed number of steps and masks after the first
done itself, while Brax's trainers add their own ``EpisodeWrapper`` via
``brax.envs.training.wrap(env, episode_length=env.episode_length)`` (wrapping
twice would double-count steps).
"""

from __future__ import annotations

from typing import Any, Callable

from brax.envs.base import Env

from envs import brax_tasks

#: Control steps per episode for every task (Gym/Brax convention).
EPISODE_LENGTH = 1000

NAMES: tuple[str, ...] = (
    "humanoid",
    "pusher",
    "walker2d",
    "swimmer",
    "biped",
    "humanoidstandup",
    "ant",
    "hopper",
    "halfcheetah",
)


#: The staged memory tasks: not Table 2 columns. Each sets its own episode_length.
STAGED_NAMES: tuple[str, ...] = ("patrol", "cue", "patrol_signal")
#: Harder variants of a staged task that need an env of their own (results/stages_hard.md), with
#: no dataset in data/demos: their demos are made under data/demos/variants/ (`make variants`).
#: patrol_long: patrol on a 30 m stem (the shipped 1.5 m), 3000-step episodes, so that the
#: leg must be remembered over 500-1500 steps (the expert's spans, a slow test of tests/test_stages.py;
#: shipped: 39-186). Its oracle failed its check (results/stages_hard.md: normalised by the stem's
#: spread, J is too small for BC's MLP to resolve), so patrol_far carries the leg as long with the
#: shipped proportions: every length FAR_SCALE times the shipped one, speeds unchanged, episodes
#: FAR_SCALE times longer (the expert's spans about FAR_SCALE times the shipped ones).
VARIANT_NAMES: tuple[str, ...] = ("patrol_long", "patrol_far")
ALL_NAMES: tuple[str, ...] = NAMES + STAGED_NAMES + VARIANT_NAMES
#: The env module of each staged task and variant (its MECHANISM, expert and path scorers).
STAGED_MODULES: dict[str, str] = {"patrol": "patrol", "cue": "cue", "patrol_signal": "patrol_signal",
                                  "patrol_long": "patrol", "patrol_far": "patrol"}


def _make_patrol(**overrides: Any) -> Env:
    from envs.patrol import Patrol

    return Patrol(**overrides)


#: patrol_long's trident and horizon (VARIANT_NAMES).
LONG_STEM, LONG_EPISODE = 30.0, 3000
#: patrol_far's factor: the shipped patrol with every length 10 times longer, 5000-step episodes.
FAR_SCALE = 10


def _make_patrol_long(**overrides: Any) -> Env:
    from envs.patrol import Patrol
    from envs.pointmass import Maze

    return Patrol(**{"maze": Maze(stem=LONG_STEM), "episode_length": LONG_EPISODE, **overrides})


def _make_patrol_far(**overrides: Any) -> Env:
    from envs.patrol import Patrol
    from envs.pointmass import Maze

    k = FAR_SCALE  # every length of patrol times k, its speeds unchanged: k times slower
    return Patrol(**{"maze": Maze(stem=1.5 * k, arm=0.35 * k), "visit_radius": 0.1 * k, "hub_radius": 0.15 * k,
                     "park_radius": 0.1 * k, "scale": k, "episode_length": 500 * k, **overrides})


def _make_patrol_signal(**overrides: Any) -> Env:
    from envs.patrol_signal import PatrolSignal

    return PatrolSignal(**overrides)


def _make_cue(**overrides: Any) -> Env:
    from envs.cue import Cue

    return Cue(**overrides)


def _make_swimmer(**overrides: Any) -> Env:
    from envs.swimmer import Swimmer

    return Swimmer(**overrides)


def _make_biped(**overrides: Any) -> Env:
    # Imported here so the registry works before envs/biped.py exists.
    try:
        from envs.biped import Biped
    except ModuleNotFoundError as e:
        if e.name not in ("envs.biped",):
            raise  # a real missing dependency inside envs/biped.py
        raise ImportError(
            "The 'biped' task is not available yet: envs/biped.py (class Biped) "
            "has not been added to this checkout."
        ) from e
    return Biped(**overrides)


def _brax(name: str) -> Callable[..., Env]:
    return lambda **overrides: brax_tasks.make_brax_task(name, **overrides)


_FACTORIES: dict[str, Callable[..., Env]] = {
    **{name: _brax(name) for name in brax_tasks.BRAX_TASKS},
    "swimmer": _make_swimmer,
    "biped": _make_biped,
    "patrol": _make_patrol,
    "cue": _make_cue,
    "patrol_signal": _make_patrol_signal,
    "patrol_long": _make_patrol_long,
    "patrol_far": _make_patrol_far,
}
assert set(_FACTORIES) == set(ALL_NAMES)


def make(name: str, **overrides: Any) -> Env:
    """Build task ``name`` (one of ``ALL_NAMES``: ``NAMES``, ``STAGED_NAMES``, ``VARIANT_NAMES``) on MJX.

    ``overrides`` go to the env's constructor (e.g. ``ctrl_cost_weight=...``,
    ``n_frames=...``, ``terminate_when_unhealthy=False``). The returned env carries
    ``env.episode_length``: EPISODE_LENGTH unless the env sets its own (see module docstring).
    Raises ValueError for an unknown name (listing the valid ones).
    """
    if name not in _FACTORIES:
        raise ValueError(f"Unknown env {name!r}; valid names: {', '.join(ALL_NAMES)}")
    env = _FACTORIES[name](**overrides)
    # An env that has its own horizon (the biped's episode_length argument) keeps it.
    if not hasattr(env, "episode_length"):
        env.episode_length = EPISODE_LENGTH
    return env
