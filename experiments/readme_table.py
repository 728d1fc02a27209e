"""README.md's results table and speed lines, read from the results files they cite.

    python experiments/readme_table.py --readme README.md           # rewrite the two blocks (make readme-table)
    python experiments/readme_table.py --readme README.md --check   # exit 1 if they are stale

Each row names its files and takes every number it prints from them, so the README cannot
drift from results/: the block between ``<!-- results:begin -->`` and ``<!-- results:end -->``
(and the speed lines between ``<!-- speed:begin -->`` and ``<!-- speed:end -->``) is this
script's output, and tests/test_readme.py fails when it is not, or when a number in it is not
in the file its row cites. Which method leads a task is computed here too (the largest mean
return, the smallest fidelity distance, the best option accuracy), not typed in. The files' own
tables print mean ± population std (ddof 0) over seeds; the rows copy their cells, with the
seeds x episodes a cell carries where they are not its spec's ('1521.0 ± 8.8 (5 x 256)').

The numbers come from the reports the results commands write (table2.md, biped.md, stages.md,
recovery.md, restarts.md, default_seeds.md, the bench files), each opening with its
row-definition table (row, method, settings that differ from the defaults) and its spec's
"Every cell needs seeds ... x N evaluation episodes" line, which the rows read too; a number the
reports round beyond use (the biped's per-seed Table 1 share) is read from its row of the run
store (table2_runs.jsonl, through spffo_jax.reporting.store).
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path
from typing import NamedTuple

ROOT = Path(__file__).resolve().parents[1]
BLOCKS = {"results": ("<!-- results:begin -->", "<!-- results:end -->"),
          "speed": ("<!-- speed:begin -->", "<!-- speed:end -->")}
LOCOMOTION = ("biped", "ant", "halfcheetah")
STAGED = ("patrol", "cue", "patrol_signal")
DEFAULT = "SPFFO"
TUNED = "SPFFO (decision-point start, std floor)"
LIBRARY = "SPFFO (library defaults)"  # experiments/stages.py: spffo.fit with Config() as it is
GRU = "BC with memory (GRU, reference)"
NUMBER = re.compile(r"-?\d+(?:\.\d+)?")


class Table(NamedTuple):
    """One markdown table: the heading above it, its header and its rows (cells stripped of **)."""

    heading: str
    header: list
    rows: list

    def row(self, first: str) -> dict:
        for r in self.rows:
            if r[0] == first:
                return dict(zip(self.header, r))
        raise KeyError(f"no row {first!r} in the table under {self.heading!r}")

    def column(self, name: str) -> dict:
        """{first cell: cell of `name`} over the rows; of rows with one name the first, as `row`
        (biped.md lists a method's Table 2 run first and its runs of other settings after it)."""
        i = self.header.index(name)
        out = {}
        for r in self.rows:
            out.setdefault(r[0], r[i])
        return out


def _cells(line: str) -> list:
    return [c.strip().replace("**", "").strip() for c in line.strip().strip("|").split("|")]


def tables(path: Path) -> list:
    lines, out, heading = path.read_text().splitlines(), [], ""
    i = 0
    while i < len(lines):
        if lines[i].startswith("#"):
            heading = lines[i].lstrip("#").strip()
        if lines[i].startswith("|") and i + 1 < len(lines) and lines[i + 1].startswith("|---"):
            header, rows, i = _cells(lines[i]), [], i + 2
            while i < len(lines) and lines[i].startswith("|"):
                rows.append(_cells(lines[i]))
                i += 1
            out.append(Table(heading, header, rows))
            continue
        i += 1
    return out


def table(path: Path, heading: str = "", columns=()) -> Table:
    """The first table of `path` under a heading that contains `heading`, with every one of `columns`."""
    for t in tables(path):
        if heading in t.heading and all(c in t.header for c in columns):
            return t
    raise LookupError(f"{path}: no table under a heading with {heading!r} and columns {list(columns)}")


def mean(cell: str) -> float | None:
    m = NUMBER.search(cell)
    return None if m is None else float(m.group())


def _short(cell: str) -> str:
    """A cell's mean ± std, without what follows ('(1 of 2 seeds)', '(5 x 256)')."""
    return cell.split(" (")[0]


def _size(cell: str) -> str | None:
    """A cell's own seeds x episodes, '5 x 256', where it is not its spec's (None where it is)."""
    m = re.search(r"\((\d+ x \d+)\)$", cell)
    return None if m is None else m.group(1)


def _files(*names: str) -> str:
    return ", ".join(f"`results/{n}`" for n in names)


def _count(seeds: str) -> int:
    """How many seeds '0-4' or '0, 1' names."""
    n = 0
    for part in seeds.split(","):
        a, _, b = part.strip().partition("-")
        n += int(b) - int(a) + 1 if b else 1
    return n


def needs(path: Path, nth: int = 0) -> tuple:
    """(seeds, episodes) that the `nth` spec of a report asks of every cell: its row-definition
    table's 'Every cell needs seeds 0-4 x 64 evaluation episodes per seed'."""
    found = re.findall(r"Every cell needs seeds ([\d, -]+?) x (\d+) evaluation episodes", path.read_text())
    seeds, episodes = found[nth]
    return _count(seeds), int(episodes)


def _setting(path: Path, row: str, name: str) -> str:
    """The value of setting `name` in a row of a report's row-definition table."""
    how = table(path, columns=("row", "method", "settings that differ from the method's defaults")).row(row)
    return re.search(rf"\b{name} (\S+?)[,;]?(?: |$)", how["settings that differ from the method's defaults"]).group(1)


# --------------------------------------------------------------------------------- the rows
def _store_row(results: Path, method: str, task: str, run: str, episodes: int) -> dict:
    """The run store's row of `run` with `episodes` per seed (table2_runs.jsonl, read through
    spffo_jax.reporting.store): a run directory rerun with other settings holds two rows."""
    from spffo_jax.reporting import store

    (row,) = [r for r in store.read(results / "table2_runs.jsonl")
              if (r["method"], r["task"], r.get("run"), r["episodes"]) == (method, task, run, episodes)]
    return row


def biped_walk(results: Path) -> tuple:
    """SPFFO's biped run with the most seeds in biped.md: its gait (the per-seed Table 1 share from
    its store row) and its return, with the settings in which it differs from Table 2's SPFFO
    (the store row's against `cells.defaults`), since a 1-seed `make train` run may share the
    report with a 5-seed sweep of other settings."""
    from spffo_jax.reporting import cells, render, store

    t = table(results / "biped.md", columns=("fall-free", "speed / expert"))
    rows = [dict(zip(t.header, r)) for r in t.rows if r[0] == DEFAULT]

    def size_of(row):  # "5 x 64", the seeds x episodes of its return
        return row["seeds x episodes (return; gait)"].split(";")[0]

    defaults = cells.defaults("spffo", "biped")

    def described(row):  # (its store row, the settings in which it differs from Table 2's SPFFO)
        got = _store_row(results, "spffo", "biped", row["run"].strip("`"), int(size_of(row).split(" x ")[1]))
        return got, store.differences(store.fill(got["settings"], defaults), {**defaults, **cells.TABLE2["settings"]})

    # most seeds, then episodes, then the run at today's settings
    r, stored, diff = max(((row, *described(row)) for row in rows),
                          key=lambda d: (*(int(x) for x in size_of(d[0]).split(" x ")), not d[2]))
    size = size_of(r)
    gait = stored["extra"]["gait"]
    kept = gait["table1_within_fraction"]["per_seed"]
    how = render.describe(diff) if diff else ""
    return (f"biped, SPFFO{f' at {how}' if how else ''} ({size.split(' x ')[0]} seeds x {gait['episodes_per_seed']} episodes)",
            f"fall-free {r['fall-free']}, speed / expert {r['speed / expert']}, Table 1 on "
            f"{100 * min(kept):.3f}-{100 * max(kept):.3f}% of steps; return {r['return']} ({size})",
            _files("biped.md", "table2_runs.jsonl"))


def returns(results: Path) -> tuple:
    """Table 2's return: which tasks have cells, of what seeds x episodes, who leads; the tasks
    whose cells are all typed in ('not rerun'); whether SPFFO has a cell."""
    path = results / "table2.md"
    t = table(path, heading="Table 2", columns=LOCOMOTION)
    seeds, episodes = needs(path)
    spec = f"{seeds} x {episodes}"
    measured = [task for task in t.header[1:] if any(mean(c) is not None for c in t.column(task).values())]
    only = " only," if len(measured) == 1 else ""
    parts, spffo = [], []
    for task in t.header[1:]:
        col = t.column(task)
        got = {m: c for m, c in col.items() if mean(c) is not None}
        if got:
            lead = max(got, key=lambda m: mean(got[m]))
            other = [_size(c) for c in got.values() if _size(c) not in (None, spec)]
            apart = ", ".join(f"{other.count(z)} at {z}" for z in sorted(set(other)))  # cells off the spec's size
            parts.append(f"{task}{only} {len(got)}{f' ({apart})' if apart else ''}: {lead} {got[lead]}")
            spffo += [m for m in got if m.startswith(DEFAULT)]
        elif col and all(c == "not rerun" for c in col.values()):
            parts.append(f"{task} not rerun")
    return (f"Table 2 return: cells per task, the best (spec: {seeds} seeds x {episodes} episodes)",
            "; ".join(parts + ([] if spffo else [f"no {DEFAULT} cell"])), _files("table2.md"))


def options_biped(results: Path) -> tuple:
    """How well each method's options follow the biped's gait phase (biped.md), and which tasks
    Table 2's option recovery has cells on."""
    t = table(results / "table2.md", heading="Option recovery", columns=LOCOMOTION)
    tasks = [task for task in t.header[1:] if any(mean(c) is not None for c in t.column(task).values())]
    b = table(results / "biped.md", columns=("option accuracy", "run"))
    col = {m: c for m, c in b.column("option accuracy").items() if c and "marginal" not in m}
    ranked = sorted(col, key=lambda m: -mean(col[m]))
    where = f"Table 2 has option cells on {', '.join(tasks)} only" if tasks else \
        "results/biped.md's rows; Table 2 has no option cell"
    return (f"options against the biped's gait phase (held-out accuracy; {where})",
            ", ".join(f"{m} {_short(col[m])}" for m in ranked),
            _files("table2.md", "biped.md"))


def fidelity(results: Path) -> tuple:
    path = results / "table2.md"
    t = table(path, heading="Fidelity to the demonstrations", columns=LOCOMOTION)
    seeds, episodes = needs(path, 1)
    parts = []
    for task in LOCOMOTION:
        col = {m: c for m, c in t.column(task).items() if c}
        if not col:  # no cell on this task's current demos (rows on older demos do not count)
            continue
        lead = min(col, key=lambda m: mean(col[m]))
        parts.append(f"{task} {lead} {mean(col[lead])}" + ("" if lead == DEFAULT or DEFAULT not in col else
                                                            f", SPFFO {mean(col[DEFAULT])}"))
    return (f"closest to the demos: W1 of speed or gait phase ({seeds} seeds x {episodes} episodes)",
            "; ".join(parts), _files("table2.md"))


def staged(results: Path, method: str, label: str, others: tuple) -> tuple:
    path = results / "stages.md"
    t = table(path, columns=STAGED)
    seeds, episodes = needs(path)
    text = f"{label}: {' / '.join(t.row(method)[s] for s in STAGED)}; " + "; ".join(
        f"{name}: {' / '.join(str(mean(t.row(m)[s])) for s in STAGED)}" for name, m in others)
    return (f"success %, patrol / cue / patrol_signal ({seeds} seeds x {episodes} episodes)", text, _files("stages.md"))


def staged_default(results: Path) -> tuple:
    """SPFFO fitted as a user calls it (stages.py's library-default row), beside BC; until that
    row has cells, what stands in for it (the one-seed probes) and where."""
    t = table(results / "stages.md", columns=STAGED)
    if LIBRARY in [r[0] for r in t.rows]:
        return staged(results, LIBRARY, "SPFFO, library defaults", (("BC", "BC"),))
    seeds, episodes = needs(results / "stages.md")
    return (f"success %, patrol / cue / patrol_signal ({seeds} seeds x {episodes} episodes)",
            f"SPFFO, library defaults: not run at {seeds} seeds yet (one-seed probes: `results/defaults_study.md`); "
            f"BC: {' / '.join(str(mean(t.row('BC')[s])) for s in STAGED)}", _files("stages.md"))


def staged_tuned(results: Path) -> tuple:
    window = _setting(results / "stages.md", TUNED, "train_window")
    return staged(results, TUNED, f"SPFFO, decision-point start, std floor, {window}-step pieces",
                  (("GRU BC", GRU),))


def _fraction(cell: str) -> tuple:
    a, b = map(int, cell.split("/"))
    return a, b


def _share(cell: str) -> float:
    """'3/4' as 0.75 (1.0 for '0/0')."""
    a, b = _fraction(cell)
    return a / b if b else 1.0


def recovery_benchmark(results: Path) -> tuple:
    t = table(results / "recovery.md", columns=("family", "K", "N", "T"))
    (column,) = [c for c in t.header if c.endswith("(identifiable)")]  # ">= 0.9 (identifiable)"
    goal = re.search(r"Goal: (>= [\d.]+) recovery on (>= \d+%)", (results / "recovery.md").read_text())
    rows = [dict(zip(t.header, r)) for r in t.rows]
    got = [_fraction(r[column]) for r in rows]
    passed, total = sum(a for a, _ in got), sum(b for _, b in got)
    w = min(rows, key=lambda r: _share(r[column]))
    grid = "; ".join(f"{x} {', '.join(sorted({r[x] for r in rows}, key=int))}" for x in ("N", "T"))  # what was run
    return (f"option recovery of the default fit on generated non-Markov problems ({grid})",
            f"{column.split(' (')[0]} on {passed}/{total} identifiable instances ({round(100 * passed / total)}%"
            f"{f'; goal {goal.group(2)}' if goal else ''}); "
            f"worst cell {w['family']} K={w['K']} N={w['N']} T={w['T']}: {w[column]}",
            _files("recovery.md"))


def restarts(results: Path) -> tuple:
    """Bad EM optima: at the default's number of restarts R, how many fits of random starts
    recover the mode, per problem; and the default fit's own seeds (default_seeds.md)."""
    t = table(results / "restarts.md", columns=("problem", "R", "recovery min"))
    passed = [c for c in t.header if c.startswith("fits >=")][-1]  # the strictest threshold
    d = table(results / "default_seeds.md", columns=("recovery per seed",))
    (d,) = [dict(zip(d.header, r)) for r in d.rows]
    rows = sorted((dict(zip(t.header, r)) for r in t.rows if r[t.header.index("R")] == d["restarts"]),
                  key=lambda r: _share(r[passed]), reverse=True)
    # the worst fit where some fits pass and some do not: how bad the kept optimum is
    parts = [f"{r['problem']} {r[passed]}" + (f" (min {r['recovery min']})" if 0 < _share(r[passed]) < 1 else "")
             for r in rows]
    seeds = d["recovery per seed"].split(", ")
    got = f"{seeds[0]} on all {len(seeds)} seeds" if len(set(seeds)) == 1 else d["recovery per seed"]
    start = d["init"].split(" (")[0]  # the fit default_seeds.md ran: its own column, not today's default
    return (f"bad EM optima: {passed}, best held-out of R random starts kept",
            f"R = {d['restarts']}: {', '.join(parts)}; {start} warm start: {got}, {d['problem']} data seed "
            f"{d['data seed']} only", _files("restarts.md", "default_seeds.md"))


ROWS = (biped_walk, returns, options_biped, fidelity, staged_default, staged_tuned, recovery_benchmark, restarts)


def results_block(results: Path) -> str:
    lines = ["<!-- generated by `make readme-table` -->",
             "| measured | result | file |", "|---|---|---|"]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in (row(results) for row in ROWS)]
    return "\n".join(lines)


# ------------------------------------------------------------------------------------ speed
def _bench(path: Path) -> tuple:
    """(device, commit, date) from a bench_inference markdown header."""
    text = path.read_text()
    device = re.search(r"^# Forward-backward benchmark: (.+?) \(", text, re.M).group(1)
    commit = re.search(r"commit ([0-9a-f]{7})", text).group(1)
    date = re.search(r"^- date (\d{4}-\d\d-\d\d)", text, re.M).group(1)
    return device, commit, date


def _ms(t: Table, candidate: str, n: str, tt: str, k: str) -> str:
    for r in t.rows:
        row = dict(zip(t.header, r))
        if (row["candidate"], row["N"], row["T"], row["K"]) == (candidate, n, tt, k):
            return row["ms/call"]
    raise KeyError(f"no row {candidate} {n}x{tt}x{k}")


def _em_step(path: Path, which: str) -> str:
    return re.search(rf"{re.escape(which)}: \*\*([\d.]+) ms per step", path.read_text()).group(1)


def speed_block(results: Path) -> str:
    gpu, cpu = results / "bench_inference_gpu_blocked.md", results / "bench_inference_cpu.md"
    g, c = table(gpu, columns=("candidate", "ms/call")), table(cpu, columns=("candidate", "ms/call"))
    (gdev, gcommit, gdate), (_, ccommit, cdate) = _bench(gpu), _bench(cpu)
    step = "parallel_inference=True"
    timing = table(results / "restarts.md", columns=("device", "restarts = 1", "restarts = 4"))
    lines = [
        "<!-- generated by `make readme-table` -->",
        f"- **E-step**, 1024 demos x 1000 steps x K = 4, one {gdev} (commit {gcommit}, {gdate}): "
        f"{_ms(g, 'JAX parallel, blocks of 32', '1024', '1000', '4')} ms (blocked parallel scan) against "
        f"{_ms(g, 'dynamax hmm_smoother', '1024', '1000', '4')} ms for dynamax ({_files(gpu.name)}).",
        f"- **One EM train step**, 64 x 1000, K = 4, same run: {_em_step(gpu, step)} ms.",
        f"- **2-core CPU** (commit {ccommit}, {cdate}), 64 x 1000 x 4: "
        f"{_ms(c, 'JAX sequential (scaled)', '64', '1000', '4')} ms sequential against "
        f"{_ms(c, 'JAX parallel', '64', '1000', '4')} ms parallel ({_files(cpu.name)}).",
    ]
    parts = []
    for r in timing.rows:
        row = dict(zip(timing.header, r))
        if mean(row["restarts = 4"]) is None or mean(row["restarts = 1"]) is None:
            continue  # 'not rerun': times copied by hand, no run behind them
        parts.append(f"{row['restarts = 4']} against {row['restarts = 1']} on {row['device']} (commit {row['commit']})")
    lines.append(f"- **4 restarts against one** (a fit of 300 epochs): {'; '.join(parts)} ({_files('restarts.md')}).")
    return "\n".join(lines)


def render(results: Path = ROOT / "results") -> dict:
    return {"results": results_block(results), "speed": speed_block(results)}


def update(readme: str, blocks: dict) -> str:
    for name, body in blocks.items():
        begin, end = BLOCKS[name]
        if readme.count(begin) != 1 or readme.count(end) != 1:
            raise ValueError(f"README: needs one {begin} and one {end}")
        head, rest = readme.split(begin)
        readme = f"{head}{begin}\n{body}\n{end}{rest.split(end, 1)[1]}"
    return readme


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--readme", type=Path, default=ROOT / "README.md")
    p.add_argument("--results", type=Path, default=ROOT / "results")
    p.add_argument("--check", action="store_true", help="exit 1, writing nothing, if the README's blocks are stale")
    args = p.parse_args(argv)
    old = args.readme.read_text()
    new = update(old, render(args.results))
    if args.check:
        if new != old:
            print(f"{args.readme}: the generated blocks are stale; run `make readme-table`", file=sys.stderr)
            return 1
        return 0
    args.readme.write_text(new)
    return 0


if __name__ == "__main__":
    sys.exit(main())
