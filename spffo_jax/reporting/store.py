"""The one run store that every results table reads: append-only JSONL rows, their keys, and
the cells a table's spec names.

A **row** is one run of one configuration on one or more seeds (one JSON object per line):

    method, task     what ran and on what (a method key, or a table's row name where the
                     experiment names its rows so: the staged tasks)
    settings         every setting that changes the result, as the fit saw it
    data             {file name: sha256} of the datasets it read ({} for generated problems)
    episodes         evaluation episodes per seed (null where nothing is rolled out)
    seeds            the seeds (or instances) it ran
    values           {name: [one value per seed]}
    commit, device, date, run     where and when (commit null only where the run never said)
    provenance       "measured", or "typed_in": a number copied from an older table with no
                     run behind it; such a row holds no number at all, only its `source`
    source, extra, summary        optional: how the row came here; what the reports show
                     beside the values (curves, gait reports); for rows migrated from a table
                     that kept only {"mean", "std"}, those (never per-seed values made up)

The **key** of a measurement is the canonical JSON (sorted keys, numbers as numbers, the
method's defaults filled in, so a default given explicitly equals a default omitted) of
method, task, settings, data and episodes, plus its seed. The commit is recorded beside it,
not in it: a seed measured again under one key keeps its latest line (a later commit of the
same configuration).

A **spec** names a table's cells: which (method, settings that differ from the defaults)
makes each row, the columns (tasks, or grid points with settings of their own), and the
seeds x episodes every cell needs. `select` returns, per cell, only the measurements whose
key is the cell's; a row with other settings stays another row (`unmatched`), listed below
the table, and a cell with fewer seeds or other episodes is marked with its seeds x episodes
(render.py: what every report prints of them).
"""

from __future__ import annotations

import dataclasses
import fcntl
import functools
import json
import sys
from pathlib import Path
from typing import Callable

import numpy as np


class StoreError(ValueError):
    """A row that is not a row, or a spec that is not a spec: one line, naming file and line."""


#: Every table prints mean ± std over seeds with this ddof: the population standard deviation
#: (render.STD_NOTE says so in each table's header).
DDOF = 0

PROVENANCE = ("measured", "typed_in")
REQUIRED = {"method": str, "task": str, "settings": dict, "seeds": list, "values": dict, "device": str, "date": str,
            "provenance": str}
OPTIONAL = {"data": dict, "episodes": (int, type(None)), "run": (str, type(None)), "source": str, "extra": dict,
            "summary": dict}


def one_line_errors(main: Callable) -> Callable:
    """A command's main that answers a StoreError with its one line and exit code 2, not a traceback."""
    @functools.wraps(main)
    def wrapped(*args, **kwargs):
        try:
            return main(*args, **kwargs)
        except StoreError as e:
            print(f"StoreError: {e}", file=sys.stderr)
            return 2
    return wrapped


#: The split every result before the three-way split (commit 9bd1e21, 2026-12-24) was made with: one
#: held-out fifth that drove early stopping, the restart choice and the report, which their
#: settings call `test_fraction`, and no test split. The specs whose cells are still those rows
#: name it, so that no row of the old split fills a cell of the new defaults, nor the reverse.
LEGACY_SPLIT = {"validation_fraction": 0.2, "test_fraction": 0}


def upgrade_split(settings: dict) -> dict:
    """The settings of a fit made before the three-way split in today's names: its held-out
    `test_fraction` was what `validation_fraction` is now, and it held out no test split."""
    if "test_fraction" in settings and "validation_fraction" not in settings:
        return {**settings, "validation_fraction": settings["test_fraction"], "test_fraction": 0}
    return settings


def validate(row) -> dict:
    """`row` if it is a row (a fit's settings from before the three-way split in today's names,
    ``upgrade_split``); StoreError saying what is wrong otherwise."""
    if not isinstance(row, dict):
        raise StoreError(f"a row is a JSON object, not {type(row).__name__}")
    for name, kind in REQUIRED.items():
        if name not in row:
            raise StoreError(f"no {name!r}")
        if not isinstance(row[name], kind) or isinstance(row[name], bool):
            raise StoreError(f"{name!r} is {type(row[name]).__name__}, not {kind.__name__}")
    for name, kind in OPTIONAL.items():
        if name in row and not isinstance(row[name], kind) or isinstance(row.get(name), bool):
            raise StoreError(f"{name!r} is {type(row[name]).__name__}")
    if "commit" not in row or not isinstance(row["commit"], (str, type(None))):
        raise StoreError("no 'commit' (a string, or null where the run did not record one)")
    if row["provenance"] not in PROVENANCE:
        raise StoreError(f"provenance {row['provenance']!r} is not one of {', '.join(PROVENANCE)}")
    seeds = row["seeds"]
    if not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds) or len(set(seeds)) != len(seeds):
        raise StoreError(f"seeds {seeds!r} are not distinct integers")
    for name, v in row["values"].items():
        if not isinstance(v, list) or len(v) != len(seeds):
            raise StoreError(f"values[{name!r}] has {len(v) if isinstance(v, list) else 'no list of'} values "
                             f"for {len(seeds)} seeds")
    for name, s in row.get("summary", {}).items():
        if not (isinstance(s, dict) and {"mean", "std"} <= set(s)):
            raise StoreError(f"summary[{name!r}] is not {{'mean', 'std'}}")
    if row["provenance"] == "typed_in":
        if not row.get("source"):
            raise StoreError("a typed-in row must say where it came from ('source')")
        if row["values"] or row.get("summary"):
            raise StoreError("a typed-in row holds no numbers: they were not measured here")
    elif not row["values"] and not row.get("summary"):
        raise StoreError("a measured row without values")
    if isinstance(row.get("settings"), dict):
        row = {**row, "settings": upgrade_split(row["settings"])}
    return row


def read(path) -> list[dict]:
    """Every row of `path` in file order ([] where there is no file). A last line with no newline
    that is not JSON is a write cut by a kill: skipped with a warning (the next `add` drops it);
    any other bad line is a StoreError naming file and line."""
    path = Path(path)
    if not path.exists():
        return []
    lines = path.read_text().split("\n")
    rows = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as e:
            if n == len(lines):
                print(f"{path} line {n}: skipping an unfinished last line ({len(line)} characters)", file=sys.stderr)
                continue
            raise StoreError(f"{path} line {n}: not JSON ({e.msg}, column {e.colno})") from None
        try:
            rows.append(validate(row))
        except StoreError as e:
            raise StoreError(f"{path} line {n}: {e}") from None
    return rows


def add(path, row: dict) -> dict:
    """Append `row` (validated) to `path`, under a lock, so that processes sharing one store
    append whole lines; a line cut by a killed writer before it is dropped first."""
    try:
        row = validate(row)
    except StoreError as e:
        raise StoreError(f"{path}: refusing a row of {row.get('method')} on {row.get('task')}: {e}") from None
    line = (json.dumps(row, sort_keys=True) + "\n").encode()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+b") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        end = f.seek(0, 2)
        if end:
            f.seek(end - 1)
            if f.read(1) != b"\n":
                f.seek(0)
                f.truncate(f.read().rfind(b"\n") + 1)
        f.write(line)
        f.flush()
    return row


def canonical(value):
    """`value` as the key compares it: dicts with sorted keys, tuples as lists, a float with an
    integer value as that integer (a dwell of 1000.0 steps is 1000)."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, float, np.integer, np.floating)):
        v = float(value)
        return int(v) if v.is_integer() else v
    if isinstance(value, dict):
        return {str(k): canonical(v) for k, v in sorted(value.items())}
    if isinstance(value, (list, tuple)):
        return [canonical(v) for v in value]
    raise StoreError(f"{value!r} is not a setting JSON can hold")


#: Settings whose default has changed, with the value they had before: a row stored before a
#: setting existed omits it and ran as that value, not as today's default. SPFFO's start, std
#: floor, pieces and restart score became init "auto", min_std 0.3, train_window "auto",
#: decision thresholds (0.3, 0.6) and decision_weight 0.5 on 2026-12-25; every row that omits
#: one of them ran before it existed, at the value below.
FORMER_DEFAULTS = {"init": "linear_hmm", "min_std": None, "train_window": None, "decision_thresholds": [0.2, 0.45],
                   "decision_weight": None}


def fill(settings: dict, defaults: dict) -> dict:
    """A row's `settings` with what it omits filled in: FORMER_DEFAULTS where the method has the
    setting (the row predates it), else the method's `defaults`."""
    return {**defaults, **{k: v for k, v in FORMER_DEFAULTS.items() if k in defaults}, **settings}


def configuration(row: dict, defaults: dict | None = None) -> dict:
    """What a row's result depends on besides its seed, the `defaults` filled in (`fill`)."""
    return canonical({"method": row["method"], "task": row["task"], "settings": fill(row["settings"], defaults or {}),
                      "data": row.get("data", {}), "episodes": row.get("episodes")})


def key(row: dict, seed: int, defaults: dict | None = None) -> str:
    """The key of one seed's measurement in `row`: canonical JSON of its configuration and seed."""
    return json.dumps({**configuration(row, defaults), "seed": seed}, sort_keys=True, separators=(",", ":"))


# --------------------------------------------------------------------------- specs and cells


@dataclasses.dataclass(frozen=True)
class Cell:
    """One cell of a table: the configuration it shows and the seeds x episodes it needs."""

    row: str
    column: str
    method: str
    task: str
    settings: dict  # complete, canonical
    defaults: dict  # the method's defaults on this task, which fill what a stored row omits
    data: dict
    seeds: tuple | None  # None: every seed stored
    episodes: int | None
    table: str = ""  # the spec's title, for the lines that name a cell outside its table

    @property
    def overrides(self) -> dict:
        """The settings of this cell that differ from the method's defaults."""
        return differences(self.settings, self.defaults)


def columns_of(spec: dict) -> list[dict]:
    """A spec's columns as {"column", "task", "settings"} (a plain string is a task)."""
    return [{"column": c, "task": c, "settings": {}} if isinstance(c, str) else
            {"task": c.get("task"), "settings": {}, **c} for c in spec["columns"]]


def cells(spec: dict, defaults_of: Callable[[str, str], dict],
          settings_of: Callable[[str, str, dict], dict] | None = None,
          data_of: Callable[[str, str], dict] = lambda method, task: {}) -> list[Cell]:
    """Every cell of `spec`, in row-major order. `defaults_of(method, task)`: the method's complete
    default settings; `settings_of(method, task, overrides)`: the complete settings a cell's
    overrides (the spec's, its column's, its row's) make, by default the defaults updated;
    `data_of(method, task)`: the dataset checksums the cell needs."""
    settings_of = settings_of or (lambda method, task, over: {**defaults_of(method, task), **over})
    out = []
    for r in spec["rows"]:
        for col in columns_of(spec):
            if "columns" in r and col["column"] not in r["columns"]:
                continue
            task = r.get("task", col["task"])
            over = {**spec.get("settings", {}), **col["settings"], **r.get("settings", {})}
            out.append(Cell(r["row"], col["column"], r["method"], task, canonical(settings_of(r["method"], task, over)),
                            canonical(defaults_of(r["method"], task)), canonical(data_of(r["method"], task)),
                            None if spec.get("seeds") is None else tuple(spec["seeds"]), spec.get("episodes"),
                            spec.get("title", "")))
    return out


@dataclasses.dataclass
class Selection:
    """The measurements of one cell: per seed, the row that holds it."""

    cell: Cell
    members: dict  # seed -> row, in seed order
    episodes: int | None
    typed_in: list  # typed-in rows of the cell's method and task (no numbers: "not rerun")

    @property
    def seeds(self) -> list[int]:
        return list(self.members)

    @property
    def rows(self) -> list[dict]:
        """The distinct rows behind the cell, in the order of their first seed."""
        out = []
        for r in self.members.values():
            if not any(r is o for o in out):
                out.append(r)
        return out

    @property
    def complete(self) -> bool:
        want = self.cell.seeds
        return bool(self.members) and (want is None or set(self.members) == set(want)) and \
            (self.cell.episodes is None or self.episodes == self.cell.episodes)

    @property
    def size(self) -> str:
        """"5 x 64": seeds x episodes per seed (seeds alone where nothing was rolled out)."""
        return f"{len(self.members)}" + ("" if self.episodes is None else f" x {self.episodes}")

    def values(self, name: str) -> list:
        """One value per seed (None where that seed's row lacks it)."""
        out = []
        for seed, r in self.members.items():
            v = r["values"].get(name)
            out.append(None if v is None else v[r["seeds"].index(seed)])
        return out

    def stat(self, name: str) -> dict | None:
        """{"mean", "std", "n", "of"} over the seeds that have the value; a row migrated with its
        summary alone gives that. None where no seed has it."""
        vals = [v for v in self.values(name) if v is not None]
        if vals:
            return {**mean_std(vals), "n": len(vals), "of": len(self.members)}
        rows = self.rows
        if len(rows) == 1 and name in rows[0].get("summary", {}):
            s = rows[0]["summary"][name]  # "n": the seeds that had the value, where fewer than the row's
            return {"mean": float(s["mean"]), "std": float(s["std"]), "n": int(s.get("n", len(self.members))),
                    "of": len(self.members)}
        return None


def mean_std(values) -> dict:
    """{"mean", "std"} with the tables' DDOF."""
    v = np.asarray(values, dtype=float)
    return {"mean": float(v.mean()), "std": float(v.std(ddof=DDOF))}


def _matches(row: dict, cell: Cell) -> bool:
    """The row's configuration is the cell's; a dataset whose checksum is unknown (not recorded,
    or a file not here) matches none, not even another unknown one."""
    return row["method"] == cell.method and row["task"] == cell.task and None not in cell.data.values() and \
        canonical(fill(row["settings"], cell.defaults)) == cell.settings and canonical(row.get("data", {})) == cell.data


def select(rows: list[dict], cell: Cell) -> Selection:
    """The cell's measurements: the measured rows whose configuration is the cell's, of one
    episode count (the spec's where stored, else the one with most of the cell's seeds), a
    seed measured twice keeping its later line. Typed-in rows of the same method and task whose
    few known settings are the cell's come apart, for the table to say "not rerun"."""
    typed = [r for r in rows if r["provenance"] == "typed_in" and (r["method"], r["task"]) == (cell.method, cell.task)
             and all(cell.settings.get(k) == v for k, v in canonical(r["settings"]).items())]
    mine = [r for r in rows if r["provenance"] == "measured" and _matches(r, cell)]
    by_episodes: dict = {}
    for r in mine:
        for s in r["seeds"]:
            if cell.seeds is None or s in cell.seeds:
                by_episodes.setdefault(r.get("episodes"), {})[s] = r  # later lines win
    if not by_episodes:
        return Selection(cell, {}, cell.episodes, typed)
    episodes = cell.episodes if cell.episodes in by_episodes else \
        max(by_episodes, key=lambda e: (len(by_episodes[e]), -1 if e is None else e))
    members = dict(sorted(by_episodes[episodes].items()))
    return Selection(cell, members, episodes, typed)


def select_all(rows: list[dict], table_cells: list[Cell]) -> dict:
    """{(row, column): Selection} of every cell."""
    return {(c.row, c.column): select(rows, c) for c in table_cells}


def unmatched(rows: list[dict], selections) -> list[dict]:
    """The measured rows no cell of these selections uses: another configuration, or a seed or
    episode count no cell counts."""
    used = {id(r) for sel in selections for r in sel.members.values()}
    return [r for r in rows if r["provenance"] == "measured" and id(r) not in used]


def differences(settings: dict, reference: dict) -> dict:
    """{name: value} of `settings` that differ from `reference` (names it lacks included)."""
    a, b = canonical(settings), canonical(reference)
    return {k: a[k] for k in sorted(a) if k not in b or a[k] != b[k]}
