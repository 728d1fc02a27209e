"""Bad input to the `spffo` commands: one `error:` line on stderr, exit code 2, and nothing
written (no run directory, no config.json), before any fit starts."""

import numpy as np
import pytest

import envs
from spffo_jax import cli
from spffo_jax.data import Demonstrations, synthetic

TRAIN = ["--hidden", "8", "--batch-size", "4", "--max-epochs", "2", "--eval-every", "2", "--no-progress",
         "--restarts", "1"]
TASK = "patrol"
EXPERIMENT = ["--task", TASK, "--max-epochs", "2", "--eval-every", "2", "--eval-episodes", "1", "--no-progress",
              "--restarts", "1"]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Demos for `spffo train` (6 of 4 steps: 16 valid training steps; 3 of 20 steps: one
    training demo) and for `spffo experiment` on patrol (6 of 24 steps, the env's sizes)."""
    root = tmp_path_factory.mktemp("data")
    synthetic.switching_linear(num_trajectories=6, horizon=4, num_modes=2, seed=0).save(root / "short.npz")
    synthetic.switching_linear(num_trajectories=3, horizon=20, num_modes=2, seed=0).save(root / "three.npz")
    env = envs.make(TASK)
    rng = np.random.default_rng(0)
    obs = rng.standard_normal((6, 24, env.observation_size)).astype(np.float32)
    act = np.clip(0.3 * rng.standard_normal((6, 24, env.action_size)), -1, 1).astype(np.float32)
    Demonstrations.create(obs, act, meta={"task": TASK}).save(root / f"{TASK}.npz")
    return root


def _refused(capsys, argv, out, says):
    code = cli.main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2, (code, err)
    assert len(err) == 1 and err[0].startswith("error: ") and says in err[0], err
    assert not out.exists(), sorted(p.name for p in out.iterdir())


@pytest.mark.parametrize("data,extra,says", [
    ("short.npz", ["--seeds", "0", "0"], "seeds must be distinct"),
    ("short.npz", ["--checkpoint-every", "0"], "checkpoint_every=0"),
    ("short.npz", ["--options", "17"], "17 options, more than the 16 valid steps"),
    ("three.npz", ["--init", "decision_points", "--options", "2"], "decision_points needs at least 2 training demos"),
])
def test_train_refuses_before_writing(files, tmp_path, capsys, data, extra, says):
    out = tmp_path / "run"
    _refused(capsys, ["train", "--data", str(files / data), "--out", str(out), *TRAIN, *extra], out, says)


@pytest.mark.parametrize("extra,says", [
    (["--seeds", "0", "0"], "seeds must be distinct"),
    (["--method", "bc", "--max-epochs", "-1"], "max_epochs=-1"),
    (["--method", "bc", "--patience", "-5"], "patience=-5"),
    (["--method", "pffo", "--options", "0"], "num_options=0"),
    (["--options", "97", "--no-usage-constraint"], "97 options, more than the 96 valid steps"),
    (["--episode-length", "-1"], "--episode-length must be"),
    (["--episode-length", "0"], "--episode-length must be"),
])
def test_experiment_refuses_before_writing(files, tmp_path, capsys, extra, says):
    out = tmp_path / "run"
    argv = ["experiment", *EXPERIMENT, "--data", str(files / f"{TASK}.npz"), "--out", str(out), *extra]
    if "--max-epochs" in extra:  # the case's budget, not the common one
        i = argv.index("--max-epochs")
        del argv[i:i + 2]
    _refused(capsys, argv, out, says)


@pytest.mark.parametrize("extra,says", [
    (["--task", TASK, "--methods", "spffo,nosuch"], "unknown method 'nosuch'"),
    (["--all", "--data-dir", "/nope"], "/nope"),
    (["--methods", "spffo"], "give --task"),
])
def test_sweep_refuses_before_writing(tmp_path, capsys, extra, says):
    runs = tmp_path / "runs"
    _refused(capsys, ["sweep", "--seeds", "1", "--runs", str(runs), *extra], runs, says)


def test_sweep_all_without_any_demos_is_an_error(tmp_path, capsys):
    empty = tmp_path / "demos"
    empty.mkdir()
    runs = tmp_path / "runs"
    _refused(capsys, ["sweep", "--all", "--seeds", "1", "--runs", str(runs), "--data-dir", str(empty)], runs,
             f"no <task>.npz demos in {empty}")


def test_table_names_a_corrupt_summary(tmp_path, capsys):
    run = tmp_path / "runs" / TASK / "spffo" / "r1"
    run.mkdir(parents=True)
    (run / "summary.json").write_text('{"task": "patrol", "return_det')
    out = tmp_path / "results"
    _refused(capsys, ["table", "--runs", str(tmp_path / "runs"), "--out", str(out)], out, str(run / "summary.json"))


def test_table_names_a_missing_runs_directory(tmp_path, capsys):
    out = tmp_path / "results"
    _refused(capsys, ["table", "--runs", str(tmp_path / "nope"), "--out", str(out)], out, str(tmp_path / "nope"))
