"""Dataset checksums: a CPU regeneration against its card, and a changed regeneration said."""

import json
from pathlib import Path

import numpy as np

from experiments import demos_report, make_demos
from spffo_jax import data as D

REPO = Path(__file__).resolve().parents[1]


def test_cue_demos_regenerate_to_the_cards_cpu_checksum(tmp_path):
    """`make demos` is deterministic on the CPU: cue's demos, made again from the card's seed and
    settings, are the file whose sha256 the card recorded for the CPU (and the shipped file's,
    which Table 2's and stages.md's rows name). In a module of its own: conftest compiles
    test_demos without XLA's optimisations, which rounds differently."""
    card = json.loads((REPO / "data" / "demos" / "cue.json").read_text())
    traj = make_demos.staged_trajectories("cue", card["N"], card["T"], card["seed"], False, card["dart_noise"])
    out = tmp_path / "cue.npz"
    make_demos.to_dataset(traj, make_demos.demo_meta("cue", False, card["seed"], traj)).save(out, compress=True)
    sha = D.checksums(out)["cue.npz"]
    assert sha == card["demos"]["regenerated"]["cpu"]["checksum"] == card["demos"]["checksum"]
    assert sha == D.checksums(REPO / "data" / "demos" / "cue.npz")["cue.npz"]


def test_a_changed_regeneration_is_said_and_other_backends_are_kept(tmp_path, capsys):
    path = tmp_path / "x.npz"
    D.Demonstrations.create(np.zeros((2, 3, 1), np.float32), np.zeros((2, 3, 1), np.float32)).save(path)
    entry = {}
    demos_report.record_checksum(entry, path, {"regenerated": {"gpu": {"checksum": "g"},
                                                               demos_report.backend(): {"checksum": "old"}}})
    assert "warning: x.npz regenerated" in capsys.readouterr().out
    assert entry["checksum"] == D.checksums(path)["x.npz"] == entry["regenerated"][demos_report.backend()]["checksum"]
    assert entry["regenerated"]["gpu"] == {"checksum": "g"}  # the other backend's is kept
