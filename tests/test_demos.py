"""Expert training and demonstration scripts at tiny budgets, and every shipped dataset."""

import dataclasses
import json
from pathlib import Path

import jax
import numpy as np
import pytest

import envs
from envs import commands, experts
from experiments import make_demos, train_experts
from spffo_jax import data as D

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tiny_expert(tmp_path_factory):
    """A swimmer expert from a few thousand PPO steps on CPU: the pipeline, not the skill."""
    out = tmp_path_factory.mktemp("experts")
    cfg = dataclasses.replace(train_experts.CONFIGS["swimmer"], **train_experts.TINY)
    card = train_experts.train("swimmer", out, cfg, seed=0, log=lambda *_: None)
    return out, card


@pytest.mark.slow
def test_train_experts_writes_params_and_card(tiny_expert):
    out, card = tiny_expert
    saved = json.loads((out / "swimmer.json").read_text())
    assert saved["complete"] and saved["env_steps"] >= train_experts.TINY["num_timesteps"]
    assert saved["ppo"]["num_envs"] == 4 and saved["ppo_source"].startswith("ours")
    assert [e["env_steps"] for e in saved["evals"]] == sorted(e["env_steps"] for e in saved["evals"])
    assert all(np.isfinite(e["episode_reward"]) for e in saved["evals"])
    assert saved["network"]["observation_size"] == envs.make("swimmer").observation_size + 3  # + command one-hot


@pytest.mark.slow
def test_loaded_expert_acts_deterministically(tiny_expert):
    out, _ = tiny_expert
    expert = experts.load("swimmer", out)
    env = commands.training_env("swimmer", envs.make("swimmer"))
    obs = env.reset(jax.random.PRNGKey(0)).obs
    a1, _ = expert.policy_fn(expert.params, (), obs, jax.random.PRNGKey(1))
    a2, _ = expert.policy_fn(expert.params, (), obs, jax.random.PRNGKey(2))
    s1, _ = expert.sample_fn(expert.params, (), obs, jax.random.PRNGKey(1))
    assert a1.shape == (env.action_size,) and np.all(np.abs(np.asarray(a1)) <= 1)
    np.testing.assert_array_equal(np.asarray(a1), np.asarray(a2))
    assert not np.allclose(np.asarray(a1), np.asarray(s1))


def test_missing_expert_says_how_to_train_one(tmp_path):
    with pytest.raises(FileNotFoundError, match="train_experts.py --task ant"):
        experts.load("ant", tmp_path)


@pytest.mark.slow
def test_make_demos_hides_the_command(tiny_expert, tmp_path):
    out, _ = tiny_expert
    make_demos.main(["--tasks", "swimmer", "--num", "4", "--horizon", "40", "--out", str(tmp_path),
                     "--experts", str(out), "--bc-epochs", "0"])
    demos = D.Demonstrations.load(tmp_path / "swimmer.npz")
    control = D.Demonstrations.load(tmp_path / "swimmer_markov.npz")
    plain = envs.make("swimmer").observation_size
    assert demos.obs.shape == (4, 40, plain) and demos.obs.dtype == np.float16  # one-hot dropped
    assert control.obs.shape == (4, 40, plain)
    assert demos.mode.shape == (4, 40) and set(np.unique(demos.mode)) <= {0, 1, 2}
    assert np.all(control.mode == 1)  # the middle speed, held
    card = json.loads((tmp_path / "swimmer.json").read_text())
    assert card["N"] == 4 and card["T"] == 40 and "SpeedCommand" in card["mechanism"]
    assert np.isfinite(card["random_return_mean"]) and card["demos"]["file"] == "swimmer.npz"
    # Deterministic: a second run writes the same arrays.
    again = tmp_path / "again"
    make_demos.main(["--tasks", "swimmer", "--num", "4", "--horizon", "40", "--out", str(again),
                     "--experts", str(out), "--bc-epochs", "0"])
    np.testing.assert_array_equal(D.Demonstrations.load(again / "swimmer.npz").act, demos.act)


def test_make_demos_rejects_a_task_without_expert(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        make_demos.main(["--tasks", "ant", "--experts", str(tmp_path), "--out", str(tmp_path)])
    assert exc.value.code == 2 and "no expert" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        make_demos.main(["--tasks", "biped", "--biped-noise", "-0.1", "--out", str(tmp_path)])
    assert exc.value.code == 2 and "--biped-noise" in capsys.readouterr().err
    for bad in ("3/2", "0", "half"):  # a share of the default number of demos, in (0, 1]
        with pytest.raises(SystemExit) as exc:
            make_demos.main(["--tasks", "cue", "--num-fraction", bad, "--out", str(tmp_path)])
        assert exc.value.code == 2 and "--num-fraction" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_num_fraction_takes_that_share_of_the_default_demos_exactly(tmp_path):
    """make draws' 2/3 of cue's 384 demos is 256 exactly, not a float's truncation."""
    make_demos.main(["--tasks", "cue", "--num-fraction", "2/3", "--horizon", "20", "--out", str(tmp_path),
                     "--bc-epochs", "0", "--no-progress"])
    assert D.Demonstrations.load(tmp_path / "cue.npz").num_trajectories == 256


def test_missing_makes_only_the_missing_files_and_keeps_those_here(tmp_path, capsys, monkeypatch):
    """A dataset carried to another machine must survive `--missing`: a regeneration there
    would differ from it (MJX is not bit-reproducible across machines) and the card would then
    name other demos than the runs read."""
    args = ["--tasks", "cue", "--num", "4", "--horizon", "20", "--out", str(tmp_path), "--bc-epochs", "0", "--no-progress"]
    make_demos.main(args)
    card = json.loads((tmp_path / "cue.json").read_text())
    demos = tmp_path / "cue.npz"
    stamp = demos.stat().st_mtime_ns
    (tmp_path / "cue_markov.npz").unlink()
    make_demos.main(args + ["--missing"])
    assert demos.stat().st_mtime_ns == stamp  # not rewritten
    assert (tmp_path / "cue_markov.npz").exists()
    again = json.loads((tmp_path / "cue.json").read_text())
    assert again["demos"] == card["demos"] and again["markov_control"]["checksum"] == card["markov_control"]["checksum"]
    assert again["mode_observability"] == card["mode_observability"] and "keeping demos, random" in capsys.readouterr().out
    # A call cut in a later phase leaves the card of the phases it finished, marked incomplete,
    # and --missing finishes it without making the datasets again.
    (tmp_path / "cue.json").unlink()

    def cut(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(make_demos, "random_return", cut)
    with pytest.raises(KeyboardInterrupt):
        make_demos.main(args)
    partial = json.loads((tmp_path / "cue.json").read_text())
    assert partial["incomplete"] == ["random"] and partial["demos"]["checksum"] == card["demos"]["checksum"]
    monkeypatch.undo()
    stamp = demos.stat().st_mtime_ns
    make_demos.main(args + ["--missing"])
    done = json.loads((tmp_path / "cue.json").read_text())
    assert "incomplete" not in done and done["random_return_mean"] == card["random_return_mean"]
    assert demos.stat().st_mtime_ns == stamp and "keeping demos, markov_control" in capsys.readouterr().out
    # A file that is not the card's (here: another draw) is made again, not kept.
    make_demos.main(["--tasks", "cue", "--num", "4", "--horizon", "20", "--out", str(tmp_path / "other"),
                     "--bc-epochs", "0", "--no-progress", "--seed", "5"])
    (tmp_path / "other" / "cue.npz").replace(demos)
    (tmp_path / "cue_markov.npz").unlink()
    make_demos.main(args + ["--missing"])
    assert D.checksums(demos)["cue.npz"] == card["demos"]["checksum"]


SHIPPED = sorted((REPO / "data" / "demos").glob("*.npz"))


@pytest.mark.parametrize("path", SHIPPED, ids=[p.name for p in SHIPPED])
def test_shipped_dataset_is_valid(path):
    ds = D.Demonstrations.load(path)  # validates shapes, dtypes, finiteness, masks
    task = ds.meta["task"]
    card = json.loads((path.parent / f"{task}.json").read_text())
    assert task in envs.registry.ALL_NAMES and ds.mode is not None and ds.reward is not None
    horizon = 1000 if task in envs.NAMES else envs.make(task).episode_length  # staged tasks: their own
    assert ds.num_trajectories == card["N"] >= 25 and ds.horizon == card["T"] == horizon
    if not ds.meta["markov_control"]:
        check = card["hidden_variable_check"]
        if task not in envs.registry.STAGED_NAMES:
            assert check["bc_with_mode_heldout_loglik"] > check["markov_bc_heldout_loglik"]
        # A staged task's stage decides a few steps per trial (cue: the junction, 8% of them), so
        # its likelihood gap is within the fit's noise (cue: -0.25 per step after 1500 epochs);
        # its check is success, the oracle against flat BC (results/stages.md), and the line below.
        assert np.isfinite([check["bc_with_mode_heldout_loglik"], check["markov_bc_heldout_loglik"]]).all()
        # How much of the mode the current observation gives away (make_demos --cards-only).
        seen = card["mode_observability"]
        assert 0.0 <= seen["majority"] <= seen["accuracy"] + 0.05 and seen["accuracy"] <= 1.0
        if task in envs.registry.STAGED_NAMES:  # built to need memory: barely above the majority class
            assert seen["accuracy"] <= seen["majority"] + 0.2


@pytest.mark.slow
def test_biped_noise_is_executed_but_not_recorded():
    """DART-style demos: the env sees expert action + noise, the dataset keeps the expert's action."""
    clean = make_demos.biped_trajectories(2, 12, seed=0, markov=False)
    noisy = make_demos.biped_trajectories(2, 12, seed=0, markov=False, noise=0.05)
    prev = slice(30, 40)  # envs/biped.py OBS_LAYOUT['last_action']: what was executed
    np.testing.assert_allclose(clean["obs"][:, 1:, prev], clean["act"][:, :-1], atol=1e-6)
    executed_minus_label = noisy["obs"][:, 1:, prev] - noisy["act"][:, :-1]
    assert 0.02 < executed_minus_label.std() < 0.08  # the noise, clipped at the action bounds
    np.testing.assert_array_equal(noisy["obs"][:, 0], clean["obs"][:, 0])  # same resets

