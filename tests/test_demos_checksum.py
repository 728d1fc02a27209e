"""Dataset checksums: what they see, a CPU regeneration against the card, and a changed one said."""

import json
from pathlib import Path

import numpy as np

from experiments import make_demos
from spffo_jax import data as D

REPO = Path(__file__).resolve().parents[1]


def test_checksum_sees_the_arrays_not_the_meta():
    rng = np.random.default_rng(0)
    obs, act = rng.normal(size=(3, 5, 2)).astype(np.float32), rng.normal(size=(3, 5, 1)).astype(np.float32)
    ds = D.Demonstrations.create(obs.copy(), act.copy(), meta={"task": "a"})
    assert ds.checksum() == D.Demonstrations.create(obs.copy(), act.copy(), meta={"task": "b"}).checksum()
    obs[0, 0, 0] = np.nextafter(obs[0, 0, 0], np.float32(np.inf))  # one ulp
    assert ds.checksum() != D.Demonstrations.create(obs, act).checksum()
    assert ds.checksum() != D.Demonstrations.create(obs.astype(np.float16), act).checksum()  # dtype counts


def test_cue_demos_regenerate_to_the_cards_cpu_checksum():
    """`make demos` is deterministic on the CPU: cue's demos, made again from the card's seed and
    settings, have the checksum the card recorded for the CPU (and the shipped file's). In a module
    of its own: conftest compiles test_demos without XLA's optimisations, which rounds differently."""
    card = json.loads((REPO / "data" / "demos" / "cue.json").read_text())
    traj = make_demos.staged_trajectories("cue", card["N"], card["T"], card["seed"], False, card["dart_noise"])
    fresh = make_demos.to_dataset(traj, {})
    assert fresh.checksum() == card["demos"]["regenerated"]["cpu"]["checksum"] == card["demos"]["checksum"]


def test_a_changed_regeneration_is_said(capsys):
    from experiments import demos_report

    ds = D.Demonstrations.create(np.zeros((2, 3, 1), np.float32), np.zeros((2, 3, 1), np.float32))
    entry = {}
    demos_report.record_checksum(entry, ds, {"regenerated": {"gpu": {"checksum": "g"},
                                                             demos_report.backend(): {"checksum": "old"}}}, "x")
    assert "warning: x regenerated" in capsys.readouterr().out
    assert entry["checksum"] == ds.checksum() == entry["regenerated"][demos_report.backend()]["checksum"]
    assert entry["regenerated"]["gpu"] == {"checksum": "g"}  # the other backend's is kept
