"""Specification of spffo_jax.data.synthetic: the switching linear system and its CLI."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from spffo_jax.data import Demonstrations
from spffo_jax.data.synthetic import goals, main, markov_control, switching_linear
from spffo_jax.evaluation.metrics import option_recovery

REPO = Path(__file__).resolve().parents[1]
SMALL = dict(num_trajectories=48, horizon=120)


@pytest.fixture(scope="module")
def demos():
    return switching_linear(**SMALL, seed=0)


@pytest.fixture(scope="module")
def padded():
    return switching_linear(**SMALL, seed=1, min_length=40)


def segments(mode_row):
    """(mode, duration) runs of a 1-D mode sequence."""
    change = np.flatnonzero(np.diff(mode_row)) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [len(mode_row)]])
    return [(int(mode_row[s]), int(e - s)) for s, e in zip(starts, ends)]


def residual_variance(x, y):
    """Mean squared residual of the least-squares fit y ~ [x, 1]."""
    x = np.concatenate([x, np.ones((len(x), 1))], axis=1)
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    return float(((y - x @ coef) ** 2).mean())


def rms(x):
    """Root mean square; not std, so that a bias shows."""
    return float(np.sqrt((x**2).mean()))


def test_reproducible_with_seed(demos):
    again = switching_linear(**SMALL, seed=0)
    for name in ("obs", "act", "mask", "mode", "reward"):
        np.testing.assert_array_equal(getattr(again, name), getattr(demos, name))
    assert again.meta == demos.meta
    assert not np.array_equal(switching_linear(**SMALL, seed=1).obs, demos.obs)


def test_shapes_dtypes_and_meta(demos):
    n, t = SMALL["num_trajectories"], SMALL["horizon"]
    assert demos.obs.shape == (n, t, 2) and demos.act.shape == (n, t, 2)
    assert demos.mask.shape == demos.mode.shape == demos.reward.shape == (n, t)
    assert demos.obs.dtype == np.float32 and demos.mode.dtype == np.int32 and demos.mask.dtype == bool
    assert demos.mask.all()  # no min_length: every trajectory is full
    assert set(np.unique(demos.mode)) == {0, 1, 2, 3}
    m = demos.meta
    assert m["generator"] == "spffo_jax.data.synthetic.switching_linear" and m["seed"] == 0
    assert m["params"]["num_modes"] == 4 and m["params"]["max_duration"] == 30
    assert m["markov"] is False and len(m["goals"]) == 4
    returns = demos.reward.sum(axis=1)
    assert m["expert_return_mean"] == pytest.approx(returns.mean(), rel=1e-4)
    assert m["expert_return_std"] == pytest.approx(returns.std(), rel=1e-3)
    demos.validate()


def test_variable_lengths_are_padded_with_zeros(padded):
    lengths = padded.lengths
    assert lengths.min() >= 40 and lengths.max() <= SMALL["horizon"]
    assert len(np.unique(lengths)) > 10  # lengths actually vary
    pad = ~padded.mask
    assert pad.any()
    assert (padded.obs[pad] == 0).all() and (padded.act[pad] == 0).all()
    assert (padded.reward[pad] == 0).all() and (padded.mode[pad] == 0).all()
    assert padded.mask[np.arange(len(lengths)), lengths - 1].all()  # prefix of the right length


def test_mode_durations_within_bounds_and_switches_to_another_mode():
    d = switching_linear(num_trajectories=64, horizon=200, seed=2, min_duration=10, max_duration=30)
    durations, transitions = [], np.zeros((4, 4), int)
    for row in d.mode:
        segs = segments(row)
        durations += [dur for _, dur in segs[:-1]]  # the last run is cut by the horizon
        assert segs[-1][1] <= 30
        for (a, _), (b, _) in zip(segs[:-1], segs[1:]):
            transitions[a, b] += 1
    assert min(durations) == 10 and max(durations) == 30  # inclusive bounds, both reached
    assert np.trace(transitions) == 0  # never "switches" to the same mode
    off = transitions[~np.eye(4, dtype=bool)]
    assert off.min() > 0.5 * off.mean()  # next mode roughly uniform over the others


def test_actions_and_dynamics_follow_the_stated_laws(demos):
    g = np.array(demos.meta["goals"])
    s, a = demos.obs.astype(float), demos.act.astype(float)
    action_residual = a - 1.5 * (g[demos.mode] - s)
    assert rms(action_residual) == pytest.approx(0.1, rel=0.05)
    dyn_residual = s[:, 1:] - s[:, :-1] - 0.1 * a[:, :-1]
    assert rms(dyn_residual) == pytest.approx(0.01, rel=0.1)
    assert np.abs(s[:, 0]).max() < 0.6  # starts near the origin


def test_goals_are_on_the_sphere_and_well_separated():
    rng = np.random.default_rng(0)
    for m, d in [(4, 2), (6, 2), (3, 1), (4, 3), (8, 3), (5, 5)]:
        g = goals(m, d, 1.5, rng)
        assert g.shape == (m, d)
        dist = np.linalg.norm(g[:, None] - g[None], axis=-1)[~np.eye(m, dtype=bool)]
        assert dist.min() > 0.9, (m, d)  # vs action noise 0.1 / gain 1.5
        if d > 1:
            np.testing.assert_allclose(np.linalg.norm(g, axis=1), 1.5)


def test_demonstrations_are_not_markov_in_the_observation(demos):
    s = demos.obs.reshape(-1, 2).astype(float)
    a = demos.act.reshape(-1, 2).astype(float)
    onehot = np.eye(4)[demos.mode.ravel()]
    without_mode = residual_variance(s, a)
    with_mode = residual_variance(np.concatenate([s, onehot[:, 1:]], axis=1), a)
    assert with_mode == pytest.approx(0.01, rel=0.1)  # the action noise: the mode explains the rest
    assert without_mode > 50 * with_mode


def test_the_mode_is_recoverable_from_state_and_action(demos):
    # The identifiability the generator promises: the nearest feedback law already
    # recovers the mode step by step, so an option model has a clear target.
    g = np.array(demos.meta["goals"])
    s, a = demos.obs.astype(float), demos.act.astype(float)
    err = np.linalg.norm(a[:, :, None] - 1.5 * (g[None, None] - s[:, :, None]), axis=-1)
    r = option_recovery(err.argmin(-1), demos.mode, demos.mask)
    assert r["accuracy"] > 0.99


def test_markov_control_is_markov():
    d = markov_control(**SMALL, seed=0)
    assert (d.mode == 0).all() and d.meta["markov"] is True and d.meta["task"] == "markov_control"
    s = d.obs.reshape(-1, 2).astype(float)
    a = d.act.reshape(-1, 2).astype(float)
    assert residual_variance(s, a) == pytest.approx(0.01, rel=0.1)


def test_other_dimensions_and_mode_counts():
    d = switching_linear(num_trajectories=4, horizon=30, num_modes=6, obs_dim=3, seed=0)
    assert d.obs.shape == (4, 30, 3) and d.act.shape == (4, 30, 3)
    assert d.mode.max() < 6


@pytest.mark.parametrize(
    "kwargs", [dict(min_duration=0), dict(min_duration=5, max_duration=4), dict(min_length=500), dict(num_modes=0)]
)
def test_bad_parameters(kwargs):
    with pytest.raises(ValueError):
        switching_linear(num_trajectories=2, horizon=20, **kwargs)


def test_cli_writes_a_loadable_file(tmp_path):
    out = tmp_path / "data" / "synthetic" / "switching.npz"
    cmd = [sys.executable, "-m", "spffo_jax.data.synthetic", "--out", str(out), "--num-trajectories", "8", "--horizon", "30"]
    proc = subprocess.run(cmd + ["--seed", "3"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    d = Demonstrations.load(out)
    expected = switching_linear(num_trajectories=8, horizon=30, seed=3)
    np.testing.assert_array_equal(d.obs, expected.obs)
    assert d.meta == expected.meta


def test_cli_defaults_are_the_make_train_problem(tmp_path):
    out = tmp_path / "switching.npz"
    assert main(["--out", str(out)]) == 0
    d = Demonstrations.load(out)
    assert (d.num_trajectories, d.horizon, d.obs_dim) == (256, 200, 2)
    assert d.meta["params"]["num_modes"] == 4 and d.meta["seed"] == 0


def test_cli_markov_flag_and_bad_arguments(tmp_path, capsys):
    out = tmp_path / "markov.npz"
    assert main(["--out", str(out), "--markov", "--num-trajectories", "4", "--horizon", "20"]) == 0
    assert Demonstrations.load(out).meta["markov"] is True
    with pytest.raises(SystemExit) as exit_info:
        main(["--out", str(tmp_path / "x.npz"), "--min-duration", "0"])
    assert exit_info.value.code == 2
    assert "min_duration" in capsys.readouterr().err
    assert not (tmp_path / "x.npz").exists()
