"""Saved experts (Brax PPO or SAC): load one as a ``policy_fn`` for ``envs.rollout``.

An expert is two files under ``data/experts/``: ``<task>.msgpack`` (the running-statistics
normaliser and the policy network's parameters, flax msgpack) and ``<task>.json`` (the
card: PPO hyper-parameters, env steps, wall time, device, returns, and the network sizes
needed to rebuild the policy). ``experiments/train_experts.py`` writes both.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, NamedTuple

import flax.serialization
import jax
import jax.numpy as jnp
from brax.training.acme import running_statistics, specs
from brax.training.agents.ppo import networks as ppo_networks
from brax.training.agents.sac import networks as sac_networks

EXPERTS_DIR = Path(__file__).resolve().parents[1] / "data" / "experts"


class Expert(NamedTuple):
    task: str
    params: Any  # (normaliser state, policy params)
    policy_fn: Any  # (params, carry, obs, key) -> (action, carry); deterministic
    sample_fn: Any  # the same, sampling from the tanh-Gaussian
    card: dict


def make_networks(observation_size: int, action_size: int, policy_hidden: tuple[int, ...]):
    return ppo_networks.make_ppo_networks(
        observation_size,
        action_size,
        preprocess_observations_fn=running_statistics.normalize,
        policy_hidden_layer_sizes=tuple(policy_hidden),
    )


def make_sac_networks(observation_size: int, action_size: int, hidden: tuple[int, ...]):
    """Brax's SAC networks (policy and Q), as ``experiments/train_experts.py --trainer sac`` trains them."""
    return sac_networks.make_sac_networks(
        observation_size,
        action_size,
        preprocess_observations_fn=running_statistics.normalize,
        hidden_layer_sizes=tuple(hidden),
    )


def params_template(networks, observation_size: int, key=None):
    """Pytree with the saved parameters' structure: (normaliser state, policy params)."""
    key = jax.random.PRNGKey(0) if key is None else key
    normalizer = running_statistics.init_state(specs.Array((observation_size,), jnp.float32))
    return normalizer, networks.policy_network.init(key)


def to_bytes(normalizer_params, policy_params) -> bytes:
    return flax.serialization.to_bytes((normalizer_params, policy_params))


def _policy_fns(networks, trainer: str = "ppo"):
    make_policy = (sac_networks if trainer == "sac" else ppo_networks).make_inference_fn(networks)

    def policy_fn(params, carry, obs, key):
        return make_policy(params, deterministic=True)(obs, key)[0], carry

    def sample_fn(params, carry, obs, key):
        return make_policy(params, deterministic=False)(obs, key)[0], carry

    return policy_fn, sample_fn


def load(task: str, directory: str | Path = EXPERTS_DIR) -> Expert:
    """The expert of ``task``; a clear error if it has not been trained."""
    directory = Path(directory)
    card_path, params_path = directory / f"{task}.json", directory / f"{task}.msgpack"
    if not card_path.exists() or not params_path.exists():
        raise FileNotFoundError(
            f"no expert for {task!r} in {directory}: expected {card_path.name} and {params_path.name} "
            f"(train one with `python experiments/train_experts.py --task {task}` on a GPU)"
        )
    card = json.loads(card_path.read_text())
    net = card["network"]
    trainer = card.get("trainer", "ppo")
    make = make_sac_networks if trainer == "sac" else make_networks
    networks = make(net["observation_size"], net["action_size"], net["policy_hidden"])
    template = params_template(networks, net["observation_size"])
    params = flax.serialization.from_bytes(template, params_path.read_bytes())
    policy_fn, sample_fn = _policy_fns(networks, trainer)
    return Expert(task, params, policy_fn, sample_fn, card)
