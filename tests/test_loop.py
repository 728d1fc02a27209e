"""The one host loop (spffo_jax/training/loop.py) on toy learners that compile in a second: epochs and
chunks, a key per step, restarts and their choice, early stopping, checkpoints and resume."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from spffo_jax.training import loop

DATA = jnp.arange(12.0)[:, None]  # 12 "trajectories" of one number each


def toy(score_of=lambda w: -(w - 3.0) ** 2):
    """w moves towards the batch mean by a key-dependent step; the held-out score is score_of(w)."""

    def init(key):
        return {"w": jax.random.normal(key, ()), "n": jnp.zeros((), jnp.int32), "keys": jnp.zeros((), jnp.uint32)}

    def step(state, batch, key):
        target = jnp.mean(batch)
        noise = jax.random.uniform(key, ()) * 1e-3
        w = state["w"] + 0.1 * (target - state["w"]) + noise
        bits = jax.random.key_data(key)[-1] if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key[-1]
        return {"w": w, "n": state["n"] + 1, "keys": state["keys"] ^ bits.astype(jnp.uint32)}, {"loss": (w - target) ** 2}

    return loop.Learner(init=init, step=step, score=lambda s: score_of(s["w"]), params=lambda s: s)


def test_epochs_batches_and_an_exact_stop():
    cfg = loop.LoopConfig(max_epochs=25, eval_every=10, batch_size=5, patience=None)
    out = loop.run(toy(), DATA, cfg, seeds=[0], progress=False)
    # 25 epochs exactly, though 25 is not a multiple of 10 (chunks of 10, 10, 5); 12 // 5 = 2 steps each
    assert out.epochs_run == 25 and int(out.params["n"][0]) <= 50
    assert out.history["loss"].shape == (25, 1)
    assert np.isnan(out.history["selection_score"][:9]).all() and np.isfinite(out.history["selection_score"][[9, 19, 24]]).all()


def test_every_step_and_member_gets_its_own_key():
    cfg = loop.LoopConfig(max_epochs=4, eval_every=4, batch_size=6, patience=None, select_best=False)
    out = loop.run(toy(), DATA, cfg, seeds=[0, 1], progress=False)
    assert np.all(np.asarray(out.params["n"]) == 8)
    xor = np.asarray(out.params["keys"])
    assert xor[0] != xor[1] and np.all(xor != 0)  # members drew different keys, and keys changed per step


def test_member_keys_restart_zero_is_the_seed_itself():
    keys = np.asarray(loop.member_keys([3, 7], restarts=3))
    np.testing.assert_array_equal(keys[0], np.asarray(jax.random.PRNGKey(3)))
    np.testing.assert_array_equal(keys[3], np.asarray(jax.random.PRNGKey(7)))
    assert len({tuple(k) for k in keys}) == 6


def test_restarts_keep_the_best_held_out_one_per_seed():
    # A score with two optima: w < 0 is the bad basin. Training does not move w here (lr 0
    # through a batch mean equal to w is impossible, so use no data and a frozen step).
    def frozen_step(state, batch, key):
        return state, {"loss": jnp.zeros(())}

    learner = toy(score_of=lambda w: jnp.where(w > 0, 1.0, 0.0) - 0.01 * jnp.abs(w))._replace(step=frozen_step)
    cfg = loop.LoopConfig(max_epochs=2, eval_every=1, batch_size=None, patience=None, restarts=6)
    out = loop.run(learner, None, cfg, seeds=[0, 1], progress=False)
    assert out.restart_scores.shape == (2, 6) and out.chosen_restart.shape == (2,)
    for s in range(2):
        assert out.chosen_restart[s] == np.argmax(out.restart_scores[s])
        assert out.best_score[s] == out.restart_scores[s].max()
    init_w = np.asarray(jax.vmap(lambda k: jax.random.normal(jax.random.split(k)[0], ()))(loop.member_keys([0, 1], 6)))
    np.testing.assert_allclose(np.asarray(out.params["w"]), init_w.reshape(2, 6)[np.arange(2), out.chosen_restart])
    assert (np.asarray(out.params["w"]) > 0).all()  # each seed escaped the bad basin through its restarts


def test_early_stopping_waits_for_every_member():
    cfg = loop.LoopConfig(max_epochs=1000, eval_every=5, batch_size=12, patience=20)
    out = loop.run(toy(score_of=lambda w: jnp.zeros(())), DATA, cfg, seeds=[0, 1], progress=False)
    assert out.epochs_run == 25  # first chunk improves on -inf, then 20 stale epochs for both
    np.testing.assert_array_equal(out.best_epoch, [5, 5])


def test_metrics_rows_name_seed_and_restart(tmp_path):
    cfg = loop.LoopConfig(max_epochs=4, eval_every=2, batch_size=6, patience=None, restarts=2)
    loop.run(toy(), DATA, cfg, seeds=[5], out_dir=tmp_path, progress=False)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 4 * 2
    assert {(r["epoch"], r["seed"], r["restart"]) for r in rows} == {(e, 5, r) for e in range(1, 5) for r in (0, 1)}
    assert all((r["selection_score"] is None) == (r["epoch"] % 2 == 1) for r in rows)


class Killed(Exception):
    """What a test's callback raises for a kill."""


def _killed_at_20(run_dir, cfg=None, seeds=(0,)):
    """A run of 30 epochs in `run_dir` killed after epoch 20 (its checkpoint); the config."""
    cfg = cfg or loop.LoopConfig(max_epochs=30, eval_every=10, batch_size=4, patience=None)

    def kill_at_20(epoch, summary):
        if epoch == 20:
            raise Killed

    with pytest.raises(Killed):
        loop.run(toy(), DATA, cfg, seeds=list(seeds), out_dir=run_dir, progress=False, callback=kill_at_20)
    return cfg


def test_resume_after_a_kill_reaches_the_same_state(tmp_path):
    cfg = loop.LoopConfig(max_epochs=30, eval_every=10, batch_size=4, patience=None, restarts=2)
    whole = loop.run(toy(), DATA, cfg, seeds=[0, 1], progress=False)
    run_dir = tmp_path / "run"
    _killed_at_20(run_dir, cfg, seeds=(0, 1))
    with pytest.raises(FileExistsError, match="resume"):
        loop.run(toy(), DATA, cfg, seeds=[0, 1], out_dir=run_dir, progress=False)
    resumed = loop.run(toy(), DATA, cfg, seeds=[0, 1], out_dir=run_dir, resume=True, progress=False)
    assert resumed.resumed_from == 20 and resumed.epochs_run == 30
    for a, b in zip(jax.tree.leaves(whole.params), jax.tree.leaves(resumed.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [e for e in range(1, 31) for _ in range(4)]  # no rows repeated
    np.testing.assert_array_equal(resumed.history["loss"], whole.history["loss"])


def test_resume_drops_a_last_line_cut_by_the_kill_with_a_warning(tmp_path):
    run_dir = tmp_path / "run"
    cfg = _killed_at_20(run_dir)
    with open(run_dir / "metrics.jsonl", "a") as f:
        f.write('{"epoch": 21, "seed": 0, "resta')  # the kill came mid-line
    with pytest.warns(UserWarning, match="metrics.jsonl: dropped its last line"):
        resumed = loop.run(toy(), DATA, cfg, seeds=[0], out_dir=run_dir, resume=True, progress=False)
    whole = loop.run(toy(), DATA, cfg, seeds=[0], progress=False)
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == list(range(1, 31))
    np.testing.assert_array_equal(resumed.history["loss"], whole.history["loss"])


def test_a_bad_line_before_the_last_is_an_error_naming_the_file(tmp_path):
    """Only the last line can be cut by a kill: a bad one elsewhere is damage, not a kill."""
    run_dir = tmp_path / "run"
    cfg = _killed_at_20(run_dir)
    lines = (run_dir / "metrics.jsonl").read_text().splitlines(keepends=True)
    (run_dir / "metrics.jsonl").write_text("".join(lines[:3] + ["{not json\n"] + lines[3:]))
    with pytest.raises(ValueError, match="metrics.jsonl: line 4 is not JSON"):
        loop.run(toy(), DATA, cfg, seeds=[0], out_dir=run_dir, resume=True, progress=False)


def test_a_kill_while_resuming_leaves_the_metrics_file_whole(tmp_path, monkeypatch):
    """The resume rewrites metrics.jsonl without the rows its checkpoint does not cover: into a
    new file that replaces the old one, so a kill during the rewrite loses nothing."""
    run_dir = tmp_path / "run"
    cfg = _killed_at_20(run_dir)
    before = (run_dir / "metrics.jsonl").read_text()
    dumps = json.dumps

    def killed(obj, *args, **kwargs):  # the kill comes while metrics rows are written
        if isinstance(obj, dict) and "epoch" in obj:
            raise Killed
        return dumps(obj, *args, **kwargs)

    monkeypatch.setattr(json, "dumps", killed)
    with pytest.raises(Killed):
        loop.run(toy(), DATA, cfg, seeds=[0], out_dir=run_dir, resume=True, progress=False)
    monkeypatch.undo()
    assert (run_dir / "metrics.jsonl").read_text() == before


def _peaked_at(epoch):
    """An online learner (no data, one step per epoch) whose score peaks after `epoch` epochs;
    its w takes a random walk, so its parameters differ at every epoch."""

    def init(key):
        return {"n": jnp.zeros((), jnp.int32), "w": jax.random.normal(key, ())}

    def step(state, batch, key):
        return {"n": state["n"] + 1, "w": state["w"] + jax.random.normal(key, ())}, {"loss": state["w"]}

    return loop.Learner(init=init, step=step, score=lambda s: -((s["n"] - epoch) ** 2).astype(jnp.float32),
                        params=lambda s: s)


def _scored(history) -> dict:
    """{epoch: score of member 0} at the epochs the run scored."""
    ll = np.asarray(history["selection_score"])[:, 0]
    return {e + 1: float(v) for e, v in enumerate(ll) if np.isfinite(v)}


def test_a_resume_with_a_larger_budget_is_the_uninterrupted_run(tmp_path):
    """Chunks end at multiples of eval_every counted from epoch 0 (and at the budget), whatever
    the budget. A run of 25 epochs keeps its best of epochs 10, 20 and 25; resumed to 40, it
    scores at 30 and 40 as a run of 40 does, and keeps what that run keeps (the peak at 30)."""
    cfg = loop.LoopConfig(max_epochs=25, eval_every=10, batch_size=None, patience=None)
    short = loop.run(_peaked_at(30), None, cfg, seeds=[0], out_dir=tmp_path / "run", progress=False)
    assert short.best_epoch[0] == 25 and int(short.params["n"][0]) == 25
    longer = dataclasses.replace(cfg, max_epochs=40)
    resumed = loop.run(_peaked_at(30), None, longer, seeds=[0], out_dir=tmp_path / "run", resume=True,
                       progress=False)
    whole = loop.run(_peaked_at(30), None, longer, seeds=[0], progress=False)
    assert resumed.resumed_from == 25 and whole.best_epoch[0] == 30 and resumed.best_epoch[0] == 30
    for a, b in zip(jax.tree.leaves(resumed.params), jax.tree.leaves(whole.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert _scored(whole.history) == {10: -400.0, 20: -100.0, 30: 0.0, 40: -100.0}
    assert _scored(resumed.history) == {**_scored(whole.history), 25: -25.0}  # the short run's own end too
    np.testing.assert_array_equal(resumed.history["loss"], whole.history["loss"])


def test_a_resume_of_a_finished_run_returns_what_it_returned(tmp_path):
    cfg = loop.LoopConfig(max_epochs=25, eval_every=10, batch_size=None, patience=None)
    first = loop.run(_peaked_at(30), None, cfg, seeds=[0], out_dir=tmp_path / "run", progress=False)
    again = loop.run(_peaked_at(30), None, cfg, seeds=[0], out_dir=tmp_path / "run", resume=True, progress=False)
    assert again.best_epoch[0] == first.best_epoch[0] == 25 and again.best_score[0] == first.best_score[0]
    for a, b in zip(jax.tree.leaves(first.params), jax.tree.leaves(again.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_bad_seeds_and_config_are_refused():
    with pytest.raises(ValueError, match="distinct"):
        loop.run(toy(), DATA, loop.LoopConfig(max_epochs=1), seeds=[1, 1], progress=False)
    with pytest.raises(ValueError, match="restarts=0"):
        loop.LoopConfig(restarts=0)


def test_init_inputs_reach_each_seeds_restarts():
    learner = loop.Learner(init=lambda key, x: {"w": x + 0.0 * jax.random.normal(key, ())},
                           step=lambda s, b, k: (s, {"loss": jnp.zeros(())}), score=lambda s: -s["w"] ** 2)
    cfg = loop.LoopConfig(max_epochs=1, eval_every=1, batch_size=None, patience=None, restarts=2)
    out = loop.run(learner, None, cfg, seeds=[0, 1], init_inputs=jnp.array([2.0, -5.0]), progress=False)
    np.testing.assert_allclose(np.asarray(out.params["w"]), [2.0, -5.0])


def test_restart_inputs_reach_that_restart_of_every_seed():
    """restart r of each seed gets entry r; the held-out choice sees which restart did best."""
    learner = loop.Learner(init=lambda key, x: {"w": x + 0.0 * jax.random.normal(key, ())},
                           step=lambda s, b, k: (s, {"loss": jnp.zeros(())}), score=lambda s: s["w"])
    cfg = loop.LoopConfig(max_epochs=1, eval_every=1, batch_size=None, patience=None, restarts=3)
    out = loop.run(learner, None, cfg, seeds=[0, 1], restart_inputs=jnp.array([1.0, 3.0, 2.0]), progress=False)
    np.testing.assert_allclose(out.restart_scores, [[1.0, 3.0, 2.0]] * 2)
    np.testing.assert_array_equal(out.chosen_restart, [1, 1])
    with pytest.raises(ValueError, match="leading axis of 3"):
        loop.run(learner, None, cfg, seeds=[0], restart_inputs=jnp.array([1.0, 3.0]), progress=False)



def test_seed_and_restart_inputs_reach_init_as_a_pair():
    learner = loop.Learner(init=lambda key, pair: {"w": 10.0 * pair[0] + pair[1] + 0.0 * jax.random.normal(key, ())},
                           step=lambda s, b, k: (s, {"loss": jnp.zeros(())}), score=lambda s: s["w"])
    cfg = loop.LoopConfig(max_epochs=1, eval_every=1, batch_size=None, patience=None, restarts=3)
    out = loop.run(learner, None, cfg, seeds=[0, 1], init_inputs=jnp.array([1.0, 2.0]),
                   restart_inputs=jnp.array([1.0, 3.0, 2.0]), progress=False)
    np.testing.assert_allclose(out.restart_scores, [[11.0, 13.0, 12.0], [21.0, 23.0, 22.0]])


def test_checkpoints_keep_zero_size_arrays(tmp_path):
    """An MJX env state holds zero-size arrays (`act` where no actuator has an activation), which
    orbax refuses to write: the checkpointer stores and restores them by their template."""
    from spffo_jax.training import checkpoint

    tree = {"w": jnp.arange(6.0).reshape(2, 3), "act": jnp.zeros((4, 0)), "step": jnp.asarray(7, jnp.int32)}
    ckpt = checkpoint.Checkpointer(tmp_path / "ckpt")
    ckpt.save(3, tree)
    like = jax.tree.map(jnp.zeros_like, tree)
    back = ckpt.restore(like)
    ckpt.close()
    assert back["act"].shape == (4, 0) and back["act"].dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(back["w"]), np.asarray(tree["w"]))
    assert int(back["step"]) == 7
