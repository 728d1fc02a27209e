"""The run store (spffo_jax/reporting/store.py): rows, keys, cells named by a spec, and what a
table may show of them."""

import json

import pytest

from spffo_jax.reporting import render, store

DEFAULTS = {"max_epochs": 1000, "restarts": 4, "init": "linear_hmm"}
SPEC = {"title": "T", "rows": [{"row": "A", "method": "a"}, {"row": "A long", "method": "a", "settings": {"max_epochs": 3000}}],
        "columns": ["x", {"column": "y (short)", "task": "y", "settings": {"restarts": 1}}],
        "seeds": [0, 1, 2], "episodes": 8}


def _row(task="x", seeds=(0, 1, 2), values=None, episodes=8, **settings):
    seeds = list(seeds)
    return {"method": "a", "task": task, "settings": {**DEFAULTS, **settings}, "data": {"x.npz": "abc"},
            "episodes": episodes, "seeds": seeds, "values": {"r": values or [float(s) for s in seeds]},
            "commit": "abc1234", "device": "cpu", "date": "2026-12-24T00:00:00+00:00", "provenance": "measured"}


def _cells():
    return store.cells(SPEC, lambda method, task: DEFAULTS, data_of=lambda method, task: {"x.npz": "abc"})


def _sel(rows, row="A", column="x"):
    return store.select_all(rows, _cells())[(row, column)]


def test_a_spec_names_each_cells_configuration_and_the_rows_overrides():
    cells = {(c.row, c.column): c for c in _cells()}
    assert cells[("A", "x")].settings == DEFAULTS and cells[("A", "x")].overrides == {}
    assert cells[("A long", "y (short)")].task == "y"
    assert cells[("A long", "y (short)")].overrides == {"max_epochs": 3000, "restarts": 1}
    lines = render.definitions(SPEC, _cells())
    assert "| A long | a | x: max_epochs 3000; y (short): max_epochs 3000, restarts 1 |" in lines
    assert any("seeds 0-2 x 8 evaluation episodes per seed" in x and render.STD_NOTE in x for x in lines)


def test_a_smoke_run_with_other_settings_is_another_row_and_changes_no_cell():
    full = _row(values=[1.0, 2.0, 3.0])
    smoke = _row(values=[-50.0, -50.0, -50.0], max_epochs=20)  # as many seeds, later in the file
    before, after = _sel([full]), _sel([full, smoke])
    assert after.values("r") == before.values("r") == [1.0, 2.0, 3.0] and after.complete
    assert store.unmatched([full, smoke], [after]) == [smoke]
    line, = render.others([smoke], _cells(), lambda r: f"{r['method']} on {r['task']}")
    assert "differs from T's A in max_epochs 20 (1000)" in line and "commit abc1234" in line


def test_a_default_given_explicitly_lands_in_the_same_cell_as_one_omitted():
    explicit = _row(seeds=(0,), values=[1.0])
    omitted = dict(_row(seeds=(1, 2), values=[2.0, 3.0]), settings={"restarts": 4})  # the rest left to the defaults
    assert store.key(explicit, 0, DEFAULTS) == store.key({**omitted, "seeds": [0]}, 0, DEFAULTS)
    assert store.key(dict(explicit, settings={**DEFAULTS, "max_epochs": 1000.0}), 0) == store.key(explicit, 0)
    sel = _sel([explicit, omitted])
    assert sel.values("r") == [1.0, 2.0, 3.0] and sel.complete


def test_a_row_from_before_a_default_changed_keeps_the_former_default():
    """A row omits a setting that did not exist when it ran; where that setting's default has
    changed since (store.FORMER_DEFAULTS: init was "linear_hmm"), the row ran at the former value.
    So it fills no cell of today's default, and does fill the cell that names the former value."""
    today = {**DEFAULTS, "init": "auto"}
    old = dict(_row(), settings={"max_epochs": 1000, "restarts": 4})  # stored before `init` existed
    spec = {**SPEC, "rows": [{"row": "A", "method": "a"}, {"row": "A, former start", "method": "a",
                                                        "settings": {"init": "linear_hmm"}}]}
    cells = store.cells(spec, lambda method, task: today, data_of=lambda method, task: {"x.npz": "abc"})
    sel = store.select_all([old], cells)
    assert sel[("A", "x")].values("r") == [] and sel[("A, former start", "x")].values("r") == [0.0, 1.0, 2.0]
    assert store.key(old, 0, today) == store.key(dict(old, settings={**today, "init": "linear_hmm"}), 0)
    assert "init" not in store.fill({"restarts": 1}, {"restarts": 4})  # only the method's own settings


def test_a_seed_measured_again_keeps_its_later_line_and_commit_is_not_keyed():
    first, again = _row(values=[1.0, 2.0, 3.0]), dict(_row(seeds=(0,), values=[9.0]), commit="def5678")
    sel = _sel([first, again])
    assert sel.values("r") == [9.0, 2.0, 3.0] and [r["commit"] for r in sel.rows] == ["def5678", "abc1234"]
    assert render.provenance(sel.rows).startswith("commit abc1234, def5678; cpu")


def test_a_cell_with_too_few_seeds_or_other_episodes_is_marked_with_its_size():
    short = _sel([_row(seeds=(0, 1), values=[1.0, 3.0])])
    assert not short.complete and short.size == "2 x 8"
    assert render.marked(short, render.fmt(short.stat("r"))) == "2.0 ± 1.0 (2 x 8)"  # ddof 0: the population std
    other = _sel([_row(episodes=256)])  # no row of the spec's 8 episodes: the one there is, marked
    assert not other.complete and other.size == "3 x 256"
    mixed = _sel([_row(episodes=256), _row(seeds=(0,), values=[5.0])])  # never mixed: the spec's episodes win
    assert mixed.episodes == 8 and mixed.values("r") == [5.0]


def test_a_dataset_of_unknown_checksum_fills_no_cell():
    unknown = dict(_row(), data={"x.npz": None})
    assert not _sel([unknown]).members
    cells = store.cells(SPEC, lambda m, t: DEFAULTS, data_of=lambda m, t: {"x.npz": None})
    assert not store.select([unknown], cells[0]).members  # not even against another unknown one


def test_no_typed_in_value_renders_as_measured(tmp_path):
    typed = {**_row(), "values": {}, "provenance": "typed_in", "source": "typed in from an older table"}
    path = tmp_path / "t.jsonl"
    store.add(path, typed)
    sel = _sel(store.read(path))
    assert not sel.members and sel.typed_in == [typed] and sel.stat("r") is None
    with pytest.raises(store.StoreError, match="a typed-in row holds no numbers"):
        store.add(path, {**typed, "values": {"r": [1.0, 2.0, 3.0]}})
    with pytest.raises(store.StoreError, match="must say where it came from"):
        store.validate({**typed, "source": ""})


def test_a_corrupt_row_is_one_line_naming_the_file_and_line(tmp_path):
    path = tmp_path / "runs.jsonl"
    store.add(path, _row())
    with open(path, "a") as f:
        f.write(json.dumps({**_row(), "values": {"r": [1.0]}}) + "\n")
    with pytest.raises(store.StoreError) as err:
        store.read(path)
    assert str(err.value) == f"{path} line 2: values['r'] has 1 values for 3 seeds"
    path.write_text(json.dumps(_row()) + "\n{not json\n" + json.dumps(_row()) + "\n")
    with pytest.raises(store.StoreError, match=r"runs.jsonl line 2: not JSON"):
        store.read(path)
    path.write_text(json.dumps({k: v for k, v in _row().items() if k != "commit"}) + "\n")
    with pytest.raises(store.StoreError, match=r"line 1: no 'commit'"):
        store.read(path)


def test_a_line_cut_by_a_kill_is_skipped_and_the_next_add_drops_it(tmp_path, capsys):
    path = tmp_path / "runs.jsonl"
    store.add(path, _row())
    with open(path, "a") as f:
        f.write(json.dumps(_row())[:40])  # a writer killed mid-line
    assert len(store.read(path)) == 1 and "skipping an unfinished last line" in capsys.readouterr().err
    store.add(path, _row(seeds=(5,)))
    assert [r["seeds"] for r in store.read(path)] == [[0, 1, 2], [5]]


def test_a_row_from_before_the_three_way_split_names_its_one_held_out_split_in_todays_terms(tmp_path):
    """Before the three-way split a row's `test_fraction` was the held-out fifth that chose the
    epoch and restart (today's validation_fraction) and there was no test split: read so, it fills
    the cells of a spec naming that split and none of today's defaults, whose test_fraction means
    another thing."""
    defaults = {**DEFAULTS, "validation_fraction": 0.2, "test_fraction": 0.2}
    old = _row(test_fraction=0.2)
    assert store.validate(old)["settings"]["validation_fraction"] == 0.2
    assert store.validate(old)["settings"]["test_fraction"] == 0
    store.add(tmp_path / "s.jsonl", old)
    stored, = store.read(tmp_path / "s.jsonl")
    today = store.cells({**SPEC, "settings": {}}, lambda m, t: defaults, data_of=lambda m, t: {"x.npz": "abc"})
    legacy = store.cells({**SPEC, "settings": dict(store.LEGACY_SPLIT)}, lambda m, t: defaults,
                         data_of=lambda m, t: {"x.npz": "abc"})
    assert not store.select_all([stored], today)[("A", "x")].rows
    assert store.select_all([stored], legacy)[("A", "x")].rows == [stored]
    new = _row(validation_fraction=0.2, test_fraction=0.2)  # made today: left as it is
    assert store.validate(new)["settings"] == new["settings"]
    assert store.select_all([new], today)[("A", "x")].rows == [new]


def test_a_commit_named_by_the_caller_is_the_one_recorded(monkeypatch):
    """A device machine may hold an older .git than the tree it runs: SPFFO_COMMIT wins."""
    from spffo_jax.evaluation import summary

    here = summary.commit()
    summary.commit.cache_clear()  # cached per process: the variable is set before it starts
    monkeypatch.setenv("SPFFO_COMMIT", "abc1234")
    assert summary.commit() == "abc1234" and summary.provenance()["commit"] == "abc1234"
    summary.commit.cache_clear()
    monkeypatch.delenv("SPFFO_COMMIT")
    assert summary.commit() == here
