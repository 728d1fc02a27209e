"""Table 2 and its companions from the runs: `spffo table` (`make table`).

    spffo table --runs runs --out results

Writes results/table2.md and table2.csv (episode return of the deterministic-option policy,
mean ± std over seeds; normalised score; option recovery; fidelity to the demonstrations),
results/biped.md (the biped runs' gait reports side by side) and the figures (figures.py).
Reads the cells of cells.py: per (method, task) the run with the most seeds, merged into
results/table2_cells.json, which keeps those whose run is not on this machine (a run found now
replaces a stored cell unless the stored one has more seeds). A method not run on a task is
empty; the best mean per column is bold where two or more methods ran.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

from spffo_jax import cli
from spffo_jax.reporting.cells import (CELLS_FILE, METHODS, TASKS, cells_from_runs, collect,  # noqa: F401
                                       fidelity_source, merge_cells)


def _cell(stat, digits: int = 1):
    return "" if stat is None else f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


def _grid(found, get, fmt, lower_is_better: bool = False):
    rows = []
    methods = [m for m in METHODS if any(m == k[0] for k in found)] + sorted({k[0] for k in found} - set(METHODS))
    for m in methods:
        rows.append([m] + [get(found[(m, t)][0]) if (m, t) in found else None for t in TASKS])
    best = {}  # marked only where at least two methods ran
    for j, _ in enumerate(TASKS, start=1):
        vals = [r[j]["mean"] for r in rows if r[j] is not None]
        best[j] = (min(vals) if lower_is_better else max(vals)) if len(vals) > 1 else None
    lines = ["| method | " + " | ".join(TASKS) + " |", "|---" * (len(TASKS) + 1) + "|"]
    for r in rows:
        cells = []
        for j, stat in enumerate(r[1:], start=1):
            text = fmt(stat) if stat is not None else ""
            cells.append(f"**{text}**" if stat is not None and stat["mean"] == best[j] else text)
        lines.append(f"| {r[0]} | " + " | ".join(cells) + " |")
    return rows, lines


def write_biped(cells: dict, path: Path, kept=()) -> bool:
    """results/biped.md: the walking numbers side by side for every biped cell (cells_from_runs,
    merged with the stored ones) that has a gait report; `kept` names the (method, task) cells
    whose run is not on this machine."""
    rows = [(c["method"], c, f"`{c['run']}`" + (" (kept)" if (c["method"], "biped") in kept else ""))
            for c in cells.values() if c["task"] == "biped" and c.get("gait")]
    if not rows:
        return False
    order = {m: i for i, m in enumerate(METHODS)}
    rows.sort(key=lambda r: (order.get(r[0].split(" K=")[0], len(METHODS)), r[0]))
    g0 = rows[0][1]["gait"]
    lines = ["# Biped: the imitated policy walking in MJX", "",
             f"Deterministic policy of each seed (the most likely option's mean action; rows marked 'marginal action': "
             "the mean action averaged over the same option belief), "
             f"episodes of {g0['seconds']:.0f} s, "
             "mean ± std over seeds; written by `spffo table` (`make table`) from the runs' `summary.json` (`gait`). "
             "Targets: fall-free >= 0.95, speed ratio within 0.8-1.2 of the expert's, Table 1 ranges on >= 99% of "
             f"steps. The expert's speed is the demos' mean forward pelvis velocity ({g0['expert_speed']:.3f} m/s); "
             "the expert itself: 64/64 episodes fall-free, Table 1 on 99.97% of steps (`experiments/biped_walk.py`). "
             "'Table 1 within': applied torques (which the actuator clips to the limits), contact forces and foot "
             "positions all within range on a step; 'torque asked within': the PD torque the action asks for, before "
             "the clip, within the limits (empty for runs recorded before it was measured).", "",
             "| method | seeds x episodes | fall-free | steps alive (of " + f"{g0['seconds'] / 0.02:.0f}" + ") | speed / expert | "
             "Table 1 within | torque asked within | option accuracy | return | run |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for method, s, where in rows:
        # SPFFO runs also report the option-marginal action (experiment.SPFFO_VARIANTS), a row of its own.
        for variant, name in (("deterministic", method), ("marginal", f"{method}, marginal action")):
            g = s.get("gait" if variant == "deterministic" else f"gait_{variant}")
            if g is None:
                continue
            lines.append(f"| {name} | {s['seeds']} x {g['episodes_per_seed']} | "
                         f"{_cell(g['fall_free_fraction'], 2)} | "
                         f"{_cell(g['mean_steps_alive'], 0)} | {_cell(g['mean_speed_ratio'], 2)} | "
                         f"{_cell(g['table1_within_fraction'], 3)} | {_cell(g.get('torque_demand_within_fraction'), 3)} | "
                         f"{_cell(s.get('option_accuracy'), 2)} | "
                         f"{_cell(s.get('return' if variant == 'deterministic' else f'return_{variant}'))} | {where} |")
    path.write_text("\n".join(lines) + "\n")
    return True


def _fid_stat(src: dict, key: str):
    """The fidelity distance `key` of a fidelity source, with `of`: how many seeds its run had."""
    stat = src["fidelity"].get(key)
    return None if stat is None else dict(stat, of=src["seeds"])


def _fidelity(cell):
    from spffo_jax.evaluation import fidelity

    key, src = fidelity.primary(cell["task"]), fidelity_source(cell)
    return None if key is None or src is None else _fid_stat(src, key)


def _fid_cell(stat, digits: int = 2) -> str:
    """mean ± std (a `_fid_stat`), and "(n of N seeds)" where some seeds had no such distance: a
    mean over one seed has std 0, which alone would read as agreement."""
    text = _cell(stat, digits)
    if stat is None or stat.get("seeds") is None or stat["seeds"] >= stat["of"]:
        return text
    return text + f" ({stat['seeds']} of {stat['of']} seeds)"


#: The fidelity distances in the order the detail tables show them, with their headers.
FIDELITY_COLUMNS = {"speed_wasserstein": "forward speed W1 (m/s)", "time_near_command_l1": "time near each command, L1",
                    "dwell_wasserstein": "dwell between switches W1 (steps)",
                    "rest_dwell_wasserstein": "rest dwell W1 (steps)", "work_dwell_wasserstein": "work dwell W1 (steps)",
                    "phase_wasserstein": "gait phase W1 (steps)"}


def fidelity_detail(cells: dict) -> list[str]:
    """One table per task with fidelity: every distance fidelity.report measured, the return and
    the held-out (validation) and test log-likelihood per step of the same run, and where the
    numbers come from."""
    lines = []
    for task in TASKS:
        rows = [(c["method"], fidelity_source(c)) for c in cells.values() if c["task"] == task]
        rows = sorted(((m, src) for m, src in rows if src), key=lambda r: METHODS.index(r[0]) if r[0] in METHODS else 99)
        if not rows:
            continue
        keys = [k for k in FIDELITY_COLUMNS if any(k in src["fidelity"] for _, src in rows)]
        keys += sorted({k for _, src in rows for k in src["fidelity"]} - set(keys))
        lines += [f"### {task}", "", "| method | " + " | ".join(FIDELITY_COLUMNS.get(k, k) for k in keys)
                  + " | held-out log-lik. per step | test log-lik. per step | return | run |",
                  "|---" * (len(keys) + 5) + "|"]
        for m, src in rows:
            facts = f"`{src['run']}`, {src['seeds']} seeds x {src['episodes']} episodes, {src['device']}"
            lines.append(f"| {m} | " + " | ".join(_fid_cell(_fid_stat(src, k)) for k in keys)
                         + f" | {_cell(src.get('heldout_ll'), 2)} | {_cell(src.get('test_ll'), 2)}"
                         f" | {_cell(src.get('return'))} | {facts} |")
        lines.append("")
    return lines or ["No run has measured fidelity yet.", ""]


def _source_line(method: str, task: str, c: dict, kept: bool) -> str:
    """Where a cell comes from: its run (and whether that run is on this machine), or its source."""
    facts = f"{c['seeds']} seeds, {c['episodes']} episodes each, {c['device']}"
    if c.get("commit"):
        facts += f", commit {c['commit']}"
    if c.get("decoder"):
        facts += f"; options: {c['decoder']}"
    source = c.get("source", "")
    if source.startswith("run ") or not source:
        where = f"`{c['run']}`" + (" (this run is not under --runs here; its cell is kept from an earlier "
                                   "`make table`)" if kept else "")
    else:
        where = source
    return f"- {method} on {task}: {where} ({facts})"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="spffo table", description=__doc__.splitlines()[0])
    p.add_argument("--runs", default="runs")
    p.add_argument("--out", default="results")
    opts = p.parse_args(argv)
    runs = Path(opts.runs)
    if not runs.is_dir():  # else the tables would be rebuilt from the stored cells alone, silently
        return cli.fail(f"--runs {runs}: no such directory (an empty one rebuilds the tables from {CELLS_FILE} alone)")
    try:
        found = collect(runs)
    except ValueError as e:
        return cli.fail(str(e))
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    store = out / CELLS_FILE
    stored = json.loads(store.read_text()) if store.exists() else {}
    cells = merge_cells(stored, cells_from_runs(found))
    store.write_text(json.dumps(dict(sorted(cells.items())), indent=1) + "\n")
    by_key = {(c["method"], c["task"]): (c, c["run"]) for c in cells.values()}
    ret_rows, ret_lines = _grid(by_key, lambda c: c["return"], lambda st: f"{st['mean']:.1f} ± {st['std']:.1f}")
    _, score_lines = _grid(by_key, lambda c: c["normalized_score"], lambda st: f"{st['mean']:.2f} ± {st['std']:.2f}")
    _, acc_lines = _grid(by_key, lambda c: c["option_accuracy"], lambda st: f"{st['mean']:.2f} ± {st['std']:.2f}")
    _, fid_lines = _grid(by_key, _fidelity, _fid_cell, lower_is_better=True)
    kept = sorted(k for k, (c, run) in by_key.items() if k not in found or found[k][1] != run)
    sources = [_source_line(m, t, c, (m, t) in kept) for (m, t), (c, _) in sorted(by_key.items())]
    md = ["# Table 2: episode return (mean ± std over seeds)", "",
          "Deterministic option choice, mean low-level action, in the MJX env; written by "
          "`spffo table` (`make table`) from the runs listed at the end (their cells are kept in "
          f"`{CELLS_FILE}`, so a cell survives on a machine that lacks its run). Empty: not run yet.", "",
          *ret_lines, "",
          "## Normalised score (R - R_random) / (R_expert - R_random)", "", *score_lines, "",
          "## Option recovery: accuracy against the hidden mode (test demos; validation demos for runs made "
          "before the test split)", "", *acc_lines, "",
          "## Fidelity to the demonstrations (lower is closer; spffo_jax/evaluation/fidelity.py)", "",
          "What the return cannot see: how the closed-loop behaviour's distribution matches the demos'. "
          "Speed-command tasks: 1-D Wasserstein distance between the forward-speed distributions (m/s); "
          "staged tasks: between the rest-dwell distributions (steps); the biped: between the gait-phase "
          "durations (steps). Mean ± std over seeds; empty where the run predates the metric.", "", *fid_lines, "",
          "### Fidelity in detail", "",
          "Every distance of `fidelity.report` per task, with the log-likelihood per step on the validation "
          "split (held-out: it chose the epoch and restart) and on the test split (demos no selection saw; "
          "empty for runs made before the test split) and the return of the same run. Where Table 2's cell "
          "comes from a larger run that predates the metric, these numbers come from the smaller run named "
          "here.", "", *fidelity_detail(cells),
          "## Runs", "", *(sources or ["- none yet"])]
    (out / "table2.md").write_text("\n".join(md) + "\n")
    with open(out / "table2.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method", *TASKS])
        for r in ret_rows:
            w.writerow([r[0], *(_cell(c) for c in r[1:])])
    if write_biped(cells, out / "biped.md", kept):
        print(f"biped gait report -> {out / 'biped.md'}")
    from spffo_jax.reporting.figures import write_all

    wrote = write_all(found, out, cells, set(kept))
    print(f"figures -> {out}: " + (", ".join(wrote) if wrote else "none (no runs with curves)"))
    print(f"{len(found)} (method, task) cells -> {out / 'table2.md'}, {out / 'table2.csv'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
