"""spffo.load_model: a run that `spffo train` wrote, read back, acts as the fit that wrote it."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from spffo_jax import spffo
from spffo_jax.data import synthetic
from spffo_jax.training import train


@pytest.fixture(scope="module")
def saved_run(tmp_path_factory):
    """A tiny two-seed run written by the training CLI, and the FitResult its fit returned."""
    root = tmp_path_factory.mktemp("saved")
    data = root / "demos.npz"
    synthetic.switching_linear(num_trajectories=12, horizon=20, num_modes=2, seed=0).save(data)
    fitted = []
    real_fit = spffo.fit

    def keep(*args, **kwargs):
        fitted.append(real_fit(*args, **kwargs))
        return fitted[-1]

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(spffo, "fit", keep)  # train.main calls spffo.fit: keep what it returns
        code = train.main(["--data", str(data), "--out", str(root / "run"), "--seeds", "0", "1", "--options", "2",
                           "--hidden", "8", "--batch-size", "8", "--eval-every", "5", "--max-epochs", "5",
                           "--restarts", "1", "--no-progress"])
    assert code == 0
    return root / "run", fitted[0], data


def _actions(result, index, obs, sample_option):
    params, init_carry, act = spffo.make_policy(result, index=index, sample_option=sample_option)
    step = jax.jit(act)
    carry, out = init_carry(), []
    for t, key in enumerate(jax.random.split(jax.random.key(3), obs.shape[0])):
        action, carry = step(params, carry, obs[t], key)
        out.append(np.asarray(action))
    return np.stack(out)


@pytest.mark.parametrize("where", ["dir", "file"])
def test_load_model_acts_as_the_fit(saved_run, where):
    run_dir, fitted, data = saved_run
    model = spffo.load_model(run_dir if where == "dir" else run_dir / "model.msgpack")
    assert model.seeds == fitted.seeds == (0, 1)
    # train_window: the run's config.json keeps "auto" as asked, the fit names the pieces it cut
    assert model.cfg.train_window == "auto" and fitted.cfg.train_window != "auto"
    assert dataclasses.replace(model.cfg, train_window=None) == dataclasses.replace(fitted.cfg, train_window=None)
    assert (model.obs_dim, model.act_dim) == (fitted.obs_dim, fitted.act_dim)
    np.testing.assert_array_equal(model.test_indices, fitted.test_indices)
    obs = np.asarray(spffo.Demonstrations.load(data).obs[0])
    for index in (0, 1):
        for sample_option in (False, True):
            np.testing.assert_array_equal(_actions(model, index, obs, sample_option),
                                          _actions(fitted, index, obs, sample_option))
    test = spffo.Demonstrations.load(data).subset(model.test_indices)
    np.testing.assert_array_equal(spffo.segment(model, test, 1), spffo.segment(fitted, test, 1))
    np.testing.assert_allclose(spffo.posterior(model, test, 1), spffo.posterior(fitted, test, 1), rtol=0, atol=0)


def test_load_model_says_what_is_wrong(saved_run, tmp_path):
    with pytest.raises(FileNotFoundError, match="config.json"):
        spffo.load_model(tmp_path)
    other = tmp_path / "bc"
    other.mkdir()
    (other / "config.json").write_text(json.dumps({"method": "bc", "config": {}}))
    (other / "model.msgpack").write_bytes(b"")
    with pytest.raises(ValueError, match="'bc' run"):
        spffo.load_model(other)
    with pytest.raises(ValueError, match="model.msgpack"):
        spffo.load_model(saved_run[0] / "config.json")
