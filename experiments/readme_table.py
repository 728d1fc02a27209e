"""README.md's results table and speed lines, read from the results files they cite.

    python experiments/readme_table.py --readme README.md           # rewrite the two blocks (make readme-table)
    python experiments/readme_table.py --readme README.md --check   # exit 1 if they are stale

Each row names its files and takes every number it prints from them, so the README cannot
drift from results/: the block between ``<!-- results:begin -->`` and ``<!-- results:end -->``
(and the speed lines between ``<!-- speed:begin -->`` and ``<!-- speed:end -->``) is this
script's output, and tests/test_readme.py fails when it is not, or when a number in it is not
in the file its row cites. Which method leads a task is computed here too (the largest mean
return, the smallest fidelity distance), not typed in. The files' own tables print mean ±
population std (ddof 0) over seeds; the rows copy their cells.
"""

from __future__ import annotations

import argparse
import json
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
        """{first cell: cell of `name`} over the rows."""
        i = self.header.index(name)
        return {r[0]: r[i] for r in self.rows}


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
    """A cell's mean ± std, without what follows ('(1 of 2 seeds)')."""
    return cell.split(" (")[0]


def _files(*names: str) -> str:
    return ", ".join(f"`results/{n}`" for n in names)


def _one(values) -> str:
    values = sorted(set(values))
    return str(values[0]) if len(values) == 1 else f"{values[0]}-{values[-1]}"


def _ordinal(n: int) -> str:
    return f"{n}{'st' if n == 1 else 'nd' if n == 2 else 'rd' if n == 3 else 'th'}"


# --------------------------------------------------------------------------------- the rows
def biped_walk(results: Path) -> tuple:
    r = table(results / "biped.md", columns=("fall-free", "speed / expert")).row(DEFAULT)
    gait = json.loads((results / "table2_cells.json").read_text())[f"{DEFAULT}|biped"]["gait"]
    kept = gait["table1_within_fraction"]["per_seed"]
    seeds, episodes = r["seeds x episodes"].split(" x ")
    return (f"biped walking, SPFFO with the Table 1 constraints ({seeds} seeds x {episodes} episodes of "
            f"{gait['seconds']:g} s)",
            f"fall-free {r['fall-free']}, speed {r['speed / expert']} of the expert's; Table 1 kept on "
            f"{100 * min(kept):.3f}-{100 * max(kept):.3f}% of steps per seed",
            _files("biped.md", "table2_cells.json"))


def returns(results: Path) -> tuple:
    """Table 2's return: who leads each locomotion task, and where SPFFO stands."""
    cells = json.loads((results / "table2_cells.json").read_text())
    leads, spffo, seeds = [], [], []
    for task in LOCOMOTION:
        col = table(results / "table2.md", heading="Table 2", columns=(task,)).column(task)
        ranked = sorted(((m, c) for m, c in col.items() if c), key=lambda mc: -mean(mc[1]))
        names = [m for m, _ in ranked]
        leads.append(f"{task} {ranked[0][0]} {ranked[0][1]}")
        spffo.append(f"{col[DEFAULT]} ({_ordinal(names.index(DEFAULT) + 1)}/{len(ranked)})")
        seeds.append(_one(c["seeds"] for c in cells.values() if c["task"] == task))
    return (f"return, Table 2 ({' / '.join(seeds)} seeds)", f"first: {', '.join(leads)}; SPFFO {', '.join(spffo)}",
            _files("table2.md"))


def recovery_per_task(results: Path) -> tuple:
    t = table(results / "table2.md", heading="Option recovery", columns=LOCOMOTION)
    parts = []
    for task in LOCOMOTION:
        col = {m: c for m, c in t.column(task).items() if c}
        lead = max(col, key=lambda m: mean(col[m]))
        parts.append(f"{task} {lead} {col[lead]}" + ("" if lead == DEFAULT else f" (SPFFO {col[DEFAULT]})"))
    return "options against the hidden mode (held-out accuracy), best per task", "; ".join(parts), _files("table2.md")


def fidelity(results: Path) -> tuple:
    t = table(results / "table2.md", heading="Fidelity to the demonstrations", columns=LOCOMOTION)
    run = table(results / "table2.md", heading="biped", columns=("run",)).row(DEFAULT)["run"]
    seeds, episodes = re.search(r"(\d+) seeds x (\d+) episodes", run).groups()
    parts = []
    for task in LOCOMOTION:
        col = {m: c for m, c in t.column(task).items() if c}
        lead = min(col, key=lambda m: mean(col[m]))
        parts.append(f"{task} {lead} {mean(col[lead])}" + ("" if lead == DEFAULT else f", SPFFO {mean(col[DEFAULT])}"))
    return (f"closest to the demos: W1 of speed or gait phase ({seeds} seeds x {episodes} episodes)",
            "; ".join(parts), _files("table2.md"))


def _stage_runs(results: Path, method: str) -> tuple:
    """(seeds, episodes, training piece length) of `method`'s latest line per task and seed."""
    latest = {}
    for line in (results / "stages_runs.jsonl").read_text().splitlines():
        if line.strip() and json.loads(line)["method"] == method:
            r = json.loads(line)
            latest[(r["task"], r["seed"])] = r  # a later line replaces an earlier one, as in stages.md
    seeds = _one(sum(1 for t, _ in latest if t == task) for task in {t for t, _ in latest})
    pieces = _one(r.get("train_window") or r["option_window"] for r in latest.values())
    return seeds, _one(r["episodes"] for r in latest.values()), pieces


def staged(results: Path, method: str, label: str, others: tuple) -> tuple:
    t = table(results / "stages.md", columns=STAGED)
    seeds, episodes, _ = _stage_runs(results, method)
    text = f"{label}: {' / '.join(t.row(method)[s] for s in STAGED)}; " + "; ".join(
        f"{name}: {' / '.join(str(mean(t.row(m)[s])) for s in STAGED)}" for name, m in others)
    return (f"success %, patrol / cue / patrol_signal ({seeds} seeds x {episodes} episodes)",
            text, _files("stages.md", "stages_runs.jsonl"))


def staged_default(results: Path) -> tuple:
    return staged(results, DEFAULT, "SPFFO's defaults", (("BC", "BC"),))


def staged_tuned(results: Path) -> tuple:
    window = _stage_runs(results, TUNED)[2]
    return staged(results, TUNED, f"SPFFO, decision-point start, std floor, {window}-step pieces",
                  (("GRU BC", GRU),))


def _fraction(cell: str) -> tuple:
    a, b = map(int, cell.split("/"))
    return a, b


def recovery_benchmark(results: Path) -> tuple:
    t = table(results / "recovery.md", columns=("family", "K", "N", "T"))
    (column,) = [c for c in t.header if c.endswith("(identifiable)")]  # ">= 0.9 (identifiable)"
    goal = re.search(r"Goal: (>= [\d.]+) recovery on (>= \d+%)", (results / "recovery.md").read_text())
    rows = [dict(zip(t.header, r)) for r in t.rows]
    got = [_fraction(r[column]) for r in rows]
    passed, total = sum(a for a, _ in got), sum(b for _, b in got)
    w = min(rows, key=lambda r: (lambda a, b: a / b if b else 1.0)(*_fraction(r[column])))
    return ("option recovery of the default fit on generated non-Markov problems",
            f"{column.split(' (')[0]} on {passed}/{total} identifiable instances ({round(100 * passed / total)}%"
            f"{f'; goal {goal.group(2)}' if goal else ''}); "
            f"worst cell {w['family']} K={w['K']} N={w['N']} T={w['T']}: {w[column]}",
            _files("recovery.md"))


def restarts(results: Path) -> tuple:
    t = table(results / "restarts.md", columns=("problem", "R", "recovery min"))
    passed = [c for c in t.header if c.startswith("fits >=")][-1]  # the strictest threshold
    one = {r[0]: dict(zip(t.header, r)) for r in t.rows if r[1] == "1"}
    d = table(results / "default_seeds.md", columns=("recovery per seed",)).rows[0]
    d = dict(zip(table(results / "default_seeds.md", columns=("recovery per seed",)).header, d))
    return ("bad EM optima: one random start per fit",
            f"switching_linear {one['switching_linear'][passed]} {passed} (worst "
            f"{one['switching_linear']['recovery min']}), hidden_stage {one['hidden_stage'][passed]}; "
            f"the default (warm start, {d['restarts']} restarts): {d['recovery per seed']} on {d['problem']}",
            _files("restarts.md", "default_seeds.md"))


ROWS = (biped_walk, returns, recovery_per_task, fidelity, staged_default, staged_tuned, recovery_benchmark, restarts)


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
