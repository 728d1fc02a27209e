"""make_table: Table 2 from run summaries."""

import csv
import json

from experiments import make_table


def _summary(root, task, method, per_seed, name, acc=0.5):
    d = root / task / method.lower() / name
    d.mkdir(parents=True)
    mean = sum(per_seed) / len(per_seed)
    std = (sum((x - mean) ** 2 for x in per_seed) / len(per_seed)) ** 0.5
    (d / "summary.json").write_text(json.dumps({
        "task": task, "method": method, "device": "cpu",
        "return_deterministic": {"mean": mean, "std": std, "per_seed": per_seed, "episodes_per_seed": 4},
        "normalized_score_deterministic": {"mean": mean / 100, "std": std / 100},
        "option_accuracy": {"mean": acc, "std": 0.0}}))


def test_table_marks_the_best_and_leaves_missing_cells_empty(tmp_path):
    runs = tmp_path / "runs"
    _summary(runs, "ant", "SPFFO", [100.0, 200.0], "a")
    _summary(runs, "ant", "BC", [50.0, 70.0], "b")
    _summary(runs, "biped", "BC", [10.0], "c")
    _summary(runs, "biped", "BC", [20.0, 30.0, 40.0], "d")  # more seeds: this run counts
    assert make_table.main(["--runs", str(runs), "--out", str(tmp_path / "out")]) == 0
    md = (tmp_path / "out" / "table2.md").read_text()
    assert "| SPFFO |  |  |  |  |  |  | **150.0 ± 50.0** |  |  |" in md
    assert "| BC |  |  |  |  | 30.0 ± 8.2 |  | 60.0 ± 10.0 |  |  |" in md
    rows = list(csv.reader(open(tmp_path / "out" / "table2.csv")))
    assert rows[0] == ["method", *make_table.TASKS]
    assert rows[1][0] == "SPFFO" and rows[2][0] == "BC"
    assert rows[2][make_table.TASKS.index("biped") + 1] == "30.0 ± 8.2"
