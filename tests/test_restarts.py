"""experiments/restarts.py reads and writes the run store: which datasets it probes, and what its
tables show of the stored rows."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import restarts  # noqa: E402

from spffo_jax.reporting import store  # noqa: E402

PROV = {"commit": "abc1234", "device": "NVIDIA H200", "date": "2026-12-24T00:00:00+00:00"}


def _probe_row(family, data_seed, recovery, max_epochs=1500):
    """A stored probe of one dataset: 8 initialisations, the held-out score ranking them as recovery does."""
    return {"method": "spffo", "task": family,
            "settings": restarts.fit_settings(family, data_seed, restarts.probe_config(max_epochs)), "data": {},
            "episodes": None, "seeds": list(range(8)),
            "values": {"recovery": recovery, "heldout_ll": recovery, "epochs": [max_epochs] * 8,
                       "heldout_by": [{str(e): x for e in restarts.EARLY} for x in recovery]},
            **PROV, "run": "experiments/restarts.py", "provenance": "measured", "extra": {}}


def _timing(out):
    cfg = restarts.timing_config(1)
    store.add(out / "restarts_timing.jsonl", {
        "method": "spffo", "task": "switching_linear", "settings": restarts.fit_settings("switching_linear", 0, cfg),
        "data": {}, "episodes": None, "seeds": [0], "values": {"wall_s": [30.0]}, **PROV, "run": "t",
        "provenance": "measured", "extra": {"backend": "cpu"}})


def test_a_probe_with_other_settings_leaves_the_tables_unchanged_and_the_header_names_the_rows(tmp_path):
    runs = tmp_path / "restarts_runs.jsonl"
    _timing(tmp_path)
    store.add(runs, _probe_row("switching_linear", 0, [1.0, 0.5, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]))
    store.add(runs, _probe_row("switching_linear", 1, [1.0] * 8))
    assert restarts.main(["--out", str(tmp_path), "--table-only"]) == 0
    before = (tmp_path / "restarts.md").read_text()
    assert before.startswith("# Restarts: how many the default fit needs (`experiments/restarts.py`)\n\n| row |")
    assert "(commit abc1234; NVIDIA H200; 2026-12-24)" in before  # the rows' commit and device, not this process's
    assert "| switching_linear | 0, 1 | 1 | 16 | 0.969 | 0.500 | 15/16 | 15/16 |" in before
    assert "- point_mass, data seed 0: not run" in before
    store.add(runs, _probe_row("switching_linear", 0, [0.0] * 8, max_epochs=20))  # a smoke run of one dataset
    assert restarts.main(["--out", str(tmp_path), "--table-only"]) == 0
    after = (tmp_path / "restarts.md").read_text()
    assert after.split("Other rows")[0] == before.split("Wall time")[0]
    assert "- switching_linear, data seed 0, 8 seeds (commit abc1234" in after
    assert "differs from restarts.md's switching_linear in max_epochs 20 (1500)" in after


def test_each_dataset_is_probed_once_with_its_settings(tmp_path, monkeypatch):
    """A family with one dataset stored is probed on the others (the old rule skipped the family)."""
    _timing(tmp_path)
    store.add(tmp_path / "restarts_runs.jsonl", _probe_row("point_mass", 0, [1.0] * 8))
    calls = []
    monkeypatch.setattr(restarts, "probe", lambda family, seed, members, epochs: calls.append((family, seed, epochs))
                        or _probe_row(family, seed, [0.9] * 8, epochs))
    assert restarts.main(["--out", str(tmp_path), "--families", "point_mass"]) == 0
    assert calls == [("point_mass", 1, 1500)]
    assert restarts.main(["--out", str(tmp_path), "--families", "point_mass", "--max-epochs", "20"]) == 0
    assert calls[1:] == [("point_mass", 0, 20), ("point_mass", 1, 20)]  # other settings: other rows
    assert "| point_mass | 0, 1 | 1 | 16 | 0.950 |" in (tmp_path / "restarts.md").read_text()
