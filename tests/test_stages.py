"""The staged memory tasks (envs/patrol.py, envs/cue.py), the observability check, their demos.

MJX compiles are slow on CPU, so each task compiles ONE program: make_demos' expert rollout
(``make_demos._staged_program``, cached on (task, horizon); the noise and a forced stage are
traced arguments). Every test of a task reuses it, the tiny make_demos run included, through
a module-scoped cache of its results.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
import types

import jax
import numpy as np
import pytest

import envs
from envs import cue, patrol, pointmass
from envs.registry import ALL_NAMES, NAMES, STAGED_NAMES, VARIANT_NAMES
from experiments import make_demos
from spffo_jax import data as D
from spffo_jax.evaluation.observability import mode_observability

EPISODES = 4
HORIZON = {"patrol": 500, "cue": 150, "patrol_signal": 500}


class _Runs:
    """``get(task, seed, forced, noise)``: the expert's episodes as make_demos records them, with
    the stage in obs (the Markov control layout); ``forced`` = k >= 0 makes it read stage k."""

    def __init__(self):
        self._cache = {}

    def get(self, task: str, seed: int = 0, forced: int = -1, noise: float = 0.0) -> dict:
        key = (task, seed, forced, noise)
        if key not in self._cache:
            self._cache[key] = make_demos.staged_trajectories(task, EPISODES, HORIZON[task], seed, True, noise, forced)
        return self._cache[key]


@pytest.fixture(scope="module")
def runs():
    return _Runs()


def p_stem():
    return envs.make("patrol").maze.stem


def test_registry_keeps_table2_names_and_adds_the_staged_tasks():
    assert len(NAMES) == 9 and "patrol" not in NAMES and "cue" not in NAMES
    assert STAGED_NAMES == ("patrol", "cue", "patrol_signal") and ALL_NAMES == NAMES + STAGED_NAMES + VARIANT_NAMES
    long = envs.make("patrol_long")  # a variant: patrol on a 20x longer stem, episodes to match
    assert (long.observation_size, long.action_size, long.episode_length) == (4, 2, 3000)
    assert long.maze.stem == 20 * p_stem() and long.num_stages == 3
    assert envs.NAMES == NAMES
    p, c = envs.make("patrol"), envs.make("cue", episode_length=50)
    assert (p.observation_size, p.action_size, p.episode_length) == (4, 2, 500)
    assert (c.observation_size, c.action_size, c.episode_length) == (7, 2, 50)
    s = envs.make("patrol_signal")
    assert (s.observation_size, s.action_size, s.episode_length) == (4, 4, 500)
    assert pointmass.StageObservation(p).observation_size == 4 + 3
    with pytest.raises(ValueError, match="valid names: .*patrol, cue"):
        envs.make("tmaze")


def test_patrol_shapes_determinism_and_no_stage_in_obs(runs):
    out = runs.get("patrol")
    assert out["obs"].shape == (EPISODES, 500, 7) and out["act"].shape == (EPISODES, 500, 2)
    np.testing.assert_array_equal(make_demos.staged_trajectories("patrol", EPISODES, 500, 0, True)["act"], out["act"])
    assert not np.allclose(runs.get("patrol", seed=1)["obs"][:, 0], out["obs"][:, 0])  # other seed, other reset
    # The base observation is the ball's position and velocity, nothing else (so no stage);
    # the one-hot the wrapper appends is exactly the env's stage, which the demos keep as mode.
    info = out["info"]
    np.testing.assert_array_equal(out["obs"][:, 1:, :2], info["pos"][:, :-1])
    np.testing.assert_array_equal(out["obs"][..., 4:].argmax(-1), out["mode"])
    np.testing.assert_array_equal(out["mode"][:, 1:], info["stage"][:, :-1])
    # The same position and velocity occur under every stage: at the hub, waiting.
    at_hub = np.linalg.norm(out["obs"][..., :2], axis=-1) < 0.1
    assert set(np.unique(out["mode"][at_hub])) == {0, 1, 2}


def test_patrol_expert_succeeds_and_env_agrees_with_the_path_scorer(runs):
    for noise in (0.0, 0.2):  # also under the demos' DART noise
        out = runs.get("patrol", noise=noise)
        assert out["success"].all()
    info = out["info"]
    for e in range(EPISODES):
        first = int(out["mode"][e, 0])
        scored = patrol.success_from_path(info["pos"][e])
        assert scored["visits"][:4] == [(first + i) % 3 for i in range(4)]
        assert scored["prefix"] == int(info["prefix"][e, -1]) == int(info["visits"][e, -1]) >= 4
        assert scored["success"] and out["reward"][e].sum() == scored["prefix"]  # +1 per visit in order


def test_next_target_labels_are_the_envs_next_target(runs):
    """Recomputed from the recorded positions alone, the labels are the env's own next_target
    (the label of obs[t] is the value after step t - 1; at t = 0 the starting leg), and differ
    from the leg (the demos' mode) between a visit and the return to the hub."""
    out = runs.get("patrol", noise=0.2)
    ds = D.Demonstrations.create(out["obs"][..., :4], out["act"], mode=out["mode"])
    labels = patrol.next_target_labels(ds)
    np.testing.assert_array_equal(labels[:, 1:], out["info"]["next_target"][:, :-1])
    np.testing.assert_array_equal(labels[:, 0], out["mode"][:, 0])
    assert 0.3 < (labels != ds.mode).mean() < 0.7


def test_patrol_flat_choice_fails(runs):
    """The expert that always reads leg 1 (what averaging the arms does: straight on) visits T1
    over and over: one visit at most in order, never a success."""
    out = runs.get("patrol", forced=1)
    info = out["info"]
    assert not out["success"].any()
    assert (info["visits"][:, -1] >= 3).all() and (info["prefix"][:, -1] <= 1).all()
    assert set(np.unique(info["visit"])) == {-1, 1}
    assert (out["reward"].sum(1) < 0).all()  # -1 for each visit out of order


def test_patrol_signal_moves_nothing_and_names_the_next_target(runs):
    """patrol_signal is patrol plus two action entries that move nothing: with the same seed and
    the same velocity commands the observations are patrol's, whatever the signal; its stage is
    patrol's next target, and the signal is the unit vector along that target's arm."""
    sig, base = runs.get("patrol_signal"), runs.get("patrol")
    assert sig["act"].shape == (EPISODES, 500, 4) and sig["obs"].shape == base["obs"].shape == (EPISODES, 500, 7)
    np.testing.assert_array_equal(sig["obs"][..., :4], base["obs"][..., :4])
    np.testing.assert_array_equal(sig["act"][..., :2], base["act"])
    assert sig["success"].all()
    np.testing.assert_array_equal(sig["mode"][:, 1:], base["info"]["next_target"][:, :-1])
    m = pointmass.Maze()
    arms = (m.ends - m.junction) / np.linalg.norm(m.ends - m.junction, axis=-1, keepdims=True)
    jitter = sig["act"][..., 2:] - arms[sig["mode"]]  # the signal: the arm, plus a jitter of std 0.1
    assert abs(jitter.mean()) < 0.01 and 0.09 < jitter.std() < 0.11
    assert not np.array_equal(sig["mode"], base["mode"])  # the next target, not the leg


def test_patrol_path_scorer_on_hand_made_paths():
    m = pointmass.Maze()
    hub, t = m.hub, m.ends

    def path(*points):  # straight-line hops, 20 samples each
        return np.concatenate([np.linspace(a, b, 20) for a, b in zip(points[:-1], points[1:])])

    good = path(hub, t[2], hub, t[0], hub, t[1], hub, t[2], hub)
    # The first visit is free (no history decides it); each later one must be the successor.
    assert patrol.success_from_path(good) == {"visits": [2, 0, 1, 2], "prefix": 4, "success": True}
    wrong = path(hub, t[0], hub, t[1], hub, t[1], hub, t[2], hub)
    assert patrol.success_from_path(wrong) == {"visits": [0, 1, 1, 2], "prefix": 2, "success": False}
    back = path(hub, t[1], hub, t[0], hub, t[1], hub, t[2], hub)  # T1 then T0: out of order at once
    assert patrol.success_from_path(back) == {"visits": [1, 0, 1, 2], "prefix": 1, "success": False}
    # Leaving and re-entering a target without the hub in between is one visit.
    jitter = path(hub, t[0], m.junction, t[0], hub, t[1], hub, t[2], hub, t[0], hub)
    assert patrol.success_from_path(jitter) == {"visits": [0, 1, 2, 0], "prefix": 4, "success": True}
    assert patrol.success_from_path(good, n_required=5)["success"] is False  # only 4 visits


def test_patrol_memory_spans_count_the_trips_off_the_arms():
    m = pointmass.Maze()
    hub, j, t = m.hub, m.junction, m.ends
    hop = lambda a, b, n: np.linspace(a, b, n, endpoint=False)  # noqa: E731
    # Out to T0, back to the hub (30 + 30 samples off the arm, the hub included), out to T2.
    xy = np.concatenate([hop(hub, j, 30), hop(j, t[0], 10), hop(t[0], j, 10), hop(j, hub, 30), hop(hub, j, 30),
                         hop(j, t[2], 10), [t[2]]])
    spans = patrol.memory_spans(xy)
    # The 60 samples of the stem, down and up again, plus the arms' few samples within J's margin.
    assert len(spans) == 1 and 60 < spans[0] <= 66
    # Dipping below J's height without reaching the hub is not a trip.
    dip = np.concatenate([hop(j, t[0], 10), hop(t[0], j - [0, 0.2], 10), hop(j - [0, 0.2], t[1], 10), [t[1]]])
    assert patrol.memory_spans(dip) == []


def test_cue_shapes_cue_vanishes_expert_succeeds(runs):
    out = runs.get("cue")
    cue_steps = envs.make("cue").cue_steps
    assert out["obs"].shape == (EPISODES, 150, 10)
    shown, stage = out["obs"][..., 4:7], out["obs"][..., 7:]
    np.testing.assert_array_equal(shown[:, :cue_steps], stage[:, :cue_steps])  # the cue, for a few steps
    assert np.all(shown[:, cue_steps:] == 0)  # then gone
    assert out["success"].all() and runs.get("cue", noise=0.2)["success"].all()
    lengths = out["mask"].sum(1)
    assert (lengths < 80).all() and (lengths > 15).all()  # the creep, the stem (1.5 m at 1 m/s), then a goal
    for e in range(EPISODES):
        scored = cue.success_from_path(out["info"]["pos"][e, :lengths[e]], int(out["mode"][e, 0]))
        assert scored["success"] and scored["step"] == lengths[e] - 1


def test_cue_path_before_the_junction_does_not_depend_on_the_cue(runs):
    # The same resets (seed 0) with the expert made to read goal 0 or goal 2: up to J the path
    # is the same, so the state there cannot tell the cue; after J the arms part.
    left, right = (runs.get("cue", forced=k)["info"]["pos"] for k in (0, 2))
    below_j = left[..., 1] < pointmass.Maze().stem - 0.1
    assert below_j[:, :10].all() and not below_j[:, -1].any()
    np.testing.assert_allclose(left[below_j], right[below_j], atol=1e-6)
    assert (np.abs(left[:, -1] - right[:, -1]).max(-1) > 0.3).all()  # ended at goals 0.5 m apart
    # The random wait is a creep: slow out of the start disc, at a pace set by the start spot.
    out = runs.get("cue")
    speed = np.linalg.norm(np.diff(out["info"]["pos"], axis=1), axis=-1) / envs.make("cue").dt
    assert (speed[:, :5] < 0.1).all() and len(set(out["mask"].sum(1).tolist())) > 1


def test_cue_rejects_bad_settings_by_name():
    with pytest.raises(ValueError, match="creep_speed 0.0"):
        envs.make("cue", creep_speed=0.0)
    with pytest.raises(ValueError, match="cue_steps 0"):
        envs.make("cue", cue_steps=0)
    with pytest.raises(ValueError, match=r"cue_steps 20: need 1 <= cue_steps < episode_length \(20\)"):
        envs.make("cue", cue_steps=20, episode_length=20)


def test_cue_flat_choice_succeeds_only_for_its_own_goal(runs):
    for seed in (0, 1):
        out = runs.get("cue", seed=seed, forced=1)
        last = out["mask"].sum(1) - 1
        np.testing.assert_array_equal(out["success"], out["mode"][:, 0] == 1)
        assert (out["info"]["reached"][np.arange(EPISODES), last] == 1).all()


def test_cue_path_scorer_on_hand_made_paths():
    m = pointmass.Maze()
    up = np.linspace(m.hub, m.junction, 20)
    to = lambda k: np.concatenate([up, np.linspace(m.junction, m.ends[k], 10)])  # noqa: E731
    assert cue.success_from_path(to(0), 0) == {"reached": 0, "step": 27, "success": True}  # 0.08 from G0
    assert cue.success_from_path(to(2), 0)["success"] is False
    assert cue.success_from_path(up, 1) == {"reached": -1, "step": -1, "success": False}
    via = np.concatenate([to(1), np.linspace(m.ends[1], m.ends[0], 10)])  # the first goal entered counts
    assert cue.success_from_path(via, 0)["reached"] == 1


def _synthetic(mode_in_obs: bool, n=100, t=30, seed=0):
    rng = np.random.default_rng(seed)
    mode = np.repeat(rng.integers(0, 3, (n, 1)), t, axis=1)
    obs = rng.normal(size=(n, t, 3)).astype(np.float32)
    if mode_in_obs:
        obs[..., 0] += 6.0 * mode  # a feature that names the mode (classes 6 std apart)
    return D.Demonstrations.create(obs, np.zeros((n, t, 1), np.float32), mode=mode)


def test_observability_detects_a_mode_in_the_obs_and_not_otherwise():
    seen = mode_observability(_synthetic(True))
    hidden = mode_observability(_synthetic(False))
    assert seen["accuracy"] > 0.95 and seen["accuracy"] > seen["majority"] + 0.4
    assert hidden["accuracy"] < hidden["majority"] + 0.1
    assert seen["heldout_trajectories"] == 20 and seen["num_classes"] == 3
    assert mode_observability(_synthetic(True), seed=0) == seen  # deterministic


def test_make_demos_tiny_staged_run(tmp_path, runs):
    runs.get("cue", noise=0.2)  # compiles the program the run below reuses (same task, horizon, N)
    make_demos.main(["--tasks", "cue", "--num", str(EPISODES), "--horizon", "150", "--bc-epochs", "0",
                     "--out", str(tmp_path)])
    demos = D.Demonstrations.load(tmp_path / "cue.npz")
    control = D.Demonstrations.load(tmp_path / "cue_markov.npz")
    assert demos.obs.shape == (4, 150, 7) and demos.obs.dtype == np.float16 and control.obs.shape == (4, 150, 10)
    # The stage is `mode`, never in the demos' obs; the Markov control carries it as its one-hot.
    np.testing.assert_array_equal(control.obs[..., 7:].argmax(-1)[control.mask], control.mode[control.mask])
    assert np.all(demos.obs[:, 3:, 4:] == 0)
    # Deterministic: the same seed (0) gives the same episodes as a separate call.
    np.testing.assert_array_equal(demos.act, runs.get("cue", noise=0.2)["act"].astype(np.float16))
    card = json.loads((tmp_path / "cue.json").read_text())
    assert card["T"] == 150 and card["dart_noise"] == 0.2 and card["demos"]["expert_success"] == 1.0
    assert 0.0 <= card["random_success"] <= 1.0
    for obs in (card["mode_observability"], card["markov_control"]["mode_observability"]):
        assert {"accuracy", "majority", "margin"} <= set(obs)
    assert card["markov_control"]["mode_observability"]["accuracy"] > 0.95  # the one-hot names it


def test_a_regeneration_of_the_cards_bytes_keeps_its_hidden_variable_check(tmp_path, runs, monkeypatch):
    """make variants on a fresh machine: the .npz is regenerated bit for bit, and the card's BC check
    (most of an hour on patrol_long) is of those bytes, so it stands; other bytes are checked again."""
    runs.get("cue", noise=0.2)
    args = ["--tasks", "cue", "--num", str(EPISODES), "--horizon", "150", "--bc-epochs", "20", "--out", str(tmp_path)]
    def fake(made):
        return lambda ds, epochs, seed: {"epochs": epochs, "made": made, "markov_bc_heldout_loglik": 0.0,
                                         "bc_with_mode_heldout_loglik": 0.0}

    monkeypatch.setattr(make_demos, "bc_check", fake("first"))
    make_demos.main(args)
    (tmp_path / "cue.npz").unlink()
    monkeypatch.setattr(make_demos, "bc_check", lambda *a: pytest.fail("checked the same bytes again"))
    make_demos.main(args)
    assert json.loads((tmp_path / "cue.json").read_text())["hidden_variable_check"]["made"] == "first"
    card = json.loads((tmp_path / "cue.json").read_text())
    card["demos"]["checksum"] = "0" * 64  # the card now describes other bytes
    (tmp_path / "cue.json").write_text(json.dumps(card))
    monkeypatch.setattr(make_demos, "bc_check", fake("again"))
    make_demos.main(args)
    assert json.loads((tmp_path / "cue.json").read_text())["hidden_variable_check"]["made"] == "again"


def test_missing_finishes_a_card_made_without_its_hidden_variable_check(tmp_path, runs, monkeypatch):
    """A card made with --bc-epochs 0 (the check takes an hour on the CPU for the long variants)
    gets its check from --missing on the files it names, which are kept as they are."""
    runs.get("cue", noise=0.2)
    args = ["--tasks", "cue", "--num", str(EPISODES), "--horizon", "150", "--out", str(tmp_path)]
    make_demos.main(args + ["--bc-epochs", "0"])
    before = (tmp_path / "cue.npz").read_bytes()
    assert "hidden_variable_check" not in json.loads((tmp_path / "cue.json").read_text())
    seen = []
    monkeypatch.setattr(make_demos, "bc_check", lambda ds, epochs, seed: seen.append(ds.obs.shape) or {
        "epochs": epochs, "markov_bc_heldout_loglik": 0.0, "bc_with_mode_heldout_loglik": 0.0})
    monkeypatch.setattr(make_demos, "staged_trajectories", lambda *a, **k: pytest.fail("made the demos again"))
    make_demos.main(args + ["--bc-epochs", "20", "--missing"])
    assert seen == [(4, 150, 7)] and (tmp_path / "cue.npz").read_bytes() == before
    assert json.loads((tmp_path / "cue.json").read_text())["hidden_variable_check"]["epochs"] == 20


def test_cards_only_updates_observability_and_nothing_else(tmp_path):
    ds = _synthetic(True, n=10, t=20)
    ds.save(tmp_path / "toy.npz")
    ds.save(tmp_path / "toy_markov.npz")
    card = {"task": "toy", "seed": 0, "demos": {"file": "toy.npz", "bytes": 1},
            "markov_control": {"file": "toy_markov.npz", "bytes": 1}, "other": [1, 2]}
    (tmp_path / "toy.json").write_text(json.dumps(card))
    assert make_demos.update_cards(tmp_path) == ["toy"]
    new = json.loads((tmp_path / "toy.json").read_text())
    assert new["mode_observability"]["accuracy"] > 0.9 and "mode_observability" in new["markov_control"]
    del new["mode_observability"], new["markov_control"]["mode_observability"]
    assert new == card


PROV = {"commit": "abc1234", "device": "cpu", "date": "2026-12-24T00:00:00+00:00"}


def _stage_row(name, task, seeds, success, episodes=32, **options):
    """A row of the run store as stages.run writes it, with the table's options (`options` on top)."""
    from experiments import stages, stages_store

    extra = {k: options.pop(k) for k in ("option_match", "option_observability", "chosen") if k in options}
    opts = types.SimpleNamespace(**{**stages_store.SPEC["settings"], **stages_store.TASK_OPTIONS.get(task, {}),
                                    **options, "data": str(stages.REPO_ROOT / "data" / "demos"), "episodes": episodes})
    return stages_store.store_row(name, task, opts, seeds, {"success": success, **extra}, 1.0, PROV)


def _write(path, rows):
    from spffo_jax.reporting import store

    for r in rows:
        store.add(path, r)


def test_stages_table_is_rebuilt_from_the_rows_of_its_settings(tmp_path):
    from experiments import stages

    _write(tmp_path / "stages_runs.jsonl", [
        _stage_row("BC", "patrol", [0, 1], [0.25, 0.75]),
        _stage_row("BC", "patrol", [0], [0.5]),  # a rerun of seed 0 with the same settings replaces it
        _stage_row("SPFFO", "cue", [3], [1.0]),
        _stage_row("Expert", "cue", [0, 1, 2, 3, 4], [1.0] * 5)])
    assert stages.main(["--table-only", "--out", str(tmp_path)]) == 0
    text = (tmp_path / "stages.md").read_text()
    assert text.startswith("# Success on the staged memory tasks\n\n| row | method | settings that differ")
    assert "| BC | BC | max_epochs 1500, nll_beta 0.5, test_fraction 0, train_window 50 |" in text
    assert "cue: max_epochs 1500, nll_beta 0.5, test_fraction 0, train_window 150" in text  # cue's pieces: whole trials
    table = text.split("| method | patrol | cue | patrol_signal |")[1].split("\n\n")[0]
    assert [x.split(" | ")[0] for x in table.splitlines()[2:]] == ["| Expert", "| BC", "| SPFFO"]  # METHODS' order
    assert "| BC | 62.5 ± 12.5 (2 x 32) |  |  |" in table and "| SPFFO |  | 100.0 ± 0.0 (1 x 32) |  |" in table
    assert "| Expert |  | 100.0 ± 0.0 |  |" in table  # the spec's 5 seeds x 32 episodes: not marked


def test_a_stages_row_with_other_settings_leaves_the_table_unchanged(tmp_path):
    from experiments import stages

    path = tmp_path / "stages_runs.jsonl"
    _write(path, [_stage_row("BC", "cue", [0, 1, 2, 3, 4], [0.5] * 5)])
    assert stages.main(["--table-only", "--out", str(tmp_path)]) == 0
    before = (tmp_path / "stages.md").read_text()
    _write(path, [_stage_row("BC", "cue", [0, 1, 2, 3, 4], [0.0] * 5, max_epochs=20),  # a smoke run, later
                  _stage_row("BC", "cue", [0, 1, 2, 3, 4], [0.0] * 5, episodes=4)])
    assert stages.main(["--table-only", "--out", str(tmp_path)]) == 0
    after = (tmp_path / "stages.md").read_text()
    assert after.split("Other rows")[0] == before.split("Other rows")[0] and "| BC |  | 50.0 ± 0.0 |  |" in after
    others = after.split("Other rows")[1]
    assert "differs from stages.md's BC in max_epochs 20 (1500)" in others and "5 seeds x 4 episodes" in others


def test_stages_per_seed_list_names_each_fits_nll_beta_and_options(tmp_path):
    from experiments import stages

    _write(tmp_path / "stages_runs.jsonl", [
        _stage_row("BC", "patrol_signal", [0], [0.0]),
        _stage_row("Expert", "patrol_signal", [0], [1.0]),
        _stage_row("PFFO", "cue", [1], [0.0], option_match=[0.25]),
        _stage_row("PFFO", "cue", [0], [0.0], option_match=[0.5]),
        _stage_row("SPFFO", "patrol", [1, 0], [0.0, 0.0], option_match=[0.4, 0.3],
                   option_observability=[{"accuracy": 0.85, "majority": 0.4}, {"accuracy": 0.95, "majority": 0.5}]),
        _stage_row(stages.BC_RNN, "cue", [0, 1], [0.5, 0.0],
                   chosen=[{"rnn_horizon": 10, "lr": 1e-3, "heldout_nll": -1.23456}, {"rnn_horizon": None, "lr": 1e-4,
                                                                                     "heldout_nll": 0.5}]),
        _stage_row(stages.LIBRARY, "patrol", [0], [1.0],
                   chosen=[{"restart": 1, "score": 0.53612, "restart_scores": [0.51, 0.53612, 0.5]}])])
    assert stages.main(["--table-only", "--out", str(tmp_path)]) == 0
    text = (tmp_path / "stages.md").read_text()
    assert (f"- {stages.BC_RNN}, cue: 50.0, 0.0 (2 seeds x 32 episodes; tuning chose horizon 10 lr 0.001 (held-out NLL "
            "-1.235), horizon episode lr 0.0001 (held-out NLL 0.500))") in text
    assert ("- SPFFO (library defaults), patrol: 100.0 (1 seeds x 32 episodes, nll_beta 0; restart scores 0.5100/*0.5361/0.5000 "
            "(* kept))") in text
    assert "- BC, patrol_signal: 0.0 (1 seeds x 32 episodes, nll_beta 0.5)" in text
    assert "- Expert, patrol_signal: 100.0 (1 seeds x 32 episodes)" in text  # the expert fits nothing
    assert "- PFFO, cue: 0.0, 0.0 (2 seeds x 32 episodes, nll_beta 0.5; options match the stage 0.50, 0.25)" in text
    assert ("- SPFFO, patrol: 0.0, 0.0 (2 seeds x 32 episodes, nll_beta 0.5; options match the stage 0.30, 0.40; "
            "the observation predicts the options at 0.95, 0.85 (majority 0.50, 0.40))") in text  # seed order


def test_stages_table_only_fits_nothing(tmp_path):
    from experiments import stages

    _write(tmp_path / "stages_runs.jsonl", [_stage_row("SPFFO", "patrol_signal", [2], [1.0])])
    assert stages.main(["--table-only", "--out", str(tmp_path)]) == 0
    text = (tmp_path / "stages.md").read_text()
    assert "| method | patrol | cue | patrol_signal |" in text and "| SPFFO |  |  | 100.0 ± 0.0 (1 x 32) |" in text
    assert not (tmp_path / "stages_paths").exists()  # nothing was rolled out


@pytest.mark.slow
def test_stages_runs_the_expert_end_to_end(tmp_path):
    from experiments import stages
    from spffo_jax.reporting import store

    assert stages.main(["--tasks", "cue", "--methods", "Expert", "--seeds", "0", "--episodes", "2",
                        "--out", str(tmp_path)]) == 0
    row, = store.read(tmp_path / "stages_runs.jsonl")
    assert row["values"]["success"] == [1.0] and row["episodes"] == 2  # the scripted expert reaches the cued goal
    assert "| Expert |  | 100.0 ± 0.0 (1 x 2) |  |" in (tmp_path / "stages.md").read_text()


def test_every_fit_row_records_its_nll_beta_and_the_expert_none():
    from experiments import stages, stages_store

    opts = types.SimpleNamespace(**stages_store.SPEC["settings"])
    for name in ("BC", stages.ORACLE, "SPFFO", "PFFO", stages.LABELLED, stages.DECISIONS):
        assert stages_store.row_settings(name, "patrol", opts)["nll_beta"] == 0.5, name
    assert "nll_beta" not in stages_store.row_settings("HIPS", "patrol", opts)  # its Config has no such field
    assert stages_store.row_settings("Expert", "patrol", opts) == {}


def test_the_labelled_diagnostic_names_the_tasks_it_has_labels_for():
    from experiments import stages

    assert stages.LABELLED in stages.METHODS and set(stages.OPTION_LABELS) == {"patrol", "patrol_signal", "cue"}
    trial = _synthetic(False, n=4, t=6)  # cue's labels are the trial's cue, the demos' mode
    np.testing.assert_array_equal(stages.OPTION_LABELS["cue"](trial), trial.mode)
    with pytest.raises(SystemExit, match="no option labels for ant .only patrol, patrol_signal, cue."):
        stages.labelled_spffo("ant", None, (0,), None)


def test_the_dwell_row_names_the_tasks_it_has_a_prior_for():
    from experiments import stages

    assert stages.DWELL in stages.METHODS
    assert stages.DWELL_PRIOR["cue"] > envs.make("cue").episode_length  # the cue holds the whole trial
    with pytest.raises(SystemExit, match="no dwell prior for patrol .only cue."):
        stages.dwell_spffo("patrol", None, (0,), None)


def test_stored_paths_join_methods_of_separate_invocations_in_one_figure(tmp_path):
    """Each invocation keeps its methods' first-seed paths; the figure draws every stored one,
    in METHODS' order, whichever invocation ran it."""
    from types import SimpleNamespace

    from experiments import stages, stages_report

    rng = np.random.default_rng(0)

    def rollout(episodes=16, steps=30):
        info = {"stage": rng.integers(0, 3, (episodes, steps)), "visits": np.full((episodes, steps), 2),
                "prefix": np.ones((episodes, steps), int), "success": np.zeros((episodes, steps), bool)}
        return SimpleNamespace(obs=rng.normal(size=(episodes, steps, 4)), mask=np.ones((episodes, steps), bool),
                               info=info)

    spffo_run, bc_run = rollout(), rollout()
    stages_report.save_paths(tmp_path, "SPFFO", "patrol", spffo_run)  # one invocation
    stages_report.save_paths(tmp_path, "BC", "patrol", bc_run)  # another
    found = stages_report.load_paths(tmp_path, ["patrol", "cue"], list(stages.METHODS))
    assert list(found) == [("BC", "patrol"), ("SPFFO", "patrol")]
    got = found[("SPFFO", "patrol")]
    assert got.obs.shape == (stages_report.MAX_PATHS, 30, 2)  # positions of the first MAX_PATHS episodes only
    np.testing.assert_allclose(got.obs, spffo_run.obs[:stages_report.MAX_PATHS, :, :2], rtol=1e-6)
    np.testing.assert_array_equal(got.info["stage"], spffo_run.info["stage"][:stages_report.MAX_PATHS])
    stages_report.figure(tmp_path / "paths.png", found, ["patrol"], list(stages.METHODS))
    assert (tmp_path / "paths.png").stat().st_size > 10_000


def test_switch_events_count_followed_visits_and_unvisited_switches():
    """Replayed from the observations: a visit the option leaves within the window is followed,
    a switch with no visit in the window before it is unvisited."""
    from types import SimpleNamespace

    import jax.numpy as jnp

    from experiments import patrol_options, stages
    from spffo_jax.spffo.policy import PolicyCarry, initial_carry

    def policy_fn(params, carry, obs, key):  # the option is written in the observation
        return obs, PolicyCarry(obs[0].astype(jnp.int32), carry.log_belief)

    options = np.array([[0] * 5 + [1] * 10 + [2] * 5, [0] * 20], np.float32)
    visit = np.full((2, 20), -1)
    visit[0, 3] = 0  # seen at step 4, the option changes at 5: followed
    visit[1, 8] = 1  # the option never changes: not followed
    out = SimpleNamespace(obs=options[..., None], mask=np.ones((2, 20), bool), info={"visit": visit})
    policy = stages.Policy(None, policy_fn, None, lambda: initial_carry(3))
    counts = patrol_options.switch_events(policy, out, window=10)
    assert counts == {"visits": 2, "followed": 1, "switches": 2, "unvisited": 1}  # the change at 15 is unvisited


def test_corrupt_segments_moves_whole_runs_to_another_label_and_spares_padding():
    from experiments import patrol_options

    labels = np.array([[0] * 4 + [1] * 4 + [2] * 4 + [0] * 4, [2] * 6 + [0] * 6 + [0] * 4])
    mask = np.ones(labels.shape, bool)
    mask[1, 12:] = False  # padding: kept as it is
    np.testing.assert_array_equal(patrol_options.corrupt_segments(labels, mask, 0.0), labels)
    moved = patrol_options.corrupt_segments(labels, mask, 1.0)
    assert (moved[mask] != labels[mask]).all() and moved.min() >= 0 and moved.max() <= 2
    np.testing.assert_array_equal(moved[~mask], labels[~mask])
    for n in range(2):  # a run moves as one: one label per run of the original
        for a in range(0, 12, 4 if n == 0 else 6):
            assert len(set(moved[n, a:a + (4 if n == 0 else 6)])) == 1
    half = patrol_options.corrupt_segments(labels, mask, 0.5, seed=0)
    assert 0 < (half[mask] != labels[mask]).mean() < 1


def test_patrol_options_names_warm_steps_without_labels_to_hold(capsys):
    from experiments import patrol_options

    with pytest.raises(SystemExit):
        patrol_options.main(["--warm-steps", "3000"])  # the default --init is random: nothing to hold
    assert "--warm-steps need labels to hold" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        patrol_options.main(["--labels", "next"])
    assert "--labels need --warm-steps" in capsys.readouterr().err


def test_policies_of_a_fit_with_options_carry_their_held_out_match_with_the_stage():
    """The options scored are the method's own segmentation of the held-out demos, against the
    labels success needs: a segmentation that is the next target scores 1, a constant one its
    share; a method without options records none. Beside it, how well one observation predicts
    the options: the next target's own observability (low: patrol's stage is hidden), and 1 for
    a constant segmentation, which any classifier predicts."""
    from experiments import stages
    from spffo_jax.evaluation.observability import mode_observability

    demos = D.Demonstrations.load(Path(stages.REPO_ROOT) / "data" / "demos" / "patrol.npz")
    test_idx = np.arange(demos.num_trajectories)[-8:]
    truth = stages.OPTION_LABELS["patrol"](demos)
    result = types.SimpleNamespace(report_indices=test_idx, seeds=(0, 1), params={"w": np.zeros((2, 1))},
                                   restart_scores=np.array([[0.5, 0.7], [0.6, 0.4]]), chosen_restart=np.array([1, 0]),
                                   selection_score=np.array([0.7, 0.6]))

    def method(has_options):
        def segment(res, ds, i):  # seed 0 segments any demos as their next target, seed 1 as one option
            labels = stages.OPTION_LABELS["patrol"](ds)
            return labels if i == 0 else np.zeros_like(labels)
        return types.SimpleNamespace(has_options=has_options, segment=segment,
                                     policies=lambda res: {"deterministic": (None, None)})

    perfect, constant = stages._deterministic_policies(method(True), result, "patrol", demos)
    share = np.bincount(truth[test_idx][demos.mask[test_idx]]).max() / demos.mask[test_idx].sum()
    assert perfect.option_match == 1.0 and constant.option_match == pytest.approx(share)
    hidden = mode_observability(dataclasses.replace(demos, mode=np.where(demos.mask, truth, 0)))
    assert perfect.option_observability == {"accuracy": hidden["accuracy"], "majority": hidden["majority"]}
    assert perfect.option_observability["accuracy"] < hidden["majority"] + 0.2  # the stage stays hidden
    assert constant.option_observability == {"accuracy": 1.0, "majority": 1.0}
    assert perfect.chosen == {"restart": 1, "score": 0.7, "restart_scores": [0.5, 0.7]}  # what the selection kept
    assert constant.chosen == {"restart": 0, "score": 0.6, "restart_scores": [0.6, 0.4]}
    flat = stages._deterministic_policies(method(False), result, "patrol", demos)
    assert [p.option_match for p in flat] == [None, None] and [p.option_observability for p in flat] == [None, None]


def test_the_std_floor_row_is_the_dwell_row_with_the_floor(monkeypatch):
    from experiments import stages

    seen = {}
    monkeypatch.setattr(stages, "_spffo_variant", lambda task, data, seeds, opts, fields, row: seen.update(fields))
    stages.floored_spffo("cue", None, (0,), None)
    assert seen == {"min_dwell": stages.DWELL_PRIOR["cue"], "init": stages.DWELL_INIT, "min_std": stages.FLOOR_STD}
    assert stages.FLOORED in stages.METHODS
    with pytest.raises(SystemExit, match="no dwell prior for patrol"):
        stages.floored_spffo("patrol", None, (0,), None)


def test_the_decision_point_row_starts_from_the_next_choice_with_the_floor(monkeypatch):
    from experiments import stages

    seen = {}
    monkeypatch.setattr(stages, "_spffo_variant", lambda task, data, seeds, opts, fields, row: seen.update(fields))
    stages.decision_spffo("patrol", None, (0,), None)
    assert seen == {"init": "decision_points", "label_warmup_steps": stages.DECISION_WARMUP, "min_std": stages.FLOOR_STD,
                    "train_window": stages.DECISION_WINDOW}
    assert "min_dwell" not in seen  # no dwell prior: patrol has none
    assert stages.DECISIONS in stages.METHODS
    assert stages.variant_fields(stages.DECISIONS, "cue") == seen and stages.variant_fields("BC", "cue") == {}


def _act_synthetic(n=20, t=12, seed=0):
    """Demos whose action is a function of the observation, for fits that must learn something."""
    ds = _synthetic(False, n, t, seed)
    return dataclasses.replace(ds, act=np.asarray(ds.obs[..., :1] * 0.5, np.float32))


def test_a_checkpointed_row_resumes_its_own_fit_and_no_other(tmp_path, monkeypatch):
    """stages.py --checkpoints: a row's fit checkpoints under a folder of its task, row, seeds,
    settings and demos; the same row run again resumes there (the same parameters, no epoch
    trained again), while other seeds, settings or demos start fits of their own."""
    from experiments import stages

    results, real = [], stages.bc.fit
    monkeypatch.setattr(stages.bc, "fit", lambda *a, **k: results.append(real(*a, **k)) or results[-1])
    opts = types.SimpleNamespace(max_epochs=20, patience=None, train_window=None, nll_beta=0.5,
                                 checkpoints=str(tmp_path))
    ds, env = _act_synthetic(), envs.make("cue")
    first = stages._bc_policies(ds, env, (0, 1), opts, "cue", "BC")
    again = stages._bc_policies(ds, env, (0, 1), opts, "cue", "BC")
    assert [r.resumed_from for r in results] == [0, 20]
    for a, b in zip(first, again):
        assert all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params)))
    stages._bc_policies(ds, env, (0,), opts, "cue", "BC")  # other seeds
    stages._bc_policies(ds, env, (0, 1), types.SimpleNamespace(**{**vars(opts), "max_epochs": 10}), "cue", "BC")
    stages._bc_policies(_act_synthetic(seed=1), env, (0, 1), opts, "cue", "BC")  # other demos
    assert [r.resumed_from for r in results[2:]] == [0, 0, 0]
    assert len(list((tmp_path / "cue" / "BC").iterdir())) == 4
    assert stages.checkpointed(types.SimpleNamespace(checkpoints=None), "cue", "BC", (0,), None, ds) == {}


def test_a_baselines_fit_checkpoints_at_the_cadence_it_is_given(tmp_path):
    """The loss-based baselines' host loop (baselines._fit) takes checkpoint_every as SPFFO's fit
    does: 40 epochs in chunks of 10 keep the checkpoints of epochs 20 and 40 at a cadence of 20,
    and those of 30 and 40 (the last two of every chunk's) without one."""
    from spffo_jax.baselines import bc

    cfg = bc.Config(max_epochs=40, eval_every=10, patience=None)
    bc.fit(_act_synthetic(), cfg, seeds=(0,), out_dir=str(tmp_path / "every20"), checkpoint_every=20)
    bc.fit(_act_synthetic(), cfg, seeds=(0,), out_dir=str(tmp_path / "chunks"))
    kept = {d: sorted(int(p.name) for p in (tmp_path / d / "checkpoints").iterdir() if p.name.isdigit())
            for d in ("every20", "chunks")}
    assert kept == {"every20": [20, 40], "chunks": [30, 40]}


class _Stop(Exception):
    pass


def _stopping_learner():
    """(what its fit was given, a learner whose Config is a namespace of its fields and whose fit
    records its Config and keywords, then stops): what a row hands the library, nothing fitted."""
    seen = {}

    class Fake:
        def config(self, **fields):
            return types.SimpleNamespace(**fields)

        def fit(self, ds, cfg, seeds, **run):
            seen.update(run, cfg=cfg)
            raise _Stop

    return seen, Fake()


def test_spffo_rows_checkpoint_every_ten_chunks_not_every_chunk(monkeypatch, tmp_path):
    """An orbax save per 10-epoch chunk would be paid 300 times in a default fit: every row of a
    library fit (SPFFO's, the baselines', BC's) passes checkpoint_every, and the library-defaults
    row passes its checkpoint folder at all."""
    from experiments import stages

    seen, fake = _stopping_learner()
    monkeypatch.setattr(stages.methods, "get", lambda key: fake)
    with pytest.raises(_Stop):
        stages.METHODS[stages.LIBRARY]("patrol", stages.Data(_act_synthetic(), None), (0,),
                                       types.SimpleNamespace(progress=False, checkpoints=str(tmp_path)))
    assert seen["resume"] is True and seen["checkpoint_every"] == stages.CHECKPOINT_EPOCHS
    assert Path(seen["out_dir"]).parent == tmp_path / "patrol" / "SPFFO_library_defaults"
    seen.clear()
    monkeypatch.setattr(stages.bc, "fit", fake.fit)
    with pytest.raises(_Stop):
        stages.flat_bc("patrol", stages.Data(_act_synthetic(), None), (0,),
                       types.SimpleNamespace(progress=False, checkpoints=str(tmp_path), max_epochs=20, patience=None,
                                             train_window=None, nll_beta=0.5))
    assert seen["checkpoint_every"] == stages.CHECKPOINT_EPOCHS


def test_the_labelled_library_row_starts_the_defaults_one_restart_from_the_next_target(monkeypatch, tmp_path):
    """The diagnostic beside the defaults' row: the same Config but one restart, every restart
    started from MATCH_LABELS (the next target), in a checkpoint folder of its own; a task
    without such labels is refused before anything is fitted."""
    from experiments import stages

    seen, fake = _stopping_learner()
    labels = np.zeros((3, 4), np.int32) + 2
    monkeypatch.setattr(stages.methods, "get", lambda key: fake)
    monkeypatch.setitem(stages.MATCH_LABELS, "patrol", lambda ds: labels)
    row = stages.METHODS[stages.LIBRARY_LABELLED]
    opts = types.SimpleNamespace(progress=False, checkpoints=str(tmp_path))
    with pytest.raises(_Stop):
        row("patrol", stages.Data(_act_synthetic(), None), (0,), opts)
    assert seen["init_labels"] is labels and vars(seen["cfg"]) == {"restarts": 1}
    assert Path(seen["out_dir"]).parent.name == "SPFFO_library_defaults_from_next_target_labels_diagnostic"
    seen.clear()
    with pytest.raises(_Stop):  # the defaults' own row passes no labels
        stages.METHODS[stages.LIBRARY]("patrol", stages.Data(_act_synthetic(), None), (0,), opts)
    assert seen["init_labels"] is None and vars(seen["cfg"]) == {}
    with pytest.raises(SystemExit, match="no option labels for swimmer"):
        row("swimmer", stages.Data(_act_synthetic(), None), (0,), opts)


def test_patrol_far_is_patrol_with_every_length_scaled_and_its_speeds_kept():
    from envs.registry import FAR_SCALE

    far, shipped = envs.make("patrol_far"), envs.make("patrol")
    k = FAR_SCALE
    np.testing.assert_allclose(far.maze.ends, k * shipped.maze.ends, rtol=1e-6)
    assert (far.visit_radius, far.hub_radius, far.park_radius, far.scale) == pytest.approx(
        (k * shipped.visit_radius, k * shipped.hub_radius, k * shipped.park_radius, k))
    assert far.episode_length == k * shipped.episode_length and far.creep_speed == shipped.creep_speed
    with pytest.raises(ValueError, match="scale 0"):
        patrol.Patrol(scale=0)


def test_the_gru_row_fits_each_seed_in_a_checkpoint_folder_of_its_own(tmp_path, monkeypatch):
    from experiments import recurrent_bc, stages

    class Stop(Exception):
        pass

    seen = []

    def fit(ds, steps, seed, checkpoint_dir=None):
        seen.append(checkpoint_dir)
        if len(seen) == 2:
            raise Stop
        return None, None, None, None

    monkeypatch.setattr(recurrent_bc, "fit", fit)
    monkeypatch.setattr(recurrent_bc, "policy", lambda model, norm: (None, None))
    with pytest.raises(Stop):
        stages.recurrent_bc_row("patrol", stages.Data(_act_synthetic(), None), (0, 1),
                                types.SimpleNamespace(checkpoints=str(tmp_path)))
    assert [Path(d).parent for d in seen] == [tmp_path / "patrol" / "BC_with_memory_GRU_reference"] * 2
    assert [Path(d).name.split("-")[0] for d in seen] == ["s0", "s1"]


@pytest.mark.slow
def test_patrol_far_expert_remembers_the_leg_over_hundreds_of_steps():
    """The far variant's point: the shipped task's proportions (its oracle copies the expert), with
    memory spans around 500 steps and none past 1500, and the expert's visits in order, with and
    without DART noise on its actions."""
    from experiments.stage_policy import Policy, evaluate

    env = pointmass.StageObservation(envs.make("patrol_far"))
    params, init_carry, fn = env.expert
    rate, out = evaluate(Policy(env, fn, params, init_carry), 4, 0, trajectory=True)
    spans = [s for p in np.asarray(out.info["pos"]) for s in patrol.memory_spans(p, env.env.maze,
                                                                                   hub_radius=env.env.hub_radius)]
    assert rate == 1.0 and np.median(spans) >= 500 and max(spans) <= 1500
    noisy = make_demos.staged_trajectories("patrol_far", 4, env.env.episode_length, 0, True, 0.2)
    assert noisy["success"].all()
    # the labels its fits' options are matched against: the env's own next target, on its trident
    from experiments import stages

    ds = D.Demonstrations.create(noisy["obs"][..., :4], noisy["act"], mode=noisy["mode"])
    labels = stages.MATCH_LABELS["patrol_far"](ds)
    np.testing.assert_array_equal(labels[:, 1:], noisy["info"]["next_target"][:, :-1])
    assert "patrol_far" not in stages.OPTION_LABELS  # no diagnostic row's cell there


@pytest.mark.slow
def test_patrol_long_expert_remembers_the_leg_over_hundreds_of_steps():
    """The long variant's point: its memory spans reach 500-1500 steps, and its expert still makes
    the required visits in order within an episode."""
    from experiments.stage_policy import Policy, evaluate

    env = pointmass.StageObservation(envs.make("patrol_long"))
    params, init_carry, fn = env.expert
    rate, out = evaluate(Policy(env, fn, params, init_carry), 4, 0, trajectory=True)
    spans = [s for xy in np.asarray(out.info["pos"]) for s in patrol.memory_spans(xy, env.env.maze)]
    assert rate == 1.0 and 500 <= min(spans) and max(spans) <= 1500
