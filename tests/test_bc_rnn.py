"""BC-RNN (experiments/bc_rnn.py): its GMM density, its rollout's LSTM resets, its masked loss,
its training and tuning by held-out NLL, their checkpoints and resumption, its CLI's refusals.
Tiny shapes throughout."""

import dataclasses
import re
import types

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import bc_rnn
from spffo_jax.data import Demonstrations
from spffo_jax.spffo.models import Normalizer


def test_gmm_log_prob_is_the_mixture_density():
    rng = np.random.default_rng(0)
    means, stds = rng.normal(size=(3, 2)), rng.uniform(0.2, 1.5, (3, 2))
    logits, action = rng.normal(size=3), rng.normal(size=2)
    weights = np.exp(logits) / np.exp(logits).sum()
    density = sum(w * np.prod(np.exp(-0.5 * ((action - m) / s) ** 2) / (s * np.sqrt(2 * np.pi)))
                  for w, m, s in zip(weights, means, stds))
    got = bc_rnn.gmm_log_prob(jnp.asarray(means), jnp.asarray(stds), jnp.asarray(logits), jnp.asarray(action))
    np.testing.assert_allclose(float(got), np.log(density), rtol=1e-5)
    # batched over leading axes, and the deterministic action is the most likely mode's mean
    batch = bc_rnn.gmm_log_prob(jnp.stack([means] * 4), jnp.stack([stds] * 4), jnp.stack([logits] * 4),
                                jnp.stack([action] * 4))
    np.testing.assert_allclose(np.asarray(batch), np.log(density), rtol=1e-5)
    np.testing.assert_allclose(bc_rnn.gmm_action(jnp.asarray(means * 5), jnp.asarray(logits)),
                               np.clip(5 * means[np.argmax(logits)], -1, 1))


def test_the_head_squashes_means_and_floors_stds():
    model = bc_rnn.BCRNN(units=4, layers=2, act_dim=2, modes=5)
    state = bc_rnn.zero_state(4, 2)
    params = model.init(jax.random.PRNGKey(0), state, jnp.zeros(3), method=bc_rnn.BCRNN.step)
    params = jax.tree.map(lambda p: 100.0 * p - 50.0, params)  # drive the head to its limits
    _, (means, stds, logits) = model.apply(params, state, jnp.ones(3), method=bc_rnn.BCRNN.step)
    assert means.shape == stds.shape == (5, 2) and logits.shape == (5,)
    assert np.all(np.abs(means) <= 1) and np.all(stds >= bc_rnn.MIN_STD)


def _policy(horizon, units=4, obs_dim=3):
    cfg = bc_rnn.Config(rnn_horizon=horizon, units=units, layers=2, modes=2)
    model = bc_rnn.model_of(cfg, 2)
    params = model.init(jax.random.PRNGKey(1), bc_rnn.zero_state(units, 2), jnp.zeros(obs_dim),
                        method=bc_rnn.BCRNN.step)
    norm = Normalizer(np.zeros(obs_dim, np.float32), np.ones(obs_dim, np.float32))
    fit = bc_rnn.Fit(model, params, norm, 0.0, cfg)
    init_carry, policy_fn = bc_rnn.policy(fit)
    step = jax.jit(lambda c, s: policy_fn(params, c, s, None))

    def run(obs):
        carry, out = init_carry(), []
        for s in obs:
            a, carry = step(carry, s)
            out.append(np.asarray(a))
        return np.stack(out), carry

    return fit, run


def test_the_rollout_resets_the_lstm_exactly_every_rnn_horizon_steps():
    obs = np.asarray(jax.random.normal(jax.random.PRNGKey(0), (11, 3)) * 2.0)
    fit, run = _policy(horizon=3)
    whole, carry = run(obs)
    assert int(carry[0]) == 11  # the step counter
    for k in (1, 2, 3):  # a fresh policy started at k*H acts as the running one from there on
        np.testing.assert_allclose(run(obs[3 * k:])[0], whole[3 * k:], rtol=1e-5, atol=1e-6)
    for t in (1, 2, 4, 5, 7):  # ... and nowhere else: between resets the state remembers
        assert not np.allclose(run(obs[t:])[0][0], whole[t], atol=1e-4), t
    # the acting policy is the unroll the loss and the held-out NLL score
    means, _, logits = bc_rnn.unroll(fit.model, fit.params, 3, jnp.asarray(obs))
    np.testing.assert_allclose(jax.vmap(bc_rnn.gmm_action)(means, logits), whole, rtol=1e-5, atol=1e-6)


def test_with_horizon_none_the_rollout_never_resets():
    obs = np.asarray(jax.random.normal(jax.random.PRNGKey(0), (11, 3)) * 2.0)
    fit, run = _policy(horizon=None)
    whole, _ = run(obs)
    for t in (3, 6, 9, 10):
        assert not np.allclose(run(obs[t:])[0][0], whole[t], atol=1e-4), t
    means, _, logits = bc_rnn.unroll(fit.model, fit.params, None, jnp.asarray(obs))
    np.testing.assert_allclose(jax.vmap(bc_rnn.gmm_action)(means, logits), whole, rtol=1e-5, atol=1e-6)


def _stepped(model, params, horizon, x):
    """`step` scanned over x [T, ds]: the policy's outputs with the head inside the time loop."""
    carry = (jnp.zeros((), jnp.int32), bc_rnn.zero_state(model.units, model.layers))
    return jax.lax.scan(lambda c, s: bc_rnn.step(model, params, horizon, c, s), carry, x)[1]


@pytest.mark.parametrize("horizon", [3, None])
@pytest.mark.parametrize("unroll", [1, 4])
def test_unroll_is_the_stepped_policy(horizon, unroll, monkeypatch):
    monkeypatch.setattr(bc_rnn, "UNROLL", unroll)
    model = bc_rnn.BCRNN(units=8, layers=2, act_dim=2, modes=3)
    params = model.init(jax.random.PRNGKey(2), bc_rnn.zero_state(8, 2), jnp.zeros(3), method=bc_rnn.BCRNN.step)
    params = jax.tree.map(lambda p: 3.0 * p, params)  # gates away from their linear middle
    x = jax.random.normal(jax.random.PRNGKey(3), (11, 3)) * 2.0
    got, want = bc_rnn.unroll(model, params, horizon, x), _stepped(model, params, horizon, x)
    for g, w in zip(got, want):
        assert g.shape == w.shape
        np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-6)


def test_a_fit_is_that_of_the_stepped_policy(monkeypatch):
    ds, _ = _memory_task(n=10, t=6)
    cfg = bc_rnn.Config(rnn_horizon=4, units=8, lr=1e-2, batch=4, modes=2)
    fast = bc_rnn.fit(ds, cfg, 20, seed=0)
    monkeypatch.setattr(bc_rnn, "unroll", _stepped)
    stepped = bc_rnn.fit(ds, cfg, 20, seed=0)
    assert fast.heldout_nll == pytest.approx(stepped.heldout_nll, rel=1e-5, abs=1e-5)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5), fast.params, stepped.params)


def test_padded_steps_do_not_change_the_loss():
    model = bc_rnn.BCRNN(units=4, layers=2, act_dim=2, modes=3)
    params = model.init(jax.random.PRNGKey(0), bc_rnn.zero_state(4, 2), jnp.zeros(3), method=bc_rnn.BCRNN.step)
    rng = np.random.default_rng(0)
    x, act = rng.normal(size=(3, 6, 3)).astype(np.float32), rng.uniform(-1, 1, (3, 6, 2)).astype(np.float32)
    mask = np.ones((3, 6), np.float32)
    mask[0, 4:], mask[2, 2:] = 0, 0
    pad = mask == 0
    loss = float(bc_rnn.sequence_nll(model, params, None, x, act, mask))
    x2, act2 = x.copy(), act.copy()
    x2[pad], act2[pad] = 1e6, -1e6  # garbage where padded
    assert float(bc_rnn.sequence_nll(model, params, None, x2, act2, mask)) == pytest.approx(loss, rel=1e-6)
    # ... and the loss is the mean over valid steps: the valid rows alone, weighted by their length
    per = [float(bc_rnn.sequence_nll(model, params, None, x[i:i + 1, :n], act[i:i + 1, :n], np.ones((1, n))))
           for i, n in enumerate((4, 6, 2))]
    assert loss == pytest.approx(np.dot(per, (4, 6, 2)) / 12, rel=1e-5)


def test_sampled_windows_respect_the_demos_ends():
    x = np.arange(2 * 5, dtype=np.float32).reshape(2, 5, 1) + 1
    mask = np.array([[1, 1, 1, 1, 1], [1, 1, 1, 0, 0]], np.float32)
    sample = jax.jit(bc_rnn.windows(x, x.copy(), mask, horizon=4, batch=200))
    xb, _, mb = (np.asarray(a) for a in sample(jax.random.PRNGKey(0)))
    assert xb.shape == (200, 4, 1) and mb.shape == (200, 4)
    starts = {float(v) for v in xb[:, 0, 0]}
    assert starts == {1, 2, 3, 4, 5, 6, 7, 8}  # every valid step starts windows, no padded one
    for xw, mw in zip(xb[..., 0], mb):  # a window is its demo from the start on, zero-padded past its end
        d, t = divmod(int(xw[0]) - 1, 5)
        np.testing.assert_array_equal(xw, np.pad(x[d, :, 0], (0, 4))[t:t + 4])
        np.testing.assert_array_equal(mw, np.pad(mask[d], (0, 4))[t:t + 4])
    whole = bc_rnn.windows(x, x, mask, horizon=None, batch=200)(jax.random.PRNGKey(0))[0]
    assert whole.shape == (2, 5, 1) and {float(v) for v in whole[:, 0, 0]} == {1, 6}  # whole demos, each once


def _memory_task(n=40, t=8, seed=0):
    """The action at every step is the sign of the first observation's flag, which later steps omit."""
    rng = np.random.default_rng(seed)
    flag = rng.choice([-1.0, 1.0], n)
    obs = np.zeros((n, t, 2), np.float32)
    obs[:, 0, 0] = flag
    obs[:, :, 1] = rng.normal(size=(n, t))
    act = np.repeat((0.5 * flag)[:, None, None], t, 1) * np.ones((1, 1, 2))
    return Demonstrations.create(obs, act.astype(np.float32), np.ones((n, t), bool)), flag


def test_training_lowers_the_held_out_nll_on_a_task_that_needs_memory():
    ds, flag = _memory_task()
    cfg = bc_rnn.Config(rnn_horizon=None, units=16, lr=1e-2, batch=16, modes=2)
    before = bc_rnn.fit(ds, cfg, 1, seed=0)
    after = bc_rnn.fit(ds, cfg, 150, seed=0)
    assert np.isfinite(after.heldout_nll) and after.heldout_nll < before.heldout_nll - 1.0
    # the fitted policy remembers the flag at the last step on the held-out demos
    _, held = bc_rnn.split(len(flag), 0)
    assert len(held) == 8
    x = np.asarray(after.norm(np.asarray(ds.obs)[held]))
    means, _, logits = jax.vmap(lambda o: bc_rnn.unroll(after.model, after.params, None, o))(x)
    last = jax.vmap(bc_rnn.gmm_action)(means[:, -1], logits[:, -1])
    np.testing.assert_array_equal(np.sign(np.asarray(last)[:, 0]), flag[held])


def test_the_split_is_seeded_and_holds_out_a_fifth():
    train, held = bc_rnn.split(20, 3)
    assert len(held) == 4 and sorted({*train, *held}) == list(range(20)) and not set(train) & set(held)
    assert np.array_equal(held, bc_rnn.split(20, 3)[1]) and not np.array_equal(held, bc_rnn.split(20, 4)[1])


def test_tune_chooses_by_held_out_nll_alone(monkeypatch):
    configs = tuple(bc_rnn.Config(rnn_horizon=h, units=4) for h in (10, 50, 200, None))
    score = {10: 0.3, 50: -0.2, 200: float("nan"), None: 0.1}
    calls = []

    def fake_fit_group(ds, group, steps, seed, log=None, checkpoint_dir=None):
        calls.extend((cfg, steps, seed) for cfg in group)
        return [bc_rnn.Fit(None, None, None, score[cfg.rnn_horizon], cfg) for cfg in group]

    monkeypatch.setattr(bc_rnn, "fit_group", fake_fit_group)
    best, table = bc_rnn.tune("demos", configs, seed=7, steps=13)
    assert best == configs[1] and [c for c, _, _ in calls] == list(configs)
    assert all(s == 13 and seed == 7 for _, s, seed in calls)
    assert [r["rnn_horizon"] for r in table] == [10, 50, 200, None]
    assert table[1]["heldout_nll"] == -0.2 and {"units", "lr", "fit_s"} <= set(table[0])
    assert len(bc_rnn.CONFIGS) <= 8 and {c.rnn_horizon for c in bc_rnn.CONFIGS} == {10, 50, 200, None}
    with pytest.raises(ValueError):
        bc_rnn.tune("demos", configs * 3)


def test_tune_on_real_fits_returns_the_least_held_out_nll():
    # One mode: a GMM of two would model the forgotten flag as a two-peaked action and lose only
    # log 2 per step, within what a few held-out demos' noise can swing (measured on 4 seeds).
    ds, _ = _memory_task(n=40, t=6)
    configs = (bc_rnn.Config(rnn_horizon=None, units=8, lr=1e-2, batch=8, modes=1),
               bc_rnn.Config(rnn_horizon=2, units=8, lr=1e-2, batch=8, modes=1))
    best, table = bc_rnn.tune(ds, configs, seed=0, steps=150)
    scores = [r["heldout_nll"] for r in table]
    assert best == configs[int(np.argmin(scores))]
    assert best.rnn_horizon is None  # resetting every 2 steps forgets the flag; the whole episode keeps it
    assert dataclasses.asdict(best) == {k: table[int(np.argmin(scores))][k] for k in dataclasses.asdict(best)}


@pytest.mark.parametrize("args", [["--steps", "-5"], ["--steps", "0"], ["--rnn-horizon", "0"],
                                  ["--rnn-horizon", "-3"], ["--rnn-horizon", "ten"], ["--units", "0"],
                                  ["--lr", "0"], ["--task", "ant"]])
def test_bad_cli_input_exits_with_code_2(args, capsys):
    with pytest.raises(SystemExit) as e:
        bc_rnn.main(args)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "error:" in err[-1] and sum("error:" in x for x in err) == 1


def test_a_group_of_learning_rates_trains_as_each_alone():
    ds, _ = _memory_task(n=10, t=5)
    group = [bc_rnn.Config(rnn_horizon=2, units=4, lr=lr, batch=4, modes=2) for lr in (1e-2, 3e-3)]
    together = bc_rnn.fit_group(ds, group, 7, seed=1)
    for cfg, f in zip(group, together):
        alone = bc_rnn.fit(ds, cfg, 7, seed=1)
        assert f.config == cfg and f.heldout_nll == pytest.approx(alone.heldout_nll, rel=1e-4)
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6), f.params, alone.params)
    assert together[0].heldout_nll != pytest.approx(together[1].heldout_nll, rel=1e-6)  # the lr mattered
    # seven steps in chunks of three are the same seven steps
    chunked = bc_rnn.CHUNK
    try:
        bc_rnn.CHUNK = 3
        again = bc_rnn.fit(ds, group[0], 7, seed=1)
    finally:
        bc_rnn.CHUNK = chunked
    assert again.heldout_nll == pytest.approx(together[0].heldout_nll, rel=1e-4)
    with pytest.raises(ValueError, match="differ in lr only"):
        bc_rnn.fit_group(ds, [group[0], dataclasses.replace(group[1], rnn_horizon=3)], 1, seed=0)


def test_tune_trains_each_horizon_once_with_its_learning_rates(monkeypatch):
    groups = []

    def fake_fit_group(ds, group, steps, seed, log=None, checkpoint_dir=None):
        groups.append([c.lr for c in group])
        return [bc_rnn.Fit(None, None, None, c.lr, c) for c in group]

    monkeypatch.setattr(bc_rnn, "fit_group", fake_fit_group)
    best, table = bc_rnn.tune("demos", bc_rnn.CONFIGS, seed=0, steps=1)
    assert groups == [[1e-4, 1e-3]] * 4 and best.lr == 1e-4
    assert [(r["rnn_horizon"], r["lr"]) for r in table] == [(c.rnn_horizon, c.lr) for c in bc_rnn.CONFIGS]


class Cut(Exception):
    """What a device call's time limit does to a fit: it stops between two chunks."""


def _cut_after(chunks):
    """A log that stops the fit at its `chunks`-th progress line (its checkpoint is saved by then)."""
    lines = []

    def log(line):
        lines.append(line)
        if len(lines) == chunks:
            raise Cut

    return log


def _progress(lines):
    """The 'done/steps' of each progress line."""
    return [re.search(r"(\d+/\d+) steps", line).group(1) for line in lines]


def _assert_same_params(a, b):
    jax.tree.map(np.testing.assert_array_equal, a, b)


def test_a_cut_fit_resumes_to_the_uninterrupted_result_bit_for_bit(tmp_path, monkeypatch):
    monkeypatch.setattr(bc_rnn, "CHUNK", 2)
    ds, _ = _memory_task(n=10, t=5)
    group = [bc_rnn.Config(rnn_horizon=2, units=4, lr=lr, batch=4, modes=2) for lr in (1e-2, 3e-3)]
    whole = bc_rnn.fit_group(ds, group, 7, seed=1)
    with pytest.raises(Cut):
        bc_rnn.fit_group(ds, group, 7, seed=1, log=_cut_after(2), checkpoint_dir=tmp_path)
    files = [p.relative_to(tmp_path) for p in tmp_path.rglob("*") if p.is_file()]
    assert [p.name for p in files] == ["carry.msgpack"]  # one file, overwritten each chunk, no temporary left
    lines = []
    resumed = bc_rnn.fit_group(ds, group, 7, seed=1, log=lines.append, checkpoint_dir=tmp_path)
    assert _progress(lines) == ["6/7", "7/7"]  # on from the 4 steps saved, not from 0
    for w, r in zip(whole, resumed):
        _assert_same_params(w.params, r.params)
        assert r.heldout_nll == w.heldout_nll and r.seconds > 0
    saved = flax.serialization.msgpack_restore((tmp_path / files[0]).read_bytes())
    assert set(saved) == {"params", "done", "seconds"} and saved["done"] == 7  # finished: no Adam state kept
    lines = []  # a finished fit comes back from its checkpoint without a step
    again = bc_rnn.fit_group(ds, group, 7, seed=1, log=lines.append, checkpoint_dir=tmp_path)
    assert lines == [] and [f.heldout_nll for f in again] == [f.heldout_nll for f in whole]
    _assert_same_params(again[1].params, whole[1].params)
    assert [p.relative_to(tmp_path) for p in tmp_path.rglob("*") if p.is_file()] == files


def test_a_fit_of_other_settings_or_demos_never_resumes_another_s_checkpoint(tmp_path, monkeypatch):
    monkeypatch.setattr(bc_rnn, "CHUNK", 2)
    ds, _ = _memory_task(n=10, t=5)
    cfg = bc_rnn.Config(rnn_horizon=2, units=4, lr=1e-2, batch=4, modes=2)
    bc_rnn.fit(ds, cfg, 4, seed=0, checkpoint_dir=tmp_path)
    others = ({"seed": 1}, {"cfg": dataclasses.replace(cfg, lr=3e-3)}, {"ds": _memory_task(n=10, t=5, seed=1)[0]},
              {"steps": 6})
    for other in others:
        args = {"ds": ds, "cfg": cfg, "steps": 4, "seed": 0, **other}
        lines = []
        got = bc_rnn.fit(**args, log=lines.append, checkpoint_dir=tmp_path)
        assert len(lines) == args["steps"] // 2, other  # every chunk trained, none taken from the first fit
        fresh = bc_rnn.fit(**args)
        _assert_same_params(got.params, fresh.params)
        assert got.heldout_nll == fresh.heldout_nll
    assert len(list(tmp_path.rglob("carry.msgpack"))) == 1 + len(others)
    folder = bc_rnn.checkpoint_folder(tmp_path, ds, (cfg,), 4, 0)
    assert (folder / "carry.msgpack").exists() and folder.parent == tmp_path


def test_a_cut_tune_trains_no_finished_group_again(tmp_path, monkeypatch):
    monkeypatch.setattr(bc_rnn, "CHUNK", 2)
    ds, _ = _memory_task(n=10, t=5)
    configs = tuple(bc_rnn.Config(rnn_horizon=h, units=4, lr=lr, batch=4, modes=2)
                    for h in (None, 2) for lr in (1e-2, 3e-3))
    best, table = bc_rnn.tune(ds, configs, seed=0, steps=6)
    with pytest.raises(Cut):  # cut after the first group's 3 chunks and the second's first
        bc_rnn.tune(ds, configs, seed=0, steps=6, log=_cut_after(4), checkpoint_dir=tmp_path)
    assert len(list(tmp_path.rglob("tuned.json"))) == len(list(tmp_path.rglob("carry.msgpack"))) == 1
    lines = []
    resumed, again = bc_rnn.tune(ds, configs, seed=0, steps=6, log=lines.append, checkpoint_dir=tmp_path)
    assert _progress(lines) == ["4/6", "6/6"] and all("horizon 2," in line for line in lines)
    assert resumed == best and [r["heldout_nll"] for r in again] == [r["heldout_nll"] for r in table]
    assert [{k: v for k, v in r.items() if k != "fit_s"} for r in again] == \
        [{k: v for k, v in r.items() if k != "fit_s"} for r in table]
    assert all(r["fit_s"] > 0 for r in again)
    # each finished group keeps its held-out NLLs alone, not its training state
    assert len(list(tmp_path.rglob("tuned.json"))) == 2 and not list(tmp_path.rglob("carry.msgpack"))
    lines = []
    assert bc_rnn.tune(ds, configs, seed=0, steps=6, log=lines.append, checkpoint_dir=tmp_path) == (resumed, again)
    assert lines == []


def test_the_stages_row_resumes_from_a_folder_of_its_task_row_seed_and_demos(tmp_path, monkeypatch, capsys):
    from experiments import stages

    monkeypatch.setattr(bc_rnn, "CHUNK", 2)
    monkeypatch.setattr(bc_rnn, "TUNE_STEPS", 2)
    monkeypatch.setattr(bc_rnn, "STEPS", 4)
    monkeypatch.setattr(bc_rnn, "CONFIGS", tuple(bc_rnn.Config(rnn_horizon=h, units=4, lr=1e-2, batch=4, modes=2)
                                                  for h in (None, 2)))
    ds, _ = _memory_task(n=10, t=5)
    opts = types.SimpleNamespace(checkpoints=str(tmp_path), progress=True)
    first = stages.bc_rnn_row("patrol", stages.Data(ds, ds), (0, 1), opts)
    assert len(_progress(capsys.readouterr().out.splitlines())) == 2 * (1 + 1 + 2)  # per seed: 2 groups, a fit
    again = stages.bc_rnn_row("patrol", stages.Data(ds, ds), (0, 1), opts)
    assert _progress(capsys.readouterr().out.splitlines()) == []  # all of it from the checkpoints
    for a, b in zip(first, again):
        _assert_same_params(a.params, b.params)
    seeds = sorted((tmp_path / "patrol").glob("*/*"))
    assert [p.parent.name for p in seeds] == ["BC_RNN_LSTM_2x400_GMM_5_reference"] * 2
    assert [p.name.split("-")[0] for p in seeds] == ["s0", "s1"]
    # experiments/gpu_stages.sh keeps the highest-numbered folder alone of a folder named checkpoints
    assert not any("checkpoints" in p.relative_to(tmp_path).parts for p in tmp_path.rglob("*"))
    stages.bc_rnn_row("patrol", stages.Data(_memory_task(n=10, t=5, seed=1)[0], ds), (0,), opts)  # other demos
    assert len(_progress(capsys.readouterr().out.splitlines())) == 4
    assert len(list((tmp_path / "patrol").glob("*/*"))) == 3


def test_groups_pretrained_beside_the_tune_are_read_not_trained_again(tmp_path, monkeypatch):
    monkeypatch.setattr(bc_rnn, "CHUNK", 2)
    ds, _ = _memory_task(n=10, t=5)
    configs = tuple(bc_rnn.Config(rnn_horizon=h, units=4, lr=lr, batch=4, modes=2)
                    for h in (2, None) for lr in (1e-2, 3e-3))
    best, table = bc_rnn.tune(ds, configs, seed=0, steps=4)
    lines = []  # the helper process: the whole-episode group alone, no choice made
    none, part = bc_rnn.tune(ds, configs, seed=0, steps=4, log=lines.append, checkpoint_dir=tmp_path, horizons={None})
    assert none is None and [r["rnn_horizon"] for r in part] == [None, None]
    assert lines and all("horizon None," in line for line in lines)
    assert len(list(tmp_path.rglob("tuned.json"))) == 1
    lines = []  # the row's process trains only what is left, and chooses as an undivided tune does
    got, again = bc_rnn.tune(ds, configs, seed=0, steps=4, log=lines.append, checkpoint_dir=tmp_path)
    assert lines and all("horizon 2," in line for line in lines)
    assert got == best and [r["heldout_nll"] for r in again] == [r["heldout_nll"] for r in table]


@pytest.mark.parametrize("horizons, checkpoints, words", [({None}, False, "needs a checkpoint_dir"),
                                                          ({7}, True, "[7] are none of them"),
                                                          (set(), True, "horizons of the configurations")])
def test_a_partial_tune_refuses_what_no_later_tune_could_read(tmp_path, horizons, checkpoints, words):
    ds, _ = _memory_task(n=10, t=5)
    configs = (bc_rnn.Config(rnn_horizon=None, units=4, lr=1e-2, batch=4, modes=2),)
    with pytest.raises(ValueError, match=re.escape(words)):
        bc_rnn.tune(ds, configs, seed=0, steps=2, checkpoint_dir=tmp_path if checkpoints else None, horizons=horizons)
    assert not list(tmp_path.iterdir())  # nothing half-written


def test_the_stages_pretune_fills_the_row_s_own_folders(tmp_path, monkeypatch, capsys):
    from experiments import stages

    monkeypatch.setattr(bc_rnn, "CHUNK", 2)
    monkeypatch.setattr(bc_rnn, "TUNE_STEPS", 2)
    monkeypatch.setattr(bc_rnn, "STEPS", 4)
    monkeypatch.setattr(bc_rnn, "CONFIGS", tuple(bc_rnn.Config(rnn_horizon=h, units=4, lr=1e-2, batch=4, modes=2)
                                                  for h in (2, None)))
    ds, _ = _memory_task(n=10, t=5)
    opts = types.SimpleNamespace(checkpoints=str(tmp_path), progress=True)
    stages.bc_rnn_pretune("patrol", stages.Data(ds, None), (0,), opts, [None])
    out = capsys.readouterr().out.splitlines()
    assert len(_progress([x for x in out if "bc_rnn:" in x])) == 1  # the whole-episode group's one chunk
    assert "BC-RNN tuning groups [None]" in out[-1]
    stages.bc_rnn_row("patrol", stages.Data(ds, ds), (0,), opts)
    lines = capsys.readouterr().out.splitlines()
    assert len(_progress(lines)) == 1 + 2  # horizon 2's tuning chunk, then the chosen one's fit (2 chunks)
    assert [x for x in lines if "/2 steps" in x and "horizon 2," not in x] == []  # no whole-episode tuning again


@pytest.mark.parametrize("args", [["--bc-rnn-pretune", "episode"],  # no --checkpoints
                                  ["--bc-rnn-pretune", "episode", "--checkpoints", "x", "--methods", "BC"],
                                  ["--bc-rnn-pretune", "0", "--checkpoints", "x"]])
def test_the_stages_pretune_refuses_flags_it_cannot_serve(args, capsys):
    from experiments import stages

    with pytest.raises(SystemExit) as e:
        stages.main(["--tasks", "patrol", *(["--methods", stages.BC_RNN] if "--methods" not in args else []), *args])
    assert e.value.code == 2 and "--bc-rnn-pretune" in capsys.readouterr().err
