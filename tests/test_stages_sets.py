"""experiments/stages_sets.py (draws): a draw's cell takes only the rows fitted on that draw's demos,
named by the checksum its card records (a draw's .npz is not in git), and a row of demos no
column has is listed apart, never shown in a cell."""
import json
import shutil
from pathlib import Path

from experiments import stages_sets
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
    tables = stages_sets.write_draws(tmp_path / "out.md", shipped, runs, draws)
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


SHIPPED_ROWS = [json.loads(line) for line in (REPO / "results" / "stages_runs.jsonl").read_text().splitlines()]


def _variant_row(method: str, card: dict, success):
    """A stored patrol row of `method` (its settings as stored), on this card's demos."""
    proto = next(r for r in ROWS + SHIPPED_ROWS if r["method"] == method and r["task"] == "patrol")
    data = {} if method == "Expert" else (
        {"patrol_markov.npz": card["markov_control"]["checksum"]} if method.startswith("Oracle")
        else {"patrol.npz": card["demos"]["checksum"]})
    return {**proto, "data": data, "seeds": list(range(5)), "episodes": 32, "values": {"success": list(success)}}


def test_a_variant_passes_only_when_every_check_is_measured_and_met(tmp_path):
    shipped_card = json.loads((REPO / "data/demos/patrol.json").read_text())
    variants = tmp_path / "variants"
    for name, n in (("few", 8), ("none", 16)):
        (variants / name).mkdir(parents=True)
        c = {**shipped_card, "N": n, "demos": {**shipped_card["demos"], "checksum": name * 8},
             "markov_control": {**shipped_card["markov_control"], "checksum": name * 9},
             "mode_observability": {"accuracy": 0.9, "majority": 0.4}}  # a poor estimate of a small sample
        (variants / name / "patrol.json").write_text(json.dumps(c))
    few = json.loads((variants / "few" / "patrol.json").read_text())
    shipped, runs = tmp_path / "shipped.jsonl", tmp_path / "hard.jsonl"
    shipped.write_text("")
    runs.write_text("\n".join(json.dumps(r) for r in (
        _variant_row("Expert", few, [1.0] * 5), _variant_row("Oracle (BC + true stage)", few, [1.0, 1.0, 0.9, 0.9, 0.9]),
        _variant_row("BC", few, [0.0] * 5))) + "\n")
    lines = stages_sets.write_hard(tmp_path / "hard.md", shipped, runs, variants)
    text = (tmp_path / "hard.md").read_text()
    assert "- **few** (patrol; 8 demos" in text and ": FAILS" in text  # the oracle's 94% < 95%
    assert "  - oracle >= 95%: 94.0%" in text and "  - BC <= a random target choice (3.7%): 0.0%" in text
    # a prefix of the shipped demos takes the shipped card's observability, not its own sample's 0.90
    shipped_obs = shipped_card["mode_observability"]
    assert f"{shipped_obs['accuracy']:.2f} against {shipped_obs['majority']:.2f}, on the shipped 96 demos" in text
    assert "- **none** (patrol; 16 demos" in text and "checks not all measured" in text
    assert lines[0] == "| method | few | none |" and "| BC | 0.0 ± 0.0 |  |" in lines
    # the Expert row has no demos: every variant of its task shows it
    assert "| Expert | 100.0 ± 0.0 | 100.0 ± 0.0 |" in lines


def test_random_target_success_follows_the_envs_definition():
    assert stages_sets.random_target_success("patrol") == (1 / 3) ** 3
    assert stages_sets.random_target_success("patrol_signal") == (1 / 3) ** 3
    assert stages_sets.random_target_success("cue") == 1 / 3


def test_the_demos_figure_draws_measured_cells_only(tmp_path):
    shipped_card = json.loads((REPO / "data/demos/patrol.json").read_text())
    variants = tmp_path / "variants"
    (variants / "n8").mkdir(parents=True)
    c8 = {**shipped_card, "N": 8, "demos": {**shipped_card["demos"], "checksum": "8" * 64}}
    (variants / "n8" / "patrol.json").write_text(json.dumps(c8))
    shipped, runs = tmp_path / "shipped.jsonl", tmp_path / "hard.jsonl"
    shipped.write_text("")
    runs.write_text("")
    stages_sets.write_hard(tmp_path / "hard.md", shipped, runs, variants)
    assert not (tmp_path / "hard_demos.png").exists()  # nothing measured, nothing drawn
    shipped_bc = {**_variant_row("BC", shipped_card, [0.0] * 5)}
    shipped.write_text(json.dumps(shipped_bc) + "\n")
    runs.write_text(json.dumps(_variant_row("BC", c8, [0.25] * 5)) + "\n")
    stages_sets.write_hard(tmp_path / "hard.md", shipped, runs, variants)
    assert (tmp_path / "hard_demos.png").stat().st_size > 1000
    cells = stages_sets.demos_curves([stages_sets.Column("s", stages_sets.SHIPPED, "patrol"),
                                      stages_sets.Column("n8", variants / "n8", "patrol")],
                                     stages_sets.selections([stages_sets.Column("s", stages_sets.SHIPPED, "patrol"),
                                                             stages_sets.Column("n8", variants / "n8", "patrol")],
                                                            [shipped_bc], [_variant_row("BC", c8, [0.25] * 5)]))
    assert cells == {"BC": [(8, 25.0, 0.0), (96, 0.0, 0.0)]}
