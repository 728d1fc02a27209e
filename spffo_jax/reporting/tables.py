"""Table 2 and its companions from the run store: `spffo table` (`make table`).

    spffo table --runs runs --out results

Adds the runs under --runs that the store (OUT/table2_runs.jsonl, cells.py) lacks, then writes
results/table2.md and table2.csv (Table 2: return of the deterministic-option policy,
normalised score, option recovery; the fidelity table), results/biped.md (the gait reports of
the biped rows) and the figures (figures.py). Each table's cells come from its spec
(cells.TABLE2, cells.FIDELITY): a stored row fills a cell only where its settings, demos and
method are the cell's; other rows are listed below the tables. The best mean per column is
bold where two or more cells have every seed and episode the spec asks for.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

from spffo_jax import cli
from spffo_jax.pipeline import methods
from spffo_jax.reporting import render, store
from spffo_jax.reporting.cells import (FIDELITY, METHODS, STORE_FILE, TABLE2, TASKS, add_new, collect,  # noqa: F401
                                       data_of, defaults, row_label)

_cell = render.fmt  # mean ± std, "" for None

#: The fidelity distances in the order the detail tables show them, with their headers.
FIDELITY_COLUMNS = {"speed_wasserstein": "forward speed W1 (m/s)", "time_near_command_l1": "time near each command, L1",
                    "dwell_wasserstein": "dwell between switches W1 (steps)",
                    "rest_dwell_wasserstein": "rest dwell W1 (steps)", "work_dwell_wasserstein": "work dwell W1 (steps)",
                    "phase_wasserstein": "gait phase W1 (steps)"}
NOT_RERUN = "not rerun"


def table_cells(spec: dict) -> list[store.Cell]:
    return store.cells(spec, defaults, data_of=data_of)


def shown_rows(spec: dict, sel: dict) -> list[str]:
    """The spec's rows with anything to show (a measurement or a typed-in mark) in some column."""
    return [r["row"] for r in spec["rows"] if any(s.members or s.typed_in for (row, _), s in sel.items() if row == r["row"])]


def _text(s: store.Selection, stat, digits: int, extra: str = "") -> str:
    if s.members:
        return render.marked(s, _cell(stat, digits) + extra) if stat is not None else ""
    return NOT_RERUN if s.typed_in else ""


def _stat(s: store.Selection, name):
    """The statistic `name` of a cell (`name(task)` where it depends on the task), None if unmeasured."""
    name = name(s.cell.task) if callable(name) else name
    return s.stat(name) if s.members and name else None


def _grid(rows: list[str], sel: dict, name, digits: int, lower_is_better: bool = False, fid: bool = False):
    """Markdown lines of one statistic per (row, task); the best complete cell of a column bold."""
    best = {}
    for t in TASKS:
        vals = [st["mean"] for r in rows if sel[(r, t)].complete and (st := _stat(sel[(r, t)], name)) is not None]
        best[t] = (min(vals) if lower_is_better else max(vals)) if len(vals) > 1 else None
    lines = ["| method | " + " | ".join(TASKS) + " |", "|---" * (len(TASKS) + 1) + "|"]
    for r in rows:
        cells = []
        for t in TASKS:
            s = sel[(r, t)]
            st = _stat(s, name)
            text = _text(s, st, digits, _of(st) if fid else "")
            cells.append(f"**{text}**" if st is not None and s.complete and st["mean"] == best[t] else text)
        lines.append(f"| {r} | " + " | ".join(cells) + " |")
    return lines


def _of(stat) -> str:
    """" (1 of 2 seeds)" where some seeds had no such distance: a mean over one seed has std 0,
    which alone would read as agreement."""
    return "" if stat is None or stat["n"] >= stat["of"] else f" ({stat['n']} of {stat['of']} seeds)"


def _primary(task: str) -> str | None:
    from spffo_jax.evaluation import fidelity

    key = fidelity.primary(task)
    return None if key is None else f"fidelity/{key}"


def fidelity_detail(sel: dict, rows: list[str]) -> list[str]:
    """One table per task with fidelity: every distance the runs measured, the held-out
    log-likelihood per step and the return of the same cell, and where the numbers come from."""
    lines = []
    for task in TASKS:
        mine = [(r, sel[(r, task)]) for r in rows if sel[(r, task)].members]
        mine = [(r, s) for r, s in mine if any(k.startswith("fidelity/") for row in s.rows
                                                for k in (*row["values"], *row.get("summary", {})))]
        if not mine:
            continue
        found = {k[len("fidelity/"):] for _, s in mine for row in s.rows for k in (*row["values"], *row.get("summary", {}))
                 if k.startswith("fidelity/")}
        keys = [k for k in FIDELITY_COLUMNS if k in found] + sorted(found - set(FIDELITY_COLUMNS))
        lines += [f"### {task}", "", "| method | " + " | ".join(FIDELITY_COLUMNS.get(k, k) for k in keys)
                  + " | held-out log-lik. per step | test log-lik. per step | return | run |",
                  "|---" * (len(keys) + 5) + "|"]
        for r, s in mine:
            dist = []
            for k in keys:
                st = s.stat(f"fidelity/{k}")
                dist.append(_cell(st, 2) + _of(st))
            runs = ", ".join(f"`{row['run']}`" for row in s.rows)
            lines.append(f"| {r} | " + " | ".join(dist) + f" | {_cell(s.stat('heldout_ll'), 2)} | "
                         f"{_cell(s.stat('test_ll'), 2)} | {_cell(s.stat('return'))}"
                         f" | {runs}, {s.size.replace(' x ', ' seeds x ')} episodes, {render.provenance(s.rows)} |")
        lines.append("")
    return lines or ["No run has measured fidelity yet.", ""]


def write_biped(sel: dict, rows: list[dict], table: list[store.Cell], path: Path) -> bool:
    """results/biped.md: the walking numbers side by side for every biped cell of Table 2 with a
    gait report, then every other biped row of the store that has one, with how it differs."""
    entries = [(r, s.rows[0], s.size, "Table 2's") for r in shown_rows(TABLE2, sel)
               for s in [sel[(r, "biped")]] if len(s.rows) == 1 and s.rows[0].get("extra", {}).get("gait")]
    used = {id(e[1]) for e in entries}
    for row in rows:
        if row["task"] == "biped" and row.get("extra", {}).get("gait") and id(row) not in used and \
                row["provenance"] == "measured":
            why = render.others([row], table, row_label)[0].split(": differs from ", 1)
            entries.append((row_label(row).removesuffix(" on biped"), row,
                            f"{len(row['seeds'])}" + (f" x {row['episodes']}" if row.get("episodes") else ""),
                            f"differs from {why[1]}" if len(why) > 1 else "another cell's"))
    if not entries:
        return False
    g0 = entries[0][1]["extra"]["gait"]
    lines = ["# Biped: the imitated policy walking in MJX", "",
             "| row | settings |", "|---|---|",
             *[f"| {name} | {how} |" for name, _, _, how in entries], "",
             f"'Table 2's': the row's settings are Table 2's (results/table2.md opens with them); other rows name the "
             f"settings that differ from Table 2's row of their method (its value in parentheses). {render.STD_NOTE}.", "",
             "| method | seeds x episodes (return; gait) | fall-free | steps alive (of " + f"{g0['seconds'] / 0.02:.0f}"
             + ") | speed / expert | Table 1 within | torque asked within | option accuracy | return | run |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, row, size, _ in entries:
        sel1 = store.Selection(None, {s: row for s in row["seeds"]}, row.get("episodes"), [])
        # SPFFO runs also report the option-marginal action (experiment.SPFFO_VARIANTS), a row of its own.
        for variant, label in (("deterministic", name), ("marginal", f"{name}, marginal action")):
            g = row["extra"].get("gait" if variant == "deterministic" else f"gait_{variant}")
            if g is None:
                continue
            ret = sel1.stat("return" if variant == "deterministic" else f"return_{variant}")
            lines.append(f"| {label} | {size}; {g['episodes_per_seed']} | {_cell(g['fall_free_fraction'], 2)} | "
                         f"{_cell(g['mean_steps_alive'], 0)} | {_cell(g['mean_speed_ratio'], 2)} | "
                         f"{_cell(g['table1_within_fraction'], 3)} | {_cell(g.get('torque_demand_within_fraction'), 3)} | "
                         f"{_cell(sel1.stat('option_accuracy'), 2)} | {_cell(ret)} | `{row['run']}` |")
    lines += ["", f"Deterministic policy of each seed (the most likely option's mean action; 'marginal action': the mean "
              f"action averaged over the same option belief), episodes of {g0['seconds']:.0f} s; written by `spffo "
              "table` from `table2_runs.jsonl` (each row's `gait`). Targets: fall-free >= 0.95, speed ratio within "
              f"0.8-1.2 of the expert's ({g0['expert_speed']:.3f} m/s, the demos' mean forward pelvis velocity), "
              "Table 1 ranges on >= 99% of steps; the expert: 64/64 episodes fall-free, Table 1 on 99.97% of steps "
              "(`experiments/biped_walk.py`). 'Table 1 within': applied torques, contact forces and foot positions "
              "all within range on a step; 'torque asked within': the PD torque the action asks for, before the "
              "actuator's clip (empty for runs recorded before it was measured)."]
    path.write_text("\n".join(lines) + "\n")
    return True


def _runs_lines(sel: dict, rows: list[str], which: str) -> list[str]:
    out = []
    for r in rows:
        for t in TASKS:
            s = sel[(r, t)]
            for row in s.rows:
                decoder = row.get("extra", {}).get("decoder")
                where = f"`{row['run']}`" + ("" if row.get("source", "").startswith("run ") else f": {row['source']}")
                out.append(f"- {which}, {r} on {t}: {where} ({s.size.replace(' x ', ' seeds x ')} episodes; "
                           f"{render.provenance([row])}" + (f"; options: {decoder}" if decoder else "") + ")")
    return out


def _typed_lines(sel: dict, rows: list[str]) -> list[str]:
    return [f"- {r} on {t}: {typed['source']}" for r in rows for t in TASKS for typed in
            (sel[(r, t)].typed_in if not sel[(r, t)].members else [])]


def _figure_cells(sel: dict, rows: list[str]) -> tuple[dict, dict]:
    """What figures.write_all draws from: {"row|task": curve and references} of the Table 2 cells
    that one row makes, and {(row, task): run directory} of those whose run is on this machine."""
    cells, here = {}, {}
    for r in rows:
        for t in TASKS:
            s = sel[(r, t)]
            if len(s.rows) != 1:
                continue
            row = s.rows[0]
            extra = row.get("extra", {})
            cells[f"{r}|{t}"] = {"method": r, "task": t, **{k: extra[k] for k in ("curve", "expert_return",
                                                                                  "random_return") if k in extra}}
            if row.get("run") and Path(row["run"]).is_dir():
                here[(r, t)] = Path(row["run"])
    return cells, here


@store.one_line_errors
def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="spffo table", description=__doc__.splitlines()[0])
    p.add_argument("--runs", default="runs")
    p.add_argument("--out", default="results")
    opts = p.parse_args(argv)
    out, runs = Path(opts.out), Path(opts.runs)
    if not runs.is_dir():  # else the tables would be rebuilt from the stored rows alone, silently
        return cli.fail(f"--runs {runs}: no such directory (an empty one rebuilds the tables from "
                        f"{out / STORE_FILE} alone)")
    try:
        found = collect(runs)
    except ValueError as e:
        return cli.fail(str(e))
    out.mkdir(parents=True, exist_ok=True)
    rows = add_new(out / STORE_FILE, store.read(out / STORE_FILE), found)
    t2, fid = table_cells(TABLE2), table_cells(FIDELITY)
    sel, fsel = store.select_all(rows, t2), store.select_all(rows, fid)
    shown, fshown = shown_rows(TABLE2, sel), shown_rows(FIDELITY, fsel)
    def label(key):
        return methods.get(key).label

    defs = render.definitions({**TABLE2, "rows": [r for r in TABLE2["rows"] if r["row"] in shown]}, t2, label)
    fdefs = render.definitions({**FIDELITY, "rows": [r for r in FIDELITY["rows"] if r["row"] in fshown]}, fid, label)
    rest = store.unmatched(rows, [*sel.values(), *fsel.values()])
    md = ["# Table 2: episode return", "", *defs, "", *_grid(shown, sel, "return", 1), "",
          "Deterministic option choice, mean low-level action, in the MJX env; written by `spffo table` (`make table`) "
          f"from `{STORE_FILE}`. Empty: not run with these settings; '{NOT_RERUN}': a number an older table typed in, "
          "with no run behind it (listed at the end, not shown).", "",
          "## Normalised score (R - R_random) / (R_expert - R_random)", "", *_grid(shown, sel, "normalized_score", 2), "",
          "## Option recovery: accuracy against the hidden mode (test demos; validation demos for runs made "
          "before the test split)", "",
          *_grid(shown, sel, "option_accuracy", 2), "",
          "## Fidelity to the demonstrations (lower is closer; spffo_jax/evaluation/fidelity.py)", "", *fdefs, "",
          *_grid(fshown, fsel, _primary, 2, lower_is_better=True, fid=True), "",
          "What the return cannot see: how the closed-loop behaviour's distribution matches the demos'. "
          "Speed-command tasks: 1-D Wasserstein distance between the forward-speed distributions (m/s); "
          "staged tasks: between the rest-dwell distributions (steps); the biped: between the gait-phase "
          "durations (steps); '(n of N seeds)': the other seeds had no such distance.", "",
          "### Fidelity in detail", "", *fidelity_detail(fsel, fshown),
          "## Runs", "", *(_runs_lines(sel, shown, "Table 2") + _runs_lines(fsel, fshown, "fidelity") or ["- none yet"]),
          "", "## Typed in, not rerun", "", *(_typed_lines(sel, shown) or ["- none"]),
          "", "## Other rows in the store (not in the tables above)", "", *(render.others(rest, t2 + fid, row_label) or ["- none"])]
    (out / "table2.md").write_text("\n".join(md) + "\n")
    with open(out / "table2.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method", *TASKS])
        for r in shown:
            w.writerow([r, *(_text(sel[(r, t)], sel[(r, t)].stat("return"), 1) for t in TASKS)])
    if write_biped(sel, rows, t2, out / "biped.md"):
        print(f"biped gait report -> {out / 'biped.md'}")
    from spffo_jax.reporting.figures import write_all

    wrote = write_all(*_figure_cells(sel, shown), out)
    print(f"figures -> {out}: " + (", ".join(wrote) if wrote else "none (no runs with curves)"))
    print(f"{len(found)} runs under {opts.runs}, {len(rows)} rows in {out / STORE_FILE} -> {out / 'table2.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
