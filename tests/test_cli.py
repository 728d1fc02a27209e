"""The `spffo` command and `make help`: help that shows defaults and choices, errors that say
what to do, datasets from other tools on the command line, TensorBoard logs, quiet imports."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from spffo_jax import cli
from spffo_jax.data import synthetic
from spffo_jax.training import train

REPO = Path(__file__).resolve().parents[1]
TINY = ["--options", "2", "--hidden", "8", "--batch-size", "8", "--max-epochs", "4", "--eval-every", "2",
        "--no-progress", "--restarts", "1"]


def test_spffo_lists_its_commands_and_refuses_unknown_ones(capsys):
    assert cli.main([]) == 2 and "train" in capsys.readouterr().out
    assert cli.main(["--help"]) == 0
    assert cli.main(["nosuch"]) == 2 and "unknown command 'nosuch'" in capsys.readouterr().err


def test_help_shows_every_default_and_the_choices(capsys):
    assert cli.main(["experiment", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    assert "biped" in text and "halfcheetah" in text and "patrol" in text  # the task choices
    assert "[default: spffo]" in text and "[default: 1000]" in text and "--no-progress" in text
    assert cli.main(["train", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "[default: 0.0003]" in text and "[default: 3000]" in text and "minari:<id>" in text
    assert "sequential" in text  # --inference's choices


def test_sweep_plans_its_runs(capsys):
    """`spffo sweep` imports and plans (its Args once named the methods module by a field's name)."""
    assert cli.main(["sweep", "--task", "ant", "--methods", "spffo,bc", "--seeds", "2", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "[1/2] SPFFO on ant -> runs/ant/spffo/sweep-2seeds (dry run)" in out and "[2/2] BC on ant" in out


def test_make_help_is_the_default_goal():
    out = subprocess.run(["make", "-s"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0
    for target in ("install", "test", "test-all", "train", "sweep", "table", "bench-recovery"):
        assert f"  {target} " in out.stdout, target


def test_a_file_that_is_not_a_dataset_gets_one_line_and_no_pickle_advice(tmp_path, capsys):
    out = tmp_path / "o"
    assert train.main(["--data", "/etc/passwd", "--out", str(out)] + TINY) == 2
    err = capsys.readouterr().err
    assert "not a spffo-jax dataset" in err and "pickle" not in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_train_reads_hdf5_and_writes_tensorboard(tmp_path, capsys):
    ds = synthetic.switching_linear(num_trajectories=8, horizon=20, num_modes=2, seed=0)
    path = tmp_path / "demos.hdf5"
    ds.to_hdf5(path)
    out = tmp_path / "run"
    assert train.main(["--data", f"{path}?mode=mode", "--out", str(out), "--tensorboard"] + TINY) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["option_accuracy"] is not None  # the mode came through the HDF5 file
    events = list((out / "tensorboard").glob("events.out.tfevents.*"))
    assert events and b"train/loss" in events[0].read_bytes() and b"multiplier/option_usage" in events[0].read_bytes()
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert "held-out log-lik/step" in line and "option accuracy" in line


def test_train_reads_a_local_minari_dataset_without_a_mode(tmp_path, monkeypatch, capsys):
    pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    ds = synthetic.switching_linear(num_trajectories=8, horizon=20, num_modes=2, seed=0)
    plain = ds.__class__.create(ds.obs, ds.act, ds.mask, meta={"task": "none"})  # no hidden mode
    plain.to_minari("toy/plain-v0", author="tests", author_email="tests@example.org", code_permalink="n/a")
    out = tmp_path / "run"
    assert train.main(["--data", "minari:toy/plain-v0", "--out", str(out)] + TINY) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["option_accuracy"] is None and not (out / "options.png").exists()  # nothing to recover
    assert "option accuracy" not in capsys.readouterr().out.strip().splitlines()[-1]
    assert json.loads((out / "config.json").read_text())["data"] == "minari:toy/plain-v0"


def test_importing_the_envs_prints_no_warp_or_brax_notice_but_other_warnings_pass():
    code = ("import warnings; import envs; env = envs.make('swimmer'); "
            "warnings.warn('something else', UserWarning)")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300,
                         env={**os.environ, "PYTHONWARNINGS": "default"})
    assert out.returncode == 0, out.stderr[-2000:]
    assert "warp" not in out.stdout and "warp" not in out.stderr
    assert "not actively being maintained" not in out.stderr
    assert "something else" in out.stderr  # the filter is narrow


def test_mjx_commands_pin_to_one_core_where_jaxlib_lapack_can_deadlock(monkeypatch):
    """jaxlib < 0.11 on 2 usable cores: experiment, sweep and demos run on one core (their MJX
    Cholesky batches can deadlock XLA's 2-thread pool there); other commands, jaxlib 0.11, more
    cores or SPFFO_LAPACK_PIN=0 leave the affinity alone."""
    import importlib.metadata

    pinned = []
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    monkeypatch.setattr(os, "sched_setaffinity", lambda pid, cores: pinned.append(set(cores)), raising=False)
    from jax._src import xla_bridge

    monkeypatch.setattr(importlib.metadata, "version", lambda name: "0.10.2")
    monkeypatch.delenv("SPFFO_LAPACK_PIN", raising=False)
    monkeypatch.setattr(xla_bridge, "backends_are_initialized", lambda: False)  # as in a fresh `spffo` process
    said = []
    for command in cli.MJX_COMMANDS:
        assert cli.pin_if_lapack_can_deadlock(command, log=said.append)
    assert pinned == [{1}] * len(cli.MJX_COMMANDS) and "SPFFO_LAPACK_PIN=0" in said[0]
    assert not cli.pin_if_lapack_can_deadlock("train") and not cli.pin_if_lapack_can_deadlock("table")
    monkeypatch.setenv("SPFFO_LAPACK_PIN", "0")
    assert not cli.pin_if_lapack_can_deadlock("sweep")
    monkeypatch.delenv("SPFFO_LAPACK_PIN")
    monkeypatch.setattr(importlib.metadata, "version", lambda name: "0.11.2")
    assert not cli.pin_if_lapack_can_deadlock("sweep")
    monkeypatch.setattr(importlib.metadata, "version", lambda name: "0.10.2")
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3}, raising=False)
    assert not cli.pin_if_lapack_can_deadlock("sweep")
    assert pinned == [{1}] * len(cli.MJX_COMMANDS)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    monkeypatch.setattr(xla_bridge, "backends_are_initialized", lambda: True)  # JAX already running here
    assert not cli.pin_if_lapack_can_deadlock("sweep") and pinned == [{1}] * len(cli.MJX_COMMANDS)
