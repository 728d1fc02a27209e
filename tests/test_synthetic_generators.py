"""Specification of spffo_jax.data.synthetic's point_mass and hidden_stage generators, GENERATORS and
oracle_log_emit (tests/test_synthetic.py covers switching_linear itself)."""

import inspect
import json

import jax
import numpy as np
import pytest

from spffo_jax import inference
from spffo_jax.data import Demonstrations, synthetic
from spffo_jax.data.synthetic import GENERATORS, hidden_stage, oracle_log_emit, point_mass, switching_linear
from spffo_jax.evaluation.metrics import option_recovery
from spffo_jax.evaluation.observability import mode_observability

SMALL = dict(num_trajectories=48, horizon=120)
NEW = {"point_mass": point_mass, "hidden_stage": hidden_stage}
ACT_DIM = {"point_mass": 2, "hidden_stage": 3}
OBS_DIM = {"point_mass": 4, "hidden_stage": 6}  # (p, v), and hidden_stage's wander point w
FIELDS = ("obs", "act", "mask", "mode", "reward")


def rms(x):
    """Root mean square; not std, so that a bias shows."""
    return float(np.sqrt((np.asarray(x, float) ** 2).mean()))


def valid_accuracy(pred, ds):
    return float((np.asarray(pred) == ds.mode)[ds.mask].mean())


def sticky_viterbi(ds, log_emit):
    """Viterbi paths [N, T] under a sticky Markov chain, stay = 1 - 1 / mean duration (as
    experiments/bench_recovery.py's oracle does)."""
    prm = ds.meta["params"]
    k = prm["num_modes"]
    stay = 1.0 - 2.0 / (prm["min_duration"] + prm["max_duration"])
    trans = np.full((k, k), (1.0 - stay) / max(k - 1, 1))
    np.fill_diagonal(trans, stay)
    log_trans = np.broadcast_to(np.log(trans), (ds.horizon, k, k)).astype(np.float32)
    log_init = np.full(k, -np.log(k), np.float32)
    path = jax.vmap(inference.viterbi, in_axes=(None, None, 0, 0))(
        log_init, log_trans, log_emit.astype(np.float32), ds.mask)
    return np.asarray(path)


@pytest.fixture(scope="module")
def full():
    return {name: gen(**SMALL, seed=0) for name, gen in NEW.items()}


@pytest.fixture(scope="module")
def padded():
    return {name: gen(**SMALL, seed=1, min_length=40) for name, gen in NEW.items()}


# ------------------------------------------------------------------ layout, padding, seeds


@pytest.mark.parametrize("name", sorted(NEW))
def test_shapes_dtypes_and_full_mask(full, name):
    d = full[name]
    n, t = SMALL["num_trajectories"], SMALL["horizon"]
    assert isinstance(d, Demonstrations)
    assert d.obs.shape == (n, t, OBS_DIM[name])
    assert d.act.shape == (n, t, ACT_DIM[name])
    assert d.mask.shape == d.mode.shape == d.reward.shape == (n, t)
    assert d.obs.dtype == np.float32 and d.act.dtype == np.float32 and d.reward.dtype == np.float32
    assert d.mode.dtype == np.int32 and d.mask.dtype == bool
    assert d.mask.all()  # no min_length: every trajectory is full
    assert set(np.unique(d.mode)) == {0, 1, 2}  # default num_modes = 3, every mode used
    assert np.isfinite(d.obs).all() and np.isfinite(d.act).all() and np.isfinite(d.reward).all()
    assert (d.reward <= 0).all()  # a tracking cost
    returns = d.reward.sum(axis=1)
    assert d.meta["expert_return_mean"] == pytest.approx(returns.mean(), rel=1e-4)
    assert d.meta["expert_return_std"] == pytest.approx(returns.std(), rel=1e-3)
    assert d.meta["task"] == name and d.meta["seed"] == 0
    d.validate()


@pytest.mark.parametrize("name", sorted(NEW))
def test_variable_lengths_are_a_valid_prefix_padded_with_zeros(padded, name):
    d = padded[name]
    lengths = d.lengths
    assert lengths.min() >= 40 and lengths.max() <= SMALL["horizon"]
    assert len(np.unique(lengths)) > 10  # lengths actually vary
    np.testing.assert_array_equal(d.mask, np.arange(SMALL["horizon"])[None] < lengths[:, None])  # valid first
    pad = ~d.mask
    assert pad.any()
    assert (d.obs[pad] == 0).all() and (d.act[pad] == 0).all()
    assert (d.mode[pad] == 0).all() and (d.reward[pad] == 0).all()
    # the valid steps are not zeroed (hidden_stage starts exactly at rest at the origin, so skip t = 0)
    assert (np.abs(d.act[d.mask]).sum(-1) > 0).all()
    assert (np.abs(d.obs[:, 1:][d.mask[:, 1:]]).sum(-1) > 0).all()
    d.validate()


@pytest.mark.parametrize("name", sorted(NEW))
def test_same_seed_same_data_other_seed_other_data(name):
    gen = NEW[name]
    kw = dict(num_trajectories=8, horizon=60, min_length=20)
    a, b, c = gen(**kw, seed=5), gen(**kw, seed=5), gen(**kw, seed=6)
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    assert a.meta == b.meta
    for f in ("obs", "act", "mode", "mask"):
        assert not np.array_equal(getattr(a, f), getattr(c, f)), f
    assert c.meta["seed"] == 6


@pytest.mark.parametrize("name", sorted(NEW))
def test_mode_schedule_honours_the_durations(name):
    d = NEW[name](num_trajectories=32, horizon=150, num_modes=2, seed=3, min_duration=7, max_duration=12)
    runs = []
    for row in d.mode:
        change = np.flatnonzero(np.diff(row)) + 1
        bounds = np.concatenate([[0], change, [len(row)]])
        runs += list(np.diff(bounds)[:-1])  # the last run is cut by the horizon
    assert min(runs) == 7 and max(runs) == 12
    assert set(np.unique(d.mode)) == {0, 1}


# ------------------------------------------------------------------ point_mass


@pytest.mark.parametrize("dt", [0.1, 0.05])
def test_point_mass_dynamics_hold_on_consecutive_valid_steps(dt):
    d = point_mass(**SMALL, seed=2, dt=dt, min_length=30)
    o, a = d.obs.astype(float), d.act.astype(float)
    p, v = o[..., :2], o[..., 2:]
    both = d.mask[:, 1:]  # valid steps come first, so t + 1 valid implies t valid
    assert both.sum() > 1000
    dv = v[:, 1:] - v[:, :-1] - dt * a[:, :-1]  # v_{t+1} = v_t + dt a_t
    dp = p[:, 1:] - p[:, :-1] - dt * v[:, 1:]  # p_{t+1} = p_t + dt v_{t+1} (semi-implicit Euler)
    assert np.abs(dv[both]).max() < 1e-5
    assert np.abs(dp[both]).max() < 1e-5
    # the explicit-Euler update p_{t+1} = p_t + dt v_t would not fit
    assert np.abs((p[:, 1:] - p[:, :-1] - dt * v[:, :-1])[both]).max() > 1e-3
    assert (v[:, 0] == 0).all() and np.abs(p[:, 0]).max() < 0.6  # starts at rest near the origin


@pytest.mark.parametrize("noise", [0.1, 0.02])
def test_point_mass_action_residual_has_the_stated_std(noise):
    kp, kd = 3.0, 1.5  # not the defaults, so a hard-coded gain shows
    d = point_mass(**SMALL, seed=4, kp=kp, kd=kd, action_noise=noise, min_length=50)
    g = np.asarray(d.meta["goals"])
    o, a = d.obs.astype(float), d.act.astype(float)
    resid = a - (kp * (g[d.mode] - o[..., :2]) - kd * o[..., 2:])
    r = resid[d.mask]
    assert r.shape[1] == 2
    for j in range(2):  # each component: zero mean, std = action_noise
        assert rms(r[:, j]) == pytest.approx(noise, rel=0.05)
        assert abs(r[:, j].mean()) < 0.05 * noise
    assert abs(np.corrcoef(r[:, 0], r[:, 1])[0, 1]) < 0.05  # isotropic noise


def test_point_mass_goals_are_on_the_circle_and_reached():
    d = point_mass(num_trajectories=16, horizon=200, num_modes=4, seed=0, goal_radius=2.0)
    g = np.asarray(d.meta["goals"])
    assert g.shape == (4, 2)
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 2.0)
    dist = np.linalg.norm(g[:, None] - g[None], axis=-1)[~np.eye(4, dtype=bool)]
    assert dist.min() > 2.5
    # at the end of each long enough mode run the mass is near that run's goal
    p = d.obs[..., :2].astype(float)
    err = np.linalg.norm(p - g[d.mode], axis=-1)
    late = np.zeros_like(d.mask)
    for i, row in enumerate(d.mode):
        change = np.flatnonzero(np.diff(row))  # last step of each completed run
        late[i, change] = True
    assert np.median(err[late]) < 0.3 * dist.min()


# ------------------------------------------------------------------ hidden_stage


@pytest.mark.parametrize("gap,noise", [(1.0, 0.5), (2.0, 0.3)])
def test_hidden_stage_command_depends_on_the_stage_only(gap, noise):
    d = hidden_stage(**SMALL, seed=5, stage_gap=gap, stage_noise=noise, min_length=60)
    z = d.act[..., 2].astype(float)
    for k in range(3):
        zk = z[d.mask & (d.mode == k)]
        assert len(zk) > 500
        assert zk.mean() == pytest.approx(gap * k, abs=0.1 * noise)  # mean stage_gap * m_t
        assert zk.std() == pytest.approx(noise, rel=0.06)  # std stage_noise
    # the steering part u does not depend on the stage
    u = d.act[..., :2].astype(float)
    means = np.array([u[d.mask & (d.mode == k)].mean(0) for k in range(3)])
    assert np.abs(means - means.mean(0)).max() < 0.15 * u[d.mask].std(0).min()


def test_hidden_stage_command_does_not_move_the_mass():
    dt = 0.1
    d = hidden_stage(**SMALL, seed=6, dt=dt, min_length=30)
    o, u = d.obs.astype(float), d.act[..., :2].astype(float)
    p, v = o[..., :2], o[..., 2:4]
    both = d.mask[:, 1:]
    assert np.abs((v[:, 1:] - v[:, :-1] - dt * u[:, :-1])[both]).max() < 1e-5
    assert np.abs((p[:, 1:] - p[:, :-1] - dt * v[:, 1:])[both]).max() < 1e-5


def test_hidden_stage_steering_is_markov_in_the_observation():
    """The wander point is observed: u is kp (w - p) - kd v plus the action noise exactly, so the
    stage is the only hidden variable (a hidden w would be a louder one EM explains first)."""
    d = hidden_stage(**SMALL, seed=6, min_length=30)
    o, u = d.obs.astype(float), d.act[..., :2].astype(float)
    prm = d.meta["params"]
    resid = (u - (prm["kp"] * (o[..., 4:6] - o[..., :2]) - prm["kd"] * o[..., 2:4]))[d.mask]
    assert rms(resid) == pytest.approx(prm["action_noise"], rel=0.05)
    assert d.meta["observation"].startswith("(p_t, v_t, w_t)")


def test_hidden_stage_state_is_independent_of_the_stage_unlike_point_mass():
    """Per-stage means of the (standardised) state: equal for hidden_stage, far apart for
    point_mass, whose mass moves towards the active goal."""
    spread = {}
    for name, gen in NEW.items():
        d = gen(num_trajectories=96, horizon=120, seed=7)
        o = d.obs.astype(float)
        means = np.array([o[d.mask & (d.mode == k)].mean(0) for k in range(3)])
        spread[name] = (np.abs(means - means.mean(0)).max(0) / o[d.mask].std(0)).max()
    assert spread["hidden_stage"] < 0.3, spread
    assert spread["point_mass"] > 0.6, spread


def test_mode_observability_from_the_state_alone():
    kw = dict(num_trajectories=64, horizon=100, seed=0)  # same shapes: the classifier compiles once
    hs = mode_observability(hidden_stage(**kw), steps=200)
    pm = mode_observability(point_mass(**kw), steps=200)
    assert hs["accuracy"] < hs["majority"] + 0.1, hs  # no state tells the stage
    assert pm["accuracy"] > pm["majority"] + 0.3, pm  # the motion gives the goal away


# ------------------------------------------------------------------ oracle_log_emit


@pytest.mark.parametrize("name", sorted(GENERATORS))
def test_oracle_shape_and_normalisation(name):
    d = GENERATORS[name](num_trajectories=24, horizon=80, num_modes=4, seed=1, min_length=30)
    le = oracle_log_emit(d)
    assert le.shape == (24, 80, 4)
    assert np.isfinite(le[d.mask]).all()
    # At the true mode a_t's noise is Gaussian with the stated std, so the average log density
    # is the Gaussian's negative entropy, -dim/2 (1 + log 2 pi sigma^2).
    prm = d.meta["params"]
    dim, sigma = {"switching_linear": (2, prm["action_noise"]), "point_mass": (2, prm["action_noise"]),
                  "hidden_stage": (1, prm.get("stage_noise"))}[name]
    at_true = np.take_along_axis(le, d.mode[..., None], -1)[..., 0][d.mask]
    expected = -0.5 * dim * (1 + np.log(2 * np.pi * sigma**2))
    assert at_true.mean() == pytest.approx(expected, abs=0.05 * dim)


@pytest.mark.parametrize("name", ["switching_linear", "point_mass"])
def test_oracle_argmax_recovers_the_mode_at_low_noise(name):
    d = GENERATORS[name](num_trajectories=16, horizon=100, seed=2, action_noise=0.05, min_length=50)
    le = oracle_log_emit(d)
    assert valid_accuracy(le.argmax(-1), d) >= 0.95
    # on a held-out subset too (meta travels with it), as the benchmark calls it
    sub = d.subset(np.arange(0, 16, 3))
    np.testing.assert_allclose(oracle_log_emit(sub), le[::3], rtol=1e-6, atol=1e-6)


def test_hidden_stage_needs_persistence_single_step_fails_viterbi_succeeds():
    d = hidden_stage(num_trajectories=32, horizon=120, seed=0)
    assert d.meta["params"]["stage_noise"] == d.meta["params"]["stage_gap"] / 2  # the default
    le = oracle_log_emit(d)
    single = valid_accuracy(le.argmax(-1), d)
    assert single < 0.9, single  # neighbouring stages overlap (about 0.79 expected)
    path = sticky_viterbi(d, le)
    assert option_recovery(path, d.mode, d.mask)["accuracy"] >= 0.9
    assert valid_accuracy(path, d) >= 0.9  # no relabelling needed: the oracle knows the stages
    assert (path[~d.mask] == -1).all()


def test_oracle_survives_a_save_and_load(tmp_path):
    d = point_mass(num_trajectories=6, horizon=40, seed=3)
    d.save(tmp_path / "pm.npz")
    back = Demonstrations.load(tmp_path / "pm.npz")
    np.testing.assert_allclose(oracle_log_emit(back), oracle_log_emit(d), rtol=1e-6)


def test_oracle_rejects_an_unknown_generator():
    d = point_mass(num_trajectories=2, horizon=10, seed=0)
    other = Demonstrations(d.obs, d.act, d.mask, d.mode, d.reward,
                           meta={**d.meta, "generator": "somewhere.else.mystery"})
    with pytest.raises(ValueError, match="mystery"):
        oracle_log_emit(other)


# ------------------------------------------------------------------ bad inputs


@pytest.mark.parametrize("name", sorted(NEW))
@pytest.mark.parametrize("kwargs,word", [
    (dict(num_modes=0), "num_modes"),
    (dict(num_trajectories=0), "num_trajectories"),
    (dict(min_duration=0), "min_duration"),
    (dict(min_duration=5, max_duration=4), "min_duration"),
    (dict(min_length=21), "min_length"),
    (dict(min_length=0), "min_length"),
])
def test_bad_parameters_raise_a_useful_value_error(name, kwargs, word):
    with pytest.raises(ValueError, match=word):
        NEW[name](**{"num_trajectories": 2, "horizon": 20, **kwargs})


# ------------------------------------------------------------------ GENERATORS and meta


def test_generators_registry():
    assert set(GENERATORS) == {"switching_linear", "point_mass", "hidden_stage"}
    assert GENERATORS["switching_linear"] is switching_linear
    assert GENERATORS["point_mass"] is point_mass and GENERATORS["hidden_stage"] is hidden_stage
    assert synthetic.GENERATORS is GENERATORS


@pytest.mark.parametrize("name", sorted(GENERATORS))
def test_meta_reproduces_the_dataset(name):
    gen = GENERATORS[name]
    # not the defaults, so that a parameter missing from meta['params'] shows
    d = gen(num_trajectories=6, horizon=50, num_modes=2, seed=11, min_duration=5, max_duration=9, min_length=25)
    meta = d.meta
    assert meta["generator"] == f"spffo_jax.data.synthetic.{name}" and meta["seed"] == 11
    prm = meta["params"]
    # every keyword of the generator but the seed is recorded
    assert set(prm) == set(inspect.signature(gen).parameters) - {"seed"}
    assert prm["num_modes"] == 2 and prm["min_length"] == 25 and prm["max_duration"] == 9
    prm = json.loads(json.dumps(prm))  # as stored in a file
    again = GENERATORS[meta["generator"].rsplit(".", 1)[-1]](seed=meta["seed"], **prm)
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(again, f), getattr(d, f))
    assert again.meta == meta


# ------------------------------------------------------------------ option recovery by SPFFO


def test_spffo_recovers_point_mass_goals():
    """A tiny fit on 2-mode point_mass recovers the hidden goal on held-out demos (5 instances
    at 100 epochs all gave >= 0.995 when this was written)."""
    from spffo_jax import spffo

    ds = point_mass(num_trajectories=20, horizon=60, num_modes=2, seed=0, min_duration=10, max_duration=25)
    cfg = spffo.Config(restarts=1, num_options=2, hidden_sizes=(32, 32), batch_size=16, max_epochs=100, eval_every=50,
                       patience=None, learning_rate=3e-3)
    result = spffo.fit(ds, cfg, seeds=[0], progress=False)
    test = ds.subset(result.test_indices)
    rec = option_recovery(np.asarray(spffo.segment(result, test, 0)), test.mode, test.mask)
    assert rec["accuracy"] >= 0.9, rec
