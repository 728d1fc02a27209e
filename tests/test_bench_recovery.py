"""The recovery benchmark's report: what its headline counts, and the figure drawn from the same rows."""


import json

import pytest

from experiments import bench_recovery, recovery_schedule


def _row(family, k, instance, recovery, oracle, labelled):
    return {"family": family, "K": k, "N": 16, "T": 100, "instance": instance, "restarts": 4, "init": "linear_hmm",
            "warmup": 1000, "oracle": oracle, "recovery": recovery, "labelled": labelled, "wall_s": 10.0,
            "epochs": 100, "device": "cpu", "commit": "abc1234"}


ROWS = [_row("point_mass", 2, 0, 1.00, 1.00, 1.00),
        _row("point_mass", 2, 1, 0.95, 1.00, 0.99),
        _row("hidden_stage", 2, 0, 0.80, 0.97, 0.85),  # identifiable by the oracle, the labelled model misses
        _row("hidden_stage", 2, 1, 0.92, 0.97, 0.93),
        _row("hidden_stage", 2, 2, 0.50, 0.60, 0.55)]  # not identifiable: counted by neither criterion


def test_the_headline_counts_each_criterion_over_its_own_instances(tmp_path):
    """Oracle criterion: 3 of the 4 identifiable instances reach 0.9; labelled criterion: all 3
    whose labelled model reaches 0.9 do. The table has one row per cell with both counts."""
    bench_recovery.write(ROWS, tmp_path / "recovery.md")
    text = (tmp_path / "recovery.md").read_text()
    assert "Measured: 3/4 (75%); on the instances whose labelled model reaches 0.9: 3/3 (100%)." in text
    assert "| hidden_stage | 2 | 16 | 100 | 3 | 2 | 0.740 | 0.500 | 1/2 | 0.847 | 0.777 | 1/1 | 10 |" in text
    assert "| point_mass | 2 | 16 | 100 | 2 | 2 | 0.975 | 0.950 | 2/2 | 1.000 | 0.995 | 2/2 | 10 |" in text


def _store_rows(rows, **fit):
    """The flat rows as the run store holds them: the default fit with K options, `fit` on top."""

    prov = {"commit": "abc1234", "device": "cpu", "date": "2026-12-24T00:00:00+00:00"}
    out = []
    for r in rows:
        settings = bench_recovery.fit_settings(bench_recovery.spec_fit(num_options=r["K"], **fit))
        values = {k: r[k] for k in ("oracle", "recovery", "labelled", "wall_s", "epochs")}
        out.append(bench_recovery.store_row(r["family"], r["N"], r["T"], r["instance"], settings, values, prov))
    return out


def test_table_only_draws_the_figure_from_the_runs_file_and_fits_nothing(tmp_path):
    from spffo_jax.reporting import store

    runs = tmp_path / "recovery_runs.jsonl"
    # rows of the default fit are the table's; another fit's (a random start) are listed apart
    for r in _store_rows(ROWS) + _store_rows([dict(ROWS[0], recovery=0.2)], init="random", label_warmup_steps=200):
        store.add(runs, r)
    assert bench_recovery.main(["--out", str(tmp_path), "--table-only"]) == 0
    text = (tmp_path / "recovery.md").read_text()
    assert text.startswith("# Option recovery of the default SPFFO fit (`make bench-recovery`)\n\n| row | method |")
    assert "(5 instances;" in text and "Measured: 3/4 (75%)" in text
    assert "- init random, label_warmup_steps 200: 1 instances (commit abc1234; cpu; 2026-12-24)" in text
    assert (tmp_path / "recovery.png").stat().st_size > 10_000
    assert len(store.read(runs)) == len(ROWS) + 1  # nothing was fitted or appended


def test_a_shorter_fit_leaves_the_recovery_table_unchanged(tmp_path):
    """A smoke run of --max-epochs 20 on the same instances: another fit, never the table's."""
    from spffo_jax.reporting import store

    runs = tmp_path / "recovery_runs.jsonl"
    for r in _store_rows(ROWS):
        store.add(runs, r)
    assert bench_recovery.main(["--out", str(tmp_path), "--table-only"]) == 0
    before = (tmp_path / "recovery.md").read_text()
    for r in _store_rows([dict(x, recovery=0.0) for x in ROWS], max_epochs=20):
        store.add(runs, r)
    assert bench_recovery.main(["--out", str(tmp_path), "--table-only"]) == 0
    after = (tmp_path / "recovery.md").read_text()
    assert after.startswith(before.rstrip("\n")) and "Measured: 3/4 (75%)" in after
    assert "- max_epochs 20: 5 instances" in after.split("Other fits")[1]
    # ... and a resumed run counts those instances as not done under the default fit
    done = {(*bench_recovery.cell_key(bench_recovery.flat(r)), r["seeds"][0], bench_recovery.fit_key(r["settings"]))
            for r in store.read(runs)}

    default = (bench_recovery.fit_key(bench_recovery.fit_settings(bench_recovery.spec_fit(num_options=2))),)
    short = (bench_recovery.fit_key(bench_recovery.fit_settings(bench_recovery.spec_fit(num_options=2, max_epochs=20))),)
    cell = ("point_mass", 2, 16, 100, 0)
    assert (*cell, *default) in done and (*cell, *short) in done and default != short


def test_shards_split_the_instances_left_evenly_and_disjointly():
    """A resumed run: the shards together cover exactly the cells not yet done under this
    configuration, each once, and no shard gets more than one instance more than another
    (splitting the whole grid instead left shards idle whose share was done)."""
    todo = [("point_mass", 2, 16, 100, s) for s in range(10)]
    config = (4, "linear_hmm", 1000, 4)
    # Every third cell done, the very ones a split of the whole grid would give shard 0: it would idle.
    done = {(*todo[s], *config) for s in (0, 3, 6, 9)} | {(*todo[1], 4, "random", 200, 4)}  # another config's
    shards = [recovery_schedule.shard_of(todo, done, config, i, 3) for i in range(3)]
    got = [i for shard in shards for i, _ in shard]
    assert sorted(got) == [2, 3, 5, 6, 8, 9]  # 1-based grid indices of the seeds left
    assert all(cell == todo[i - 1] for shard in shards for i, cell in shard)
    assert max(map(len, shards)) - min(map(len, shards)) <= 1


def test_deadline_claims_share_the_instances_in_order_and_skip_what_cannot_finish(tmp_path):
    """Processes of one call claiming from one directory: each instance goes to one of them, in
    the order given (the longest expected first, in the benchmark); one expected to outlast the time left is left for a later call while
    a shorter one is taken; done ones are skipped."""
    config = (4, "linear_hmm", 1000, 4)
    gpu = "NVIDIA H200"
    rows = [dict(ROWS[0], K=3, N=256, T=1000, wall_s=200.0, device=gpu),
            dict(ROWS[0], K=2, N=16, T=1000, wall_s=50.0, device=gpu),
            dict(ROWS[0], K=2, N=16, T=1000, wall_s=70.0, device="cpu")]  # another device's: not used
    assert recovery_schedule.estimate(rows, (3, 256, 1000), gpu, 14) == pytest.approx(400.0)
    assert recovery_schedule.estimate(rows, (5, 256, 1000), gpu, 14) == pytest.approx(400.0 * (5 / 3) ** 0.75)
    assert recovery_schedule.estimate(rows, (2, 16, 1000), gpu, 7) == pytest.approx(75.0)
    assert recovery_schedule.estimate(rows, (2, 16, 1000), "NVIDIA H100", 14) == pytest.approx(100.0)  # any GPU's
    assert recovery_schedule.estimate(rows, (2, 64, 100), gpu, 14) == 0.0  # nothing known: try it
    # A row that timed the whole instance wins over the fit's wall time, scaled by the processes.
    timed = [*rows, dict(rows[1], K=3, wall_s=60.0, elapsed_s=140.0, processes=14)]
    assert recovery_schedule.estimate(timed, (3, 16, 1000), gpu, 7) == pytest.approx(70.0)
    assert recovery_schedule.estimate(timed, (2, 16, 1000), gpu, 14) == pytest.approx(140.0 * (2 / 3) ** 0.75)
    # ... but only one timed under the same sharing of the GPU (MPS or time-sliced).
    mps = [*rows, dict(rows[1], K=3, wall_s=60.0, elapsed_s=40.0, processes=14, sharing="mps")]
    assert recovery_schedule.estimate(mps, (3, 16, 1000), gpu, 7, "mps") == pytest.approx(20.0)
    # Untimed under this sharing: the fit's wall time, from time-sliced rows (the factor's), not the MPS row,
    assert recovery_schedule.estimate(mps, (3, 16, 1000), gpu, 7) == pytest.approx(50.0 * 1.5 ** 0.75 * 1.5)
    # ... which counts only where nothing else is known.
    only_mps = [{key: v for key, v in mps[-1].items() if key != "elapsed_s"}]
    assert recovery_schedule.estimate(only_mps, (3, 16, 1000), gpu, 7) == pytest.approx(60.0 * 1.5)
    todo = [("point_mass", 5, 256, 1000, 0), ("point_mass", 2, 16, 1000, 0), ("point_mass", 3, 256, 1000, 0),
            ("point_mass", 2, 16, 1000, 1), ("point_mass", 2, 16, 1000, 2)]
    cost = {item: recovery_schedule.estimate(rows, item[1:4], gpu, 14) for item in todo}
    done = {(*todo[3], *config)}
    got = [recovery_schedule.claim_next(todo, done, config, tmp_path, 500.0, cost) for _ in range(4)]
    # 5 x 256 x 1000 (about 585 s) does not fit in 500 s: the next ones are taken, #1 is done.
    assert got == [todo[1], todo[2], todo[4], None]
    assert recovery_schedule.claim_next(todo, set(), config, tmp_path, 1000.0, cost) == todo[0]  # time enough
    assert recovery_schedule.claim_next(todo, set(), config, tmp_path, 1000.0, cost) == todo[3]  # the rest taken


@pytest.mark.parametrize("config, says", [('{"bogus": 1}', "bogus"), ('{"num_options": 3}', "set by the grid"),
                                          ("[1]", "JSON object"), ('{"min_std": -1}', "min_std"), ("{init", "--config")])
def test_a_bad_config_is_an_error_before_any_instance_runs(tmp_path, capsys, config, says):
    with pytest.raises(SystemExit):
        bench_recovery.main(["--out", str(tmp_path), "--grid", "smoke", "--config", config])
    assert says in capsys.readouterr().err and not (tmp_path / "recovery_runs.jsonl").exists()


def test_a_candidate_configs_instances_are_its_own_fit_counted_apart(tmp_path, monkeypatch):
    """--config's fields reach the instance's fit and its stored settings; the table keeps the
    default fit's rows, and the candidate is counted against the goal in its own line."""
    from spffo_jax.reporting import store

    candidate = {"init": "linear_hmm", "min_std": 0.2, "decision_thresholds": [0.2, 0.5]}
    fitted = []

    def run_instance(f, k, n, t, s, restarts, max_epochs, init, fields):
        cfg = bench_recovery.fit_config(k, restarts, max_epochs, init, fields)
        fitted.append(cfg)
        return _store_rows([dict(ROWS[0], K=k, N=n, T=t, instance=s, recovery=0.95)], **fields)[0]

    monkeypatch.setattr(bench_recovery, "run_instance", run_instance)
    runs = tmp_path / "recovery_runs.jsonl"
    for r in _store_rows(ROWS):
        store.add(runs, r)
    assert bench_recovery.main(["--out", str(tmp_path), "--grid", "smoke", "--families", "point_mass",
                                "--config", json.dumps(candidate)]) == 0
    assert [(c.init, c.min_std, tuple(c.decision_thresholds), c.num_options) for c in fitted] == [
        ("linear_hmm", 0.2, (0.2, 0.5), 2)]
    text = (tmp_path / "recovery.md").read_text()
    assert "Measured: 3/4 (75%)" in text  # the default fit's rows alone
    assert "- decision_thresholds [0.2, 0.5], init linear_hmm, min_std 0.2: 1 instances" in text.split("Other fits")[1]
