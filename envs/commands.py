"""Hidden variables that make a task's demonstrations non-Markov (docs/design.md section 4).

Two mechanisms, both with the variable switching on a semi-Markov schedule (a segment
lasts a uniform number of control steps in [min_steps, max_steps], then the variable
jumps to a different value chosen uniformly):

``SpeedCommand`` (the six locomotion tasks): the expert is trained and run with a target
forward speed appended to its observation as a one-hot; the forward-reward term
``w * v_x`` of the task is replaced by ``w * (v_c - |v_x - v_c|)``, which equals it at
the target, has the same slope below it and penalises overshoot. The recorded
demonstration drops the one-hot, so the same observed state gets different actions
depending on the hidden command. ``metrics['task_reward']`` keeps the task's own reward.

``HiddenStage`` (pusher, humanoidstandup): the demonstrator alternates between a working
stage (the PPO expert acts) and a resting stage (zero action: limp motors), like a person
who pauses mid-task. The expert is trained on the plain task; only the demonstrator wraps
it, and the stage is not in the observation.

Both keep their state in ``state.info`` (Brax's auto-reset keeps ``info``, so the schedule
runs on across episode boundaries during PPO training).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State, Wrapper


@dataclass(frozen=True)
class Schedule:
    """Semi-Markov switching: segments of uniform length in [min_steps, max_steps]."""

    num_values: int
    min_steps: int = 100
    max_steps: int = 300
    fixed: int | None = None  # hold this value forever: the Markov control of a dataset

    def __post_init__(self):
        if self.num_values < 2:
            raise ValueError(f"a hidden variable needs at least 2 values, got {self.num_values}")
        if not 1 <= self.min_steps <= self.max_steps:
            raise ValueError(f"need 1 <= min_steps <= max_steps, got {self.min_steps}, {self.max_steps}")
        if self.fixed is not None and not 0 <= self.fixed < self.num_values:
            raise ValueError(f"fixed value {self.fixed} outside [0, {self.num_values})")

    def init(self, rng: jax.Array) -> dict:
        k_value, k_len, k_next = jax.random.split(rng, 3)
        mode = jax.random.randint(k_value, (), 0, self.num_values) if self.fixed is None else jnp.asarray(self.fixed, jnp.int32)
        return {
            "mode": mode,
            "mode_steps_left": self._duration(k_len),
            "mode_rng": k_next,
        }

    def advance(self, info: dict) -> dict:
        """The next step's value: the same until the segment ends, then a different one."""
        rng, k_shift, k_len = jax.random.split(info["mode_rng"], 3)
        ended = (info["mode_steps_left"] <= 1) & (self.fixed is None)
        shift = jax.random.randint(k_shift, (), 1, self.num_values)  # never the same value
        mode = jnp.where(ended, (info["mode"] + shift) % self.num_values, info["mode"])
        left = jnp.where(ended, self._duration(k_len), info["mode_steps_left"] - 1)
        return {"mode": mode, "mode_steps_left": left, "mode_rng": rng}

    def _duration(self, rng):
        return jax.random.randint(rng, (), self.min_steps, self.max_steps + 1)


class SpeedCommand(Wrapper):
    """A target forward speed, hidden from the demonstrations: see the module docstring.

    Observation = task observation ++ one_hot(command, len(speeds)).
    """

    def __init__(self, env: Env, speeds: tuple[float, ...], schedule: Schedule | None = None,
                 forward_weight: float | None = None):
        super().__init__(env)
        self.speeds = tuple(float(s) for s in speeds)
        self.schedule = schedule or Schedule(len(self.speeds))
        if self.schedule.num_values != len(self.speeds):
            raise ValueError(f"schedule has {self.schedule.num_values} values for {len(self.speeds)} speeds")
        # Ant's forward reward is v_x (weight 1) with no attribute; the others store it.
        self.forward_weight = forward_weight if forward_weight is not None else float(
            getattr(env, "_forward_reward_weight", 1.0))

    @property
    def observation_size(self) -> int:
        return self.env.observation_size + len(self.speeds)

    @property
    def hidden_size(self) -> int:
        """Trailing observation entries that a demonstration must drop."""
        return len(self.speeds)

    def _obs(self, obs, mode):
        return jnp.concatenate([obs, jax.nn.one_hot(mode, len(self.speeds), dtype=obs.dtype)])

    def reset(self, rng: jax.Array) -> State:
        rng, k_cmd = jax.random.split(rng)
        state = self.env.reset(rng)
        cmd = self.schedule.init(k_cmd)
        info = {**state.info, **cmd}
        metrics = {**state.metrics, "task_reward": jnp.zeros(()), "command_speed": jnp.zeros(())}
        return state.replace(obs=self._obs(state.obs, cmd["mode"]), info=info, metrics=metrics)

    def step(self, state: State, action: jax.Array) -> State:
        mode = state.info["mode"]
        inner = state.replace(obs=state.obs[: self.env.observation_size])
        nxt = self.env.step(inner, action)
        target = jnp.asarray(self.speeds)[mode]
        v = nxt.metrics["x_velocity"]
        w = self.forward_weight
        reward = nxt.reward - w * v + w * (target - jnp.abs(v - target))
        info = {**nxt.info, **self.schedule.advance(state.info)}
        metrics = {**nxt.metrics, "task_reward": nxt.reward, "command_speed": target}
        return nxt.replace(obs=self._obs(nxt.obs, info["mode"]), reward=reward, info=info, metrics=metrics)


class HiddenStage(Wrapper):
    """Working (mode 1: the policy's action) or resting (mode 0: zero action) stages.

    The wrapper overrides the action inside ``step``; ``info['mode']`` is the stage the
    step was taken in. Use it to wrap the env a demonstrator runs, not the training env.
    """

    def __init__(self, env: Env, schedule: Schedule | None = None):
        super().__init__(env)
        self.schedule = schedule or Schedule(2, min_steps=50, max_steps=250)
        if self.schedule.num_values != 2:
            raise ValueError("HiddenStage has exactly two stages (rest, work)")

    @property
    def hidden_size(self) -> int:
        return 0

    def reset(self, rng: jax.Array) -> State:
        rng, k_stage = jax.random.split(rng)
        state = self.env.reset(rng)
        stage = self.schedule.init(k_stage)
        return state.replace(info={**state.info, **stage, "step_mode": stage["mode"]},
                             metrics={**state.metrics, "task_reward": jnp.zeros(())})

    def step(self, state: State, action: jax.Array) -> State:
        mode = state.info["mode"]
        nxt = self.env.step(state, jnp.where(mode == 1, action, jnp.zeros_like(action)))
        info = {**nxt.info, **self.schedule.advance(state.info), "step_mode": mode}
        return nxt.replace(info=info, metrics={**nxt.metrics, "task_reward": nxt.reward})


#: Per task: the mechanism and its values. Speeds (m/s) sit inside what the PPO experts reach.
SPEEDS: dict[str, tuple[float, ...]] = {
    "ant": (0.75, 1.5, 2.5),
    "halfcheetah": (1.5, 3.0, 5.0),
    "hopper": (0.75, 1.5, 2.5),
    "walker2d": (0.75, 1.5, 2.5),
    "humanoid": (0.5, 1.0, 1.5),
    "swimmer": (0.03, 0.06, 0.09),
}
STAGED: tuple[str, ...] = ("pusher", "humanoidstandup")


def training_env(task: str, env: Env) -> Env:
    """The env an expert is trained on: commanded for locomotion, the plain task otherwise."""
    if task in SPEEDS:
        return SpeedCommand(env, SPEEDS[task])
    if task in STAGED:
        return env
    raise ValueError(f"no hidden-variable mechanism for task {task!r}; have {sorted(SPEEDS) + list(STAGED)}")


def demo_env(task: str, env: Env, markov: bool = False) -> Env:
    """The env a demonstrator runs: the training env, with the hidden stage for staged tasks.

    ``markov=True`` gives the Markov control: the middle speed held for every whole episode
    (the dropped one-hot is then a constant), or the plain task with the expert always working.
    """
    if task in SPEEDS:
        speeds = SPEEDS[task]
        return SpeedCommand(env, speeds, Schedule(len(speeds), fixed=len(speeds) // 2) if markov else None)
    if task in STAGED:
        return env if markov else HiddenStage(env)
    return training_env(task, env)


def describe(task: str) -> str:
    """One line for a dataset or expert card."""
    if task in SPEEDS:
        return (f"SpeedCommand: target forward speed in {list(SPEEDS[task])} m/s as a one-hot in the expert's "
                "observation (dropped from the demos), switching on a semi-Markov schedule (segments of "
                "100-300 steps); forward reward w*v_x replaced by w*(v_c - |v_x - v_c|)")
    if task in STAGED:
        return ("HiddenStage: the demonstrator alternates between working (PPO expert acts) and resting "
                "(zero action) on a semi-Markov schedule (segments of 50-250 steps); stage not observed")
    if task == "biped":
        return "gait clock: the model-based expert's phase, not in the observation"
    raise ValueError(f"no hidden-variable mechanism for task {task!r}")
