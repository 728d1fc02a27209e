"""experiments/stages_draws.py: a draw's cell takes only the rows fitted on that draw's demos,
named by the checksum its card records (a draw's .npz is not in git), and a row of demos no
column has is listed apart, never shown in a cell."""
import json
import shutil
from pathlib import Path

from experiments import stages_draws
from experiments.stages import LIBRARY

REPO = Path(__file__).resolve().parents[1]
ROWS = [json.loads(line) for line in (REPO / "results" / "stages_draws_runs.jsonl").read_text().splitlines()]


def _row_of(card: dict, seeds, success):
    """A stored SPFFO library-default patrol row of a draw, with this card's demos and these values."""
    proto = next(r for r in ROWS if r["method"] == LIBRARY and r["task"] == "patrol")
    return {**proto, "data": {"patrol.npz": card["demos"]["checksum"]}, "seeds": list(seeds),
            "values": {"success": list(success)}}


def test_each_draw_column_reads_its_own_demos_rows_only(tmp_path):
    draws = tmp_path / "draws"
    card = json.loads((REPO / "data/demos/draws/s1/patrol.json").read_text())
    for name, checksum in (("a1", card["demos"]["checksum"]), ("b2", "0" * 64)):
        (draws / name).mkdir(parents=True)
        (draws / name / "patrol.json").write_text(json.dumps({**card, "demos": {**card["demos"], "checksum": checksum}}))
    shipped, runs = tmp_path / "shipped.jsonl", tmp_path / "draws.jsonl"
    shipped.write_text("")
    stranger = {**card, "demos": {**card["demos"], "checksum": "f" * 64}}
    runs.write_text("\n".join(json.dumps(r) for r in (_row_of(card, range(5), [1.0, 0.5, 1.0, 1.0, 0.0]),
                                                       _row_of(stranger, range(5), [1.0] * 5))) + "\n")
    tables = stages_draws.write(tmp_path / "out.md", shipped, runs, draws)
    patrol = tables[tables.index("## patrol") + 2:]
    assert patrol[0] == "| method | shipped | a1 | b2 |"
    assert f"| {LIBRARY} |  | 70.0 ± 40.0 |  |" in patrol  # a1's demos only; b2 has none; nothing shipped
    text = (tmp_path / "out.md").read_text()
    assert "- a1: 64 demos, noise 0.3, generator seed 1; one observation predicts the stage at 0.47" in text
    assert text.count(f"- {LIBRARY}, patrol, seeds [0, 1, 2, 3, 4] x 32 episodes") == 1  # the stranger, apart
    assert "100.0 ± 0.0" not in "\n".join(patrol)


def test_a_draw_without_its_npz_reads_the_cards_checksum(tmp_path):
    from experiments.stages_store import data_files

    shutil.copy(REPO / "data/demos/draws/s2/cue.json", tmp_path / "cue.json")
    card = json.loads((tmp_path / "cue.json").read_text())
    assert data_files("BC", "cue", tmp_path) == {"cue.npz": card["demos"]["checksum"]}
    assert data_files("Oracle (BC + true stage)", "cue", tmp_path) == {
        "cue_markov.npz": card["markov_control"]["checksum"]}
    assert data_files("BC", "patrol", tmp_path) == {"patrol.npz": None}  # no card: nothing to name
