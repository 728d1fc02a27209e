"""spffo table (spffo_jax/reporting): Table 2 and its companions from run summaries."""

import csv
import json

from spffo_jax.reporting import cells as cells_lib
from spffo_jax.reporting import figures
from spffo_jax.reporting import tables as make_table


def _stored_cell(out, key, **fields):
    """results/table2_cells.json holding one typed-in cell (a run not on this machine)."""
    method, task = key.split("|")
    cell = {"method": method, "task": task, "seeds": 5, "episodes": 64, "device": "H100", "normalized_score": None,
            "option_accuracy": None, "decoder": None, **fields}
    out.mkdir()
    (out / cells_lib.CELLS_FILE).write_text(json.dumps({key: cell}))


def _summary(root, task, method, per_seed, name, acc=0.5, **extra):
    d = root / task / method.lower() / name
    d.mkdir(parents=True)
    mean = sum(per_seed) / len(per_seed)
    std = (sum((x - mean) ** 2 for x in per_seed) / len(per_seed)) ** 0.5
    (d / "summary.json").write_text(json.dumps({
        "task": task, "method": method, "device": "cpu", "commit": "abc1234",
        "return_deterministic": {"mean": mean, "std": std, "per_seed": per_seed, "episodes_per_seed": 4},
        "normalized_score_deterministic": {"mean": mean / 100, "std": std / 100},
        "option_accuracy": {"mean": acc, "std": 0.0}, **extra}))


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
    rows = list(csv.reader((tmp_path / "out" / "table2.csv").read_text().splitlines()))
    assert rows[0] == ["method", *make_table.TASKS]
    assert rows[1][0] == "SPFFO" and rows[2][0] == "BC"
    assert rows[2][make_table.TASKS.index("biped") + 1] == "30.0 ± 8.2"


def test_figures_draw_measured_curves_only(tmp_path):
    runs = tmp_path / "runs"
    _summary(runs, "ant", "SPFFO", [100.0, 200.0], "a")
    _summary(runs, "biped", "BC", [10.0], "c")
    _summary(runs, "hopper", "BC", [5.0], "h")  # no eval.jsonl: no curve, no panel
    rows = [{"epoch": e, "deterministic_return_per_seed": [e * 1.0, e * 2.0]} for e in (10, 20, 30)]
    (runs / "ant" / "spffo" / "a" / "eval.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (runs / "ant" / "spffo" / "a" / "options.png").write_bytes(b"png")
    (runs / "biped" / "bc" / "c" / "eval.jsonl").write_text(json.dumps({"epoch": 5, "deterministic_return_per_seed": [1.0]}) + "\n")
    epochs, returns = figures.load_eval(runs / "ant" / "spffo" / "a")
    assert epochs.tolist() == [10, 20, 30] and returns.shape == (3, 2) and returns[2, 1] == 60.0
    metrics = runs / "ant" / "spffo" / "a" / "metrics.jsonl"
    metrics.write_text("".join(json.dumps({"epoch": e, "seed": s, "loss": float(e + s), "usage": [0.5], "selection_score": None}) + "\n"
                               for e in (1, 2) for s in (0, 1)))
    series = figures.load_metrics(runs / "ant" / "spffo" / "a")
    assert set(series) == {"loss"} and series["loss"][1].tolist() == [1.5, 2.5]  # mean over seeds
    out = tmp_path / "out"
    assert make_table.main(["--runs", str(runs), "--out", str(out)]) == 0
    cells = cells_lib.cells_from_runs(cells_lib.collect(runs))
    assert figures.fig2(cells, out / "again.png") == ["biped", "ant"]  # Table 2 order, no hopper
    assert (out / "fig2_curves.png").stat().st_size > 1000
    assert (out / "fig3_biped_curves.png").exists()
    assert (out / "fig_options_ant.png").read_bytes() == b"png"
    assert not (out / "fig_options_biped.png").exists()  # only SPFFO runs have options


def test_biped_report_lists_gait_numbers_side_by_side(tmp_path):
    runs = tmp_path / "runs"
    gait = {"fall_free_fraction": {"mean": 0.25, "std": 0.1}, "mean_steps_alive": {"mean": 300.0, "std": 5.0},
            "mean_speed_ratio": {"mean": 0.5, "std": 0.0}, "table1_within_fraction": {"mean": 0.97, "std": 0.01},
            "torque_demand_within_fraction": {"mean": 0.8, "std": 0.02},
            "expert_speed": 0.44, "episodes_per_seed": 64, "seconds": 20.0}
    for method in ("BC", "SPFFO", "SPFFO (plain EM)"):
        _summary(runs, "biped", method, [10.0, 20.0], method.replace(" ", "_"))
        path = runs / "biped" / method.lower() / method.replace(" ", "_") / "summary.json"
        s = json.loads(path.read_text())
        extra = {"gait": gait}
        if method == "SPFFO":  # the option-marginal variant gets a row of its own, with its own return
            extra.update(gait_marginal={**gait, "fall_free_fraction": {"mean": 0.9, "std": 0.05}},
                         return_marginal={"mean": 30.0, "std": 1.0, "per_seed": [29.0, 31.0]})
        path.write_text(json.dumps({**s, **extra}))
    _summary(runs, "ant", "SPFFO", [1.0], "x")  # not the biped: not in the report
    assert make_table.main(["--runs", str(runs), "--out", str(tmp_path / "out")]) == 0
    md = (tmp_path / "out" / "biped.md").read_text().splitlines()
    rows = [line for line in md if line.startswith("| ") and "---" not in line][1:]
    assert [r.split(" | ")[0] for r in rows] == ["| SPFFO", "| SPFFO, marginal action", "| SPFFO (plain EM)", "| BC"]
    assert "| 2 x 64 | 0.25 ± 0.10 | 300 ± 5 | 0.50 ± 0.00 | 0.970 ± 0.010 | 0.800 ± 0.020 | 0.50 ± 0.00 | 15.0 ± 5.0 |" in rows[0]
    assert "| 2 x 64 | 0.90 ± 0.05 | 300 ± 5 | 0.50 ± 0.00 | 0.970 ± 0.010 | 0.800 ± 0.020 | 0.50 ± 0.00 | 30.0 ± 1.0 |" in rows[1]


def test_cells_survive_a_machine_without_their_runs(tmp_path):
    out = tmp_path / "out"
    first, second = tmp_path / "runs1", tmp_path / "runs2"
    _summary(first, "ant", "SPFFO", [100.0, 200.0], "a")
    assert make_table.main(["--runs", str(first), "--out", str(out)]) == 0
    # A fresh checkout: the ant run is gone, a biped run and a 1-seed ant rerun are here.
    _summary(second, "biped", "BC", [10.0, 20.0], "b")
    _summary(second, "ant", "SPFFO", [5.0], "c")
    assert make_table.main(["--runs", str(second), "--out", str(out)]) == 0
    md = (out / "table2.md").read_text()
    assert "| SPFFO |  |  |  |  |  |  | 150.0 ± 50.0 |  |  |" in md  # the 2-seed cell stays
    assert "| BC |  |  |  |  | 15.0 ± 5.0 |  |  |  |  |" in md
    kept = [line for line in md.splitlines() if line.startswith("- SPFFO on ant")]
    assert len(kept) == 1 and "kept from an earlier" in kept[0] and "(2 seeds" in kept[0]
    assert "commit abc1234" in kept[0]  # every cell names the commit its run was made at
    cells = json.loads((out / make_table.CELLS_FILE).read_text())
    assert set(cells) == {"SPFFO|ant", "BC|biped"} and cells["SPFFO|ant"]["option_accuracy"]["mean"] == 0.5
    # More seeds replace a stored cell.
    _summary(second, "ant", "SPFFO", [1.0, 2.0, 3.0], "d")
    assert make_table.main(["--runs", str(second), "--out", str(out)]) == 0
    assert "| SPFFO |  |  |  |  |  |  | 2.0 ± 0.8 |  |  |" in (out / "table2.md").read_text()


def _biped_run(root, method, name, fall_free, curve=True):
    _summary(root, "biped", method, [10.0, 20.0], name)
    d = root / "biped" / method.lower() / name
    s = json.loads((d / "summary.json").read_text())
    gait = {"fall_free_fraction": {"mean": fall_free, "std": 0.0}, "mean_steps_alive": {"mean": 1000.0, "std": 0.0},
            "mean_speed_ratio": {"mean": 1.0, "std": 0.0}, "table1_within_fraction": {"mean": 1.0, "std": 0.0},
            "torque_demand_within_fraction": None, "expert_speed": 0.44, "episodes_per_seed": 64, "seconds": 20.0}
    (d / "summary.json").write_text(json.dumps({**s, "gait": gait}))
    if curve:
        (d / "eval.jsonl").write_text(json.dumps({"epoch": 500, "deterministic_return_per_seed": [9.0, 11.0]}) + "\n")


def test_biped_rows_and_curves_survive_a_machine_without_their_runs(tmp_path, capsys):
    out = tmp_path / "out"
    first, second, third = tmp_path / "runs1", tmp_path / "runs2", tmp_path / "runs3"
    _biped_run(first, "BC", "a", 0.5)
    _biped_run(first, "SPFFO", "b", 0.25)
    assert make_table.main(["--runs", str(first), "--out", str(out)]) == 0
    cells = json.loads((out / make_table.CELLS_FILE).read_text())
    assert cells["BC|biped"]["curve"] == {"epochs": [500], "per_seed": [[9.0, 11.0]]}
    assert cells["BC|biped"]["gait"]["fall_free_fraction"]["mean"] == 0.5
    # A fresh checkout with only a new SPFFO run: BC's row and its curve stay, marked as kept.
    _biped_run(second, "SPFFO", "c", 1.0)
    (out / "fig2_curves.png").unlink()
    assert make_table.main(["--runs", str(second), "--out", str(out)]) == 0
    rows = [r for r in (out / "biped.md").read_text().splitlines() if r.startswith("| ") and "---" not in r][1:]
    assert [r.split(" | ")[0] for r in rows] == ["| SPFFO", "| BC"]
    assert "| 2 x 64 | 1.00 ± 0.00 |" in rows[0] and rows[0].endswith("/biped/spffo/c` |")
    assert "| 2 x 64 | 0.50 ± 0.00 |" in rows[1] and rows[1].endswith("/biped/bc/a` (kept) |")
    assert (out / "fig2_curves.png").stat().st_size > 1000  # BC's stored curve lets fig2 be redrawn whole
    # A kept cell without a stored curve (written before cells stored curves): fig2 stays as it
    # was; fig3 is redrawn from the SPFFO run here and names the method it cannot draw.
    stored = json.loads((out / make_table.CELLS_FILE).read_text())
    del stored["BC|biped"]["curve"]
    (out / make_table.CELLS_FILE).write_text(json.dumps(stored))
    (out / "fig3_biped_curves.png").write_bytes(b"old")
    (out / "fig2_curves.png").write_bytes(b"old")
    _biped_run(third, "SPFFO", "d", 1.0)
    capsys.readouterr()
    assert make_table.main(["--runs", str(third), "--out", str(out)]) == 0
    assert (out / "fig2_curves.png").read_bytes() == b"old"
    assert (out / "fig3_biped_curves.png").stat().st_size > 1000
    assert "fig3_biped_curves.png (no stored return curve: BC)" in capsys.readouterr().out


def test_typed_in_cells_say_where_they_came_from_and_fidelity_marks_the_lowest(tmp_path):
    out = tmp_path / "out"
    _stored_cell(out, "BC|ant", run="runs/ant/bc/x", **{"return": {"mean": 1.0, "std": 0.0}},
                 source="typed in from results/table2.md of commit a4284e1")
    runs = tmp_path / "runs"
    for method, w in (("SPFFO", 0.1), ("BC", 0.3)):
        _summary(runs, "hopper", method, [1.0, 2.0], method,
                 fidelity={"mean": {"speed_wasserstein": w}, "std": {"speed_wasserstein": 0.01}})
    assert make_table.main(["--runs", str(runs), "--out", str(out)]) == 0
    md = (out / "table2.md").read_text()
    line = next(x for x in md.splitlines() if x.startswith("- BC on ant"))
    assert "typed in from results/table2.md of commit a4284e1" in line and "kept from an earlier" not in line
    fid = md.split("## Fidelity")[1].split("## Runs")[0]
    assert "| SPFFO |  |  |  |  |  |  |  | **0.10 ± 0.01** |  |" in fid  # lower is closer: the lowest is bold
    assert "| BC |  |  |  |  |  |  |  | 0.30 ± 0.01 |  |" in fid
    spffo = json.loads((out / cells_lib.CELLS_FILE).read_text())["SPFFO|hopper"]
    assert spffo["decoder"].startswith("the most likely option") and spffo["source"].startswith("run ")


def test_a_smaller_run_lends_its_fidelity_and_the_detail_table_names_it(tmp_path):
    """A 5-seed cell that predates the fidelity metric keeps its return in Table 2; a 2-seed run
    that measured fidelity lends it the fidelity numbers, and the detail table shows every
    distance, the held-out score and the return of that smaller run, naming it."""
    out = tmp_path / "out"
    _stored_cell(out, "BC|ant", run="runs/ant/bc/big", **{"return": {"mean": 1500.0, "std": 40.0}}, source="typed in")
    runs = tmp_path / "runs"
    _summary(runs, "ant", "BC", [1400.0, 1600.0], "small",
             fidelity={"mean": {"speed_wasserstein": 0.42, "time_near_command_l1": 0.7, "dwell_wasserstein": 55.0},
                       "std": {"speed_wasserstein": 0.02, "time_near_command_l1": 0.1, "dwell_wasserstein": 5.0}},
             heldout_log_likelihood_per_step={"mean": 9.37, "std": 0.15})
    assert make_table.main(["--runs", str(runs), "--out", str(out)]) == 0
    md = (out / "table2.md").read_text()
    assert "1500.0 ± 40.0" in md.split("## Normalised")[0]  # Table 2 keeps the 5-seed return
    grid = md.split("## Fidelity")[1].split("### Fidelity in detail")[0]
    assert "0.42 ± 0.02" in grid
    detail = md.split("### Fidelity in detail")[1].split("## Runs")[0]
    row = next(x for x in detail.splitlines() if x.startswith("| BC |"))
    for text in ("0.42 ± 0.02", "0.70 ± 0.10", "55.00 ± 5.00", "9.37 ± 0.15", "1500.0 ± 100.0", "2 seeds"):
        assert text in row, (text, row)
    assert str(runs / "ant" / "bc" / "small") in row
    cell = json.loads((out / cells_lib.CELLS_FILE).read_text())["BC|ant"]
    assert cell["seeds"] == 5 and cell["fidelity_of"]["seeds"] == 2


def test_a_fidelity_mean_over_fewer_seeds_than_the_run_says_so(tmp_path):
    """A seed whose policy fell before finishing a gait phase has no phase distance: the mean is
    over the other seed, its std 0, and both tables say "1 of 2 seeds" rather than show an
    agreement that was not measured. Counted from the per-seed list where the run predates the
    count."""
    runs = tmp_path / "runs"
    per_seed = [{"phase_wasserstein": None}, {"phase_wasserstein": 1.8}]
    _summary(runs, "biped", "DVL", [90.0, 100.0], "fell",
             fidelity={"per_seed": per_seed, "mean": {"phase_wasserstein": 1.8}, "std": {"phase_wasserstein": 0.0}})
    _summary(runs, "biped", "BC", [1500.0, 1540.0], "walks",
             fidelity={"per_seed": [{"phase_wasserstein": 0.7}, {"phase_wasserstein": 0.8}],
                       "mean": {"phase_wasserstein": 0.75}, "std": {"phase_wasserstein": 0.05},
                       "seeds": {"phase_wasserstein": 2}})
    out = tmp_path / "out"
    assert make_table.main(["--runs", str(runs), "--out", str(out)]) == 0
    md = (out / "table2.md").read_text()
    grid = md.split("## Fidelity")[1].split("### Fidelity in detail")[0]
    assert "| DVL |  |  |  |  | 1.80 ± 0.00 (1 of 2 seeds) |" in grid
    assert "| BC |  |  |  |  | **0.75 ± 0.05** |" in grid
    detail = md.split("### Fidelity in detail")[1].split("## Runs")[0]
    assert "1.80 ± 0.00 (1 of 2 seeds)" in next(x for x in detail.splitlines() if x.startswith("| DVL |"))
    assert "of 2 seeds" not in next(x for x in detail.splitlines() if x.startswith("| BC |"))
