"""Expert training resumes: a cut run continues from its last evaluation's networks and the card
adds the pieces up. Brax's PPO is replaced by a stand-in that reports like it, so this runs in
seconds; tests/test_demos.py trains a real tiny expert."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from envs import experts
from experiments import train_experts


class FakePPO:
    """Calls progress_fn and policy_params_fn as brax.training.agents.ppo.train does: at step 0,
    then after each of num_evals - 1 training epochs; the networks move by +1 per epoch."""

    def __init__(self):
        self.calls = []

    def train(self, environment, num_timesteps, num_evals, progress_fn, policy_params_fn, restore_params=None,
              restore_value_fn=True, network_factory=None, seed=0, **kwargs):
        self.calls.append({"num_timesteps": num_timesteps, "num_evals": num_evals, "restore": restore_params,
                           "restore_value_fn": restore_value_fn, "seed": seed})
        nets = network_factory(environment.observation_size, environment.action_size, None)
        normalizer, policy = experts.params_template(nets, environment.observation_size)
        value = nets.value_network.init(jax.random.PRNGKey(1))
        params = (normalizer, policy, value) if restore_params is None else tuple(restore_params)
        per_eval = num_timesteps // (num_evals - 1)
        progress_fn(0, {"eval/episode_reward": np.float32(0.0)})
        policy_params_fn(0, None, params)
        for i in range(1, num_evals):
            params = (params[0],) + tuple(jax.tree.map(lambda x: x + 1.0, p) for p in params[1:])
            policy_params_fn(i * per_eval, None, params)
            progress_fn(i * per_eval, {"eval/episode_reward": np.float32(i)})
        return None, params, {}


@pytest.fixture
def fake_ppo(monkeypatch):
    from brax.training.agents.ppo import train as ppo

    fake = FakePPO()
    monkeypatch.setattr(ppo, "train", fake.train)
    return fake


def _cfg(steps, evals):
    return dataclasses.replace(train_experts.CONFIGS["swimmer"],
                               **{**train_experts.TINY, "num_timesteps": steps, "num_evals": evals})


def test_resume_continues_from_the_last_evaluation(fake_ppo, tmp_path):
    first = train_experts.train("swimmer", tmp_path, _cfg(1000, 3), log=lambda *_: None)
    assert first["env_steps"] == 1000 and first["complete"]
    card = train_experts.train("swimmer", tmp_path, _cfg(3000, 3), resume=True, log=lambda *_: None)
    # The second piece trains only the missing steps, from the saved networks (value included).
    call = fake_ppo.calls[1]
    assert call["num_timesteps"] == 2000 and call["restore"] is not None and call["restore_value_fn"]
    assert call["seed"] != fake_ppo.calls[0]["seed"]  # new env randomness per piece
    steps, saved = train_experts._load_resume(tmp_path / "swimmer.resume.msgpack", *_networks(tmp_path))
    assert steps == 3000
    # +1 per epoch: two epochs in the first piece, one in the second (2 of 3000 steps' 2 intervals
    # between evaluations), so the policy moved by 3 in all: the second piece did not start afresh.
    first_leaf = jax.tree.leaves(saved[1])[0]
    start_leaf = jax.tree.leaves(experts.params_template(_networks(tmp_path)[0], _networks(tmp_path)[1])[1])[0]
    np.testing.assert_allclose(np.asarray(first_leaf), np.asarray(start_leaf) + 3.0, rtol=1e-6)
    assert card["env_steps"] == 3000 and card["complete"]
    assert [p["env_steps_start"] for p in card["pieces"]] == [0, 1000]
    assert [e["env_steps"] for e in card["evals"]] == [0, 500, 1000, 3000]  # no repeated step-0 row
    assert card["wall_s"] >= card["pieces"][1]["wall_s"]
    # The expert file is the last evaluation's policy, readable by experts.load.
    expert = experts.load("swimmer", tmp_path)
    np.testing.assert_allclose(np.asarray(jax.tree.leaves(expert.params[1])[0]), np.asarray(first_leaf))


def test_resume_of_a_finished_run_does_nothing(fake_ppo, tmp_path):
    train_experts.train("swimmer", tmp_path, _cfg(1000, 3), log=lambda *_: None)
    card = train_experts.train("swimmer", tmp_path, _cfg(1000, 3), resume=True, log=lambda *_: None)
    assert len(fake_ppo.calls) == 1 and len(card["pieces"]) == 1


def test_resume_refuses_other_settings(fake_ppo, tmp_path):
    train_experts.train("swimmer", tmp_path, _cfg(1000, 3), log=lambda *_: None)
    other = dataclasses.replace(_cfg(2000, 3), num_envs=8)
    with pytest.raises(SystemExit, match="num_envs=4"):
        train_experts.train("swimmer", tmp_path, other, resume=True, log=lambda *_: None)


def test_resume_without_a_resume_file_keeps_an_older_experts_policy(fake_ppo, tmp_path):
    train_experts.train("swimmer", tmp_path, _cfg(1000, 3), log=lambda *_: None)
    (tmp_path / "swimmer.resume.msgpack").unlink()  # as the experts saved before resume files existed
    card = train_experts.train("swimmer", tmp_path, _cfg(2000, 3), resume=True, log=lambda *_: None)
    call = fake_ppo.calls[1]
    assert call["num_timesteps"] == 1000 and not call["restore_value_fn"] and call["restore"][2] is None
    assert card["env_steps"] == 2000


def _networks(directory):
    card = json.loads((directory / "swimmer.json").read_text())["network"]
    nets = experts.make_networks(card["observation_size"], card["action_size"], card["policy_hidden"])
    return nets, card["observation_size"]


@pytest.mark.slow
def test_sac_expert_trains_resumes_and_loads(tmp_path):
    """Brax's real SAC, tiny: a cut piece continues from its orbax checkpoint (Brax restores the
    normaliser and policy; the loader shim gives them the device axis), and the card adds up."""
    cfg = dataclasses.replace(train_experts.SAC_CONFIGS["hopper"], **train_experts.TINY_SAC)
    first = train_experts.train("hopper", tmp_path, cfg, log=lambda *_: None)
    assert first["trainer"] == "sac" and first["env_steps"] >= cfg.num_timesteps
    saved = experts.load("hopper", tmp_path)
    card = train_experts.train("hopper", tmp_path, dataclasses.replace(cfg, num_timesteps=2 * cfg.num_timesteps),
                               resume=True, log=lambda *_: None)
    assert [p["env_steps_start"] for p in card["pieces"]] == [0, first["env_steps"]]
    assert card["env_steps"] >= 2 * cfg.num_timesteps and card["complete"]
    assert len(list((tmp_path / "hopper.sac").iterdir())) == 1  # the latest checkpoint only
    again = experts.load("hopper", tmp_path)
    moved = jax.tree.map(lambda a, b: float(np.abs(np.asarray(a) - np.asarray(b)).max()), saved.params[1], again.params[1])
    assert max(jax.tree.leaves(moved)) > 0  # the second piece trained the policy on
