"""spffo table (spffo_jax/reporting): Table 2 and its companions from the run store."""

import csv
import json

import numpy as np

from spffo_jax.reporting import cells as cells_lib
from spffo_jax.reporting import figures, render, store
from spffo_jax.reporting import tables as make_table


def _run(root, task, method, per_seed, name, episodes=64, max_epochs=3000, acc=0.5, data=None, **extra):
    """A run directory as `spffo experiment` writes it: config.json with the settings the
    method runs with on `task` in the settings of the table whose episodes it has (the fidelity
    table's 8, else Table 2's; `max_epochs` on top),
    summary.json with the shipped demos' checksums."""
    d = root / task / method / name
    d.mkdir(parents=True)
    spec = cells_lib.FIDELITY if episodes == cells_lib.FIDELITY["episodes"] else cells_lib.TABLE2
    settings = {**cells_lib.defaults(method, task), **spec["settings"]}
    horizon = settings.pop("horizon")
    seeds = list(range(len(per_seed)))
    (d / "config.json").write_text(json.dumps({
        "method": method, "config": {**settings, "max_epochs": max_epochs}, "seeds": seeds, "task": task,
        "data": f"data/demos/{task}.npz", "eval_episodes": episodes, "horizon": horizon}))
    mean = sum(per_seed) / len(per_seed)
    (d / "summary.json").write_text(json.dumps({
        "task": task, "method": method.upper(), "method_key": method, "device": "cpu", "commit": "abc1234",
        "date": f"2026-12-24T00:00:0{len(list(root.glob('*/*/*')))}+00:00", "seeds": seeds,
        "per_seed": [{"seed": s, "option_accuracy": acc, "heldout_log_likelihood_per_step": 1.0} for s in seeds],
        "return_deterministic": {"mean": mean, "per_seed": per_seed, "episodes_per_seed": episodes},
        "expert_return": 100.0, "random_return": 0.0,
        "data_sha256": cells_lib.data_of(method, task) if data is None else data, **extra}))
    return d


FIVE = [100.0, 200.0, 150.0, 150.0, 150.0]


def _table(runs, out):
    assert make_table.main(["--runs", str(runs), "--out", str(out)]) == 0
    return (out / "table2.md").read_text()


def test_table_marks_the_best_complete_cell_and_leaves_missing_cells_empty(tmp_path):
    runs = tmp_path / "runs"
    _run(runs, "ant", "spffo", FIVE, "a")
    _run(runs, "ant", "bc", [50.0, 70.0, 60.0, 60.0, 60.0], "b")
    _run(runs, "biped", "bc", [20.0, 30.0, 40.0, 30.0, 30.0], "d")
    md = _table(runs, tmp_path / "out")
    assert md.startswith("# Table 2: episode return\n\n| row | method | settings that differ")
    assert "| SPFFO | SPFFO | max_epochs 3000 |" in md and render.STD_NOTE in md
    assert "| SPFFO |  |  |  |  |  |  | **150.0 ± 31.6** |  |  |" in md  # ddof 0 over 5 seeds
    assert "| BC |  |  |  |  | 30.0 ± 6.3 |  | 60.0 ± 6.3 |  |  |" in md  # the only biped cell: not bold
    rows = list(csv.reader((tmp_path / "out" / "table2.csv").read_text().splitlines()))
    assert rows[0] == ["method", *make_table.TASKS] and [r[0] for r in rows[1:]] == ["SPFFO", "BC"]
    assert rows[2][make_table.TASKS.index("biped") + 1] == "30.0 ± 6.3"
    stored = store.read(tmp_path / "out" / cells_lib.STORE_FILE)
    assert len(stored) == 3 and {r["method"] for r in stored} == {"spffo", "bc"}
    _table(runs, tmp_path / "out")  # a second `make table` stores nothing twice
    assert len(store.read(tmp_path / "out" / cells_lib.STORE_FILE)) == 3


def test_a_smoke_run_with_other_settings_leaves_every_table_unchanged(tmp_path):
    runs, out = tmp_path / "runs", tmp_path / "out"
    _run(runs, "ant", "spffo", FIVE, "full")
    _run(runs, "ant", "spffo", [1.0, 2.0], "fid", episodes=8, max_epochs=1000)  # the fidelity table's cell
    before = _table(runs, out)
    _run(runs, "ant", "spffo", [-9.0] * 5, "smoke", max_epochs=20)  # as many seeds, later
    _run(runs, "ant", "spffo", [-9.0] * 2, "smoke2", episodes=8, max_epochs=20)
    after = _table(runs, out)
    tables = lambda md: md.split("## Runs")[0]  # noqa: E731 (the grids, definitions and detail)
    assert tables(after) == tables(before) and "150.0 ± 31.6" in tables(after)
    others = after.split("## Other rows in the store")[1]
    assert others.count("differs from") == 2 and "max_epochs 20 (3000)" in others and "max_epochs 20 (1000)" in others


def test_a_cell_with_too_few_seeds_or_episodes_is_marked_and_not_bold(tmp_path):
    runs = tmp_path / "runs"
    _run(runs, "ant", "spffo", [100.0, 300.0], "two")
    _run(runs, "ant", "bc", FIVE, "five", episodes=256)
    _run(runs, "ant", "pffo", [10.0] * 5, "full")
    md = _table(runs, tmp_path / "out")
    assert "| SPFFO |  |  |  |  |  |  | 200.0 ± 100.0 (2 x 64) |  |  |" in md
    assert "| BC |  |  |  |  |  |  | 150.0 ± 31.6 (5 x 256) |  |  |" in md
    assert "| PFFO |  |  |  |  |  |  | 10.0 ± 0.0 |  |  |" in md  # one complete cell: nothing to be best among


def test_a_run_whose_config_omits_a_default_lands_in_the_same_cell(tmp_path):
    runs = tmp_path / "runs"
    d = _run(runs, "ant", "bc", FIVE, "old")
    c = json.loads((d / "config.json").read_text())
    del c["config"]["nll_beta"]  # a run from before the field: its default, which the key fills in
    (d / "config.json").write_text(json.dumps(c))
    assert "| BC |  |  |  |  |  |  | 150.0 ± 31.6 |  |  |" in _table(runs, tmp_path / "out")


def test_runs_with_other_or_unrecorded_demos_fill_no_cell(tmp_path):
    runs = tmp_path / "runs"
    _run(runs, "ant", "spffo", FIVE, "other", data={"ant.npz": "0" * 64})
    _run(runs, "ant", "bc", FIVE, "old", data={"ant.npz": None})  # summary.json before checksums
    md = _table(runs, tmp_path / "out")
    assert "| SPFFO |" not in md.split("## Normalised")[0].split("|---|---|---|\n")[1]
    others = md.split("## Other rows in the store")[1]
    assert "differs from Table 2's SPFFO in other demos" in others and "ant.npz of unknown checksum" in others
    # what the row measured is shown beside why no cell uses it (ddof 0, as the cells)
    line = next(x for x in others.splitlines() if x.startswith("- SPFFO on ant"))
    assert f"return {np.mean(FIVE):.1f} ± {np.std(FIVE):.1f}" in line


def test_cells_survive_a_machine_without_their_runs(tmp_path):
    out = tmp_path / "out"
    _run(tmp_path / "runs1", "ant", "spffo", FIVE, "a")
    _table(tmp_path / "runs1", out)
    _run(tmp_path / "runs2", "biped", "bc", [10.0, 20.0, 15.0, 15.0, 15.0], "b")  # a fresh checkout, another run
    md = _table(tmp_path / "runs2", out)
    assert "| SPFFO |  |  |  |  |  |  | **150.0 ± 31.6** |  |  |" not in md  # one complete ant cell: not bold
    assert "| SPFFO |  |  |  |  |  |  | 150.0 ± 31.6 |  |  |" in md and "| BC |  |  |  |  | 15.0 ± 3.2 |" in md
    line = next(x for x in md.splitlines() if x.startswith("- Table 2, SPFFO on ant"))
    assert "runs1/ant/spffo/a" in line and "5 seeds x 64 episodes" in line and "commit abc1234" in line


def test_typed_in_rows_render_as_not_rerun_and_never_as_numbers(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    store.add(out / cells_lib.STORE_FILE, {
        "method": "bc", "task": "ant", "settings": {"max_epochs": 3000}, "data": {}, "episodes": 64,
        "seeds": list(range(5)), "values": {}, "commit": "a85e3cb", "device": "H100", "date": "2026-12-12",
        "provenance": "typed_in", "source": "typed in from results/table2.md of commit a4284e1"})
    (tmp_path / "none").mkdir()  # a machine without the runs: the tables come from the store alone
    md = _table(tmp_path / "none", out)
    assert "| BC |  |  |  |  |  |  | not rerun |  |  |" in md
    typed = md.split("## Typed in, not rerun")[1]
    assert "- BC on ant: typed in from results/table2.md of commit a4284e1" in typed


def test_figures_draw_measured_curves_only(tmp_path):
    runs = tmp_path / "runs"
    a = _run(runs, "ant", "spffo", FIVE, "a")
    c = _run(runs, "biped", "bc", [10.0] * 5, "c")
    _run(runs, "halfcheetah", "bc", [5.0] * 5, "h")  # no eval.jsonl: no curve, so fig2 keeps what it drew
    rows = [{"epoch": e, "deterministic_return_per_seed": [e * 1.0, e * 2.0]} for e in (10, 20, 30)]
    (a / "eval.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (a / "options.png").write_bytes(b"png")
    (c / "eval.jsonl").write_text(json.dumps({"epoch": 5, "deterministic_return_per_seed": [1.0]}) + "\n")
    epochs, returns = figures.load_eval(a)
    assert epochs.tolist() == [10, 20, 30] and returns.shape == (3, 2) and returns[2, 1] == 60.0
    metrics = a / "metrics.jsonl"
    metrics.write_text("".join(json.dumps({"epoch": e, "seed": s, "loss": float(e + s), "usage": [0.5], "selection_score": None})
                               + "\n" for e in (1, 2) for s in (0, 1)))
    series = figures.load_metrics(a)
    assert set(series) == {"loss"} and series["loss"][1].tolist() == [1.5, 2.5]  # mean over seeds
    out = tmp_path / "out"
    _table(runs, out)
    assert not (out / "fig2_curves.png").exists()  # halfcheetah's cell has no curve
    assert (out / "fig_options_ant.png").read_bytes() == b"png"
    (c.parent.parent.parent / "halfcheetah" / "bc" / "h" / "eval.jsonl").write_text(
        json.dumps({"epoch": 5, "deterministic_return_per_seed": [1.0]}) + "\n")
    _table(runs, tmp_path / "out2")
    assert (tmp_path / "out2" / "fig2_curves.png").stat().st_size > 1000
    cells, here = make_table._figure_cells(store.select_all(store.read(tmp_path / "out2" / cells_lib.STORE_FILE),
                                                            make_table.table_cells(cells_lib.TABLE2)), ["SPFFO", "BC"])
    assert figures.fig2(cells, out / "again.png") == ["biped", "ant", "halfcheetah"]  # Table 2's order
    assert here[("SPFFO", "ant")] == a


def test_biped_report_lists_gait_numbers_side_by_side_and_other_rows_apart(tmp_path):
    runs = tmp_path / "runs"
    gait = {"fall_free_fraction": {"mean": 0.25, "std": 0.1}, "mean_steps_alive": {"mean": 300.0, "std": 5.0},
            "mean_speed_ratio": {"mean": 0.5, "std": 0.0}, "table1_within_fraction": {"mean": 0.97, "std": 0.01},
            "torque_demand_within_fraction": {"mean": 0.8, "std": 0.02},
            "expert_speed": 0.44, "episodes_per_seed": 64, "seconds": 20.0}
    _run(runs, "biped", "spffo", [10.0, 20.0, 15.0, 15.0, 15.0], "s", gait=gait,
         gait_marginal={**gait, "fall_free_fraction": {"mean": 0.9, "std": 0.05}},
         return_marginal={"mean": 30.0, "std": 1.0, "per_seed": [29.0, 31.0, 30.0, 30.0, 30.0]})
    _run(runs, "biped", "bc", [10.0, 20.0, 15.0, 15.0, 15.0], "b", gait=gait)
    _run(runs, "biped", "spffo_plain", [10.0, 20.0], "p", max_epochs=20, gait=gait)  # other settings
    _run(runs, "ant", "spffo", [1.0] * 5, "x")  # not the biped: not in the report
    _table(runs, tmp_path / "out")
    md = (tmp_path / "out" / "biped.md").read_text()
    assert md.startswith("# Biped: the imitated policy walking in MJX\n\n| row | settings |")
    assert "| SPFFO (plain EM) | differs from Table 2's SPFFO (plain EM) in max_epochs 20 (3000) |" in md
    rows = [x for x in md.split("| method |")[1].splitlines() if x.startswith("| ") and "---" not in x]
    assert [r.split(" | ")[0] for r in rows] == ["| SPFFO", "| SPFFO, marginal action", "| BC", "| SPFFO (plain EM)"]
    assert "| 5 x 64; 64 | 0.25 ± 0.10 | 300 ± 5 | 0.50 ± 0.00 | 0.970 ± 0.010 | 0.800 ± 0.020 | 0.50 ± 0.00 | 15.0 ± 3.2 |" \
        in rows[0]
    assert "| 0.90 ± 0.05 |" in rows[1] and "| 30.0 ± 0.6 |" in rows[1] and "| 2 x 64; 64 |" in rows[3]


def test_a_fidelity_mean_over_fewer_seeds_than_the_run_says_so(tmp_path):
    """A seed whose policy fell before finishing a gait phase has no phase distance: the mean is
    over the other seed, its std 0, and both tables say "1 of 2 seeds" rather than show an
    agreement that was not measured."""
    runs = tmp_path / "runs"
    _run(runs, "biped", "dvl", [90.0, 100.0], "fell", episodes=8, max_epochs=1000,
         fidelity={"per_seed": [{"phase_wasserstein": None}, {"phase_wasserstein": 1.8}],
                   "mean": {"phase_wasserstein": 1.8}, "std": {"phase_wasserstein": 0.0}})
    _run(runs, "biped", "bc", [1500.0, 1540.0], "walks", episodes=8, max_epochs=1000,
         fidelity={"per_seed": [{"phase_wasserstein": 0.7}, {"phase_wasserstein": 0.8}],
                   "mean": {"phase_wasserstein": 0.75}, "std": {"phase_wasserstein": 0.05}})
    md = _table(runs, tmp_path / "out")
    grid = md.split("## Fidelity")[1].split("### Fidelity in detail")[0]
    assert "| DVL |  |  |  |  | 1.80 ± 0.00 (1 of 2 seeds) |" in grid
    assert "| BC |  |  |  |  | **0.75 ± 0.05** |" in grid
    detail = md.split("### Fidelity in detail")[1].split("## Runs")[0]
    bc = next(x for x in detail.splitlines() if x.startswith("| BC |"))
    assert "1.80 ± 0.00 (1 of 2 seeds)" in next(x for x in detail.splitlines() if x.startswith("| DVL |"))
    assert "of 2 seeds" not in bc and "1520.0 ± 20.0" in bc and "2 seeds x 8 episodes" in bc


def test_a_corrupt_row_stops_the_table_with_one_line_naming_file_and_line(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / cells_lib.STORE_FILE).write_text('{"method": "bc"}\n')
    (tmp_path / "none").mkdir()
    assert make_table.main(["--runs", str(tmp_path / "none"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"StoreError: {out / cells_lib.STORE_FILE} line 1: no 'task'"]


def test_a_dataset_this_machine_lacks_is_named_by_its_card(tmp_path, monkeypatch):
    """The datasets drawn from the PPO/SAC experts are not shipped: a cell names the demos by the
    checksum their card records, so runs on them fill it on a machine without the file."""
    demos = tmp_path / "demos"
    demos.mkdir()
    (demos / "ant.json").write_text(json.dumps({"demos": {"file": "ant.npz", "checksum": "c0ffee"},
                                                "supplementary": {"file": "ant_supp.npz", "checksum": "5a1ad"}}))
    monkeypatch.setattr(cells_lib, "DEMOS", demos)
    assert cells_lib.data_of("bc", "ant") == {"ant.npz": "c0ffee"}
    assert cells_lib.data_of("iswbc", "ant") == {"ant.npz": "c0ffee", "ant_supp.npz": "5a1ad"}
    (demos / "ant.json").unlink()
    assert cells_lib.data_of("bc", "ant") == {"ant.npz": None}  # unknown: fills no cell
