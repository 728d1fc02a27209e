"""The training CLI: outputs, bad input, and resume after a kill."""

import json
import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest
from flax import serialization

from spffo_jax.data import synthetic

CLI = [sys.executable, "-m", "spffo_jax.training.train"]
COMMON = ["--options", "3", "--hidden", "16", "--batch-size", "8", "--eval-every", "5", "--no-progress", "--restarts", "1"]


@pytest.fixture(scope="module")
def data_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "demo.npz"
    synthetic.switching_linear(num_trajectories=20, horizon=40, num_modes=3, seed=0).save(path)
    return str(path)


def run(args, **kw):
    return subprocess.run(CLI + args, capture_output=True, text=True, timeout=600, **kw)


def load_params(out_dir):
    with open(os.path.join(out_dir, "model.msgpack"), "rb") as f:
        return serialization.msgpack_restore(f.read())


def test_resume_after_kill_reaches_the_same_parameters(data_file, tmp_path):
    full, killed = str(tmp_path / "full"), str(tmp_path / "killed")
    args = ["--data", data_file, "--seeds", "0", "1", "--max-epochs", "60"] + COMMON
    assert run(args + ["--out", full]).returncode == 0

    proc = subprocess.Popen(CLI + args + ["--out", killed], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckpt_dir = os.path.join(killed, "checkpoints")
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        steps = [int(d) for d in os.listdir(ckpt_dir) if d.isdigit()] if os.path.isdir(ckpt_dir) else []
        if steps and max(steps) >= 10:
            proc.send_signal(signal.SIGKILL)
            break
        time.sleep(0.05)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    assert not os.path.exists(os.path.join(killed, "summary.json"))

    resumed = run(args + ["--out", killed, "--resume"])
    assert resumed.returncode == 0, resumed.stderr
    resumed_from = json.load(open(os.path.join(killed, "summary.json")))["resumed_from_epoch"]
    assert resumed_from >= 10, resumed_from  # it continued rather than starting again
    a, b = load_params(full), load_params(killed)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # The metrics log holds every epoch once, as an uninterrupted run's does.
    rows = [json.loads(line) for line in open(os.path.join(killed, "metrics.jsonl"))]
    assert sorted((r["epoch"], r["seed"]) for r in rows) == [(e, s) for e in range(1, 61) for s in (0, 1)]


def test_outputs_and_summary(data_file, tmp_path):
    out = str(tmp_path / "run")
    res = run(["--data", data_file, "--seeds", "4", "--max-epochs", "10", "--out", out] + COMMON)
    assert res.returncode == 0, res.stderr
    for name in ("config.json", "metrics.jsonl", "model.msgpack", "summary.json", "curves.png", "options.png"):
        assert os.path.getsize(os.path.join(out, name)) > 0, name
    summary = json.load(open(os.path.join(out, "summary.json")))
    assert summary["num_options"] == 3 and summary["epochs_run"] == 10
    assert summary["seeds"] == [4] and [s["seed"] for s in summary["per_seed"]] == [4]
    assert summary["method"] == "SPFFO K=3" and summary["restarts"] == 1 and summary["commit"]
    assert 0.0 <= summary["option_accuracy"]["mean"] <= 1.0
    row = json.loads(open(os.path.join(out, "metrics.jsonl")).readline())
    for key in ("loss", "q", "log_likelihood", "usage", "multiplier/option_usage", "selection_score"):
        assert key in row, key
    # load_model gives back the fitted model: its held-out and test likelihoods are those the run reported.
    from spffo_jax import spffo
    from spffo_jax.data import Demonstrations
    from spffo_jax.training import train

    model = train.load_model(out)
    for idx, key in ((model.validation_indices, "heldout_log_likelihood_per_step"),
                     (model.test_indices, "test_log_likelihood_per_step")):
        part = Demonstrations.load(data_file).subset(idx)
        ll = float(np.sum(spffo.log_likelihood(model, part, 0)) / part.mask.sum())
        np.testing.assert_allclose(ll, summary[key]["mean"], rtol=1e-4)
    assert model.seeds == (4,) and model.cfg.num_options == 3 and model.act_dim == 2
    # experiments/option_diagnostics.py reads the same model; acting with the posterior's own
    # option is, by definition, each head's error on its own steps.
    from experiments import option_diagnostics

    (diag,) = [option_diagnostics.diagnose(model, part, 0)]  # the test demos
    assert 0.0 <= diag["filter_agreement"] <= 1.0 and diag["seed"] == 4
    np.testing.assert_allclose(diag["mse_smoothed_option"], diag["mse_on_option"], rtol=1e-9)
    assert option_diagnostics.main(["--run", str(tmp_path / "nothing")]) == 2
    # A second run into the same directory without --resume is refused.
    again = run(["--data", data_file, "--seeds", "4", "--max-epochs", "10", "--out", out] + COMMON)
    assert again.returncode == 2 and "--resume" in again.stderr


@pytest.mark.parametrize("problem", ["nan", "missing", "mask"])
def test_bad_data_exits_2_with_a_message_and_writes_nothing(tmp_path, problem):
    path = tmp_path / "bad.npz"
    ds = synthetic.switching_linear(num_trajectories=4, horizon=10, num_modes=2, seed=0)
    if problem == "nan":
        obs = ds.obs.copy()
        obs[2, 7, 1] = np.nan
        np.savez(path, obs=obs, act=ds.act, mask=ds.mask, meta_json="{}")
        expected = "obs[2, 7, 1]"
    elif problem == "mask":
        mask = ds.mask.copy()
        mask[1, 3] = False
        np.savez(path, obs=ds.obs, act=ds.act, mask=mask, meta_json="{}")
        expected = "mask[1]"
    else:
        expected = "bad.npz"
    out = tmp_path / "out"
    res = run(["--data", str(path), "--out", str(out), "--max-epochs", "2"])
    assert res.returncode == 2
    assert expected in res.stderr and "Traceback" not in res.stderr, res.stderr
    assert not out.exists()


def test_bad_settings_exit_2(data_file, tmp_path):
    res = run(["--data", data_file, "--out", str(tmp_path / "o"), "--options", "0"])
    assert res.returncode == 2 and "num_options" in res.stderr and not (tmp_path / "o").exists()


def test_init_reaches_the_config_and_a_bad_one_is_refused():
    from spffo_jax.training import train

    args = train.parse_args(["--data", "d.npz", "--out", "o", "--init", "residual_clusters"])
    assert train.config_from_args(args).init == "residual_clusters"
    assert train.config_from_args(train.parse_args(["--data", "d.npz", "--out", "o"])).init == "auto"
    from spffo_jax import cli

    with pytest.raises(cli.UsageExit) as e:
        train.parse_args(["--data", "d.npz", "--out", "o", "--init", "kmeans"])
    assert e.value.code == 2


def test_the_dwell_prior_reaches_the_config_and_a_bad_one_is_refused():
    from spffo_jax.training import train

    base = ["--data", "d.npz", "--out", "o"]
    cfg = train.config_from_args(train.parse_args(base + ["--min-dwell", "200", "--init", "piece_mixture"]))
    assert (cfg.min_dwell, cfg.init) == (200.0, "piece_mixture")
    assert train.config_from_args(train.parse_args(base)).min_dwell is None
    with pytest.raises(ValueError, match="min_dwell=0.5"):
        train.config_from_args(train.parse_args(base + ["--min-dwell", "0.5"]))


def test_the_std_floor_reaches_the_config():
    from spffo_jax import spffo
    from spffo_jax.training import train

    base = ["--data", "d.npz", "--out", "o"]
    assert train.config_from_args(train.parse_args(base + ["--min-std", "0.2"])).min_std == 0.2
    assert train.config_from_args(train.parse_args(base)).min_std == spffo.Config().min_std == 0.3  # the library's
    assert train.config_from_args(train.parse_args(base + ["--no-std-floor"])).min_std is None
    with pytest.raises(ValueError, match="min_std=0.0"):
        train.config_from_args(train.parse_args(base + ["--min-std", "0"]))
