"""results/stages_draws.md: the staged tasks' success on the shipped demos beside the fresh draws.

    .venv/bin/python experiments/stages_draws.py            # the table, from the stored rows
    make stages-draws                                       # the same

Why: a recipe developed on the shipped demos may be tuned to them. The fresh draws
(`make draws`: other generator seeds, fewer demos, more action noise; their cards in
data/demos/draws/<draw>/) are kept aside for checking that. Each method's rows on a draw are
fitted with the same settings as stages.md's cell (`experiments/stages.py --data
data/demos/draws/<draw>`, or `experiments/gpu_stages.sh` with the draw as a spec's DATA) and
stored in results/stages_draws_runs.jsonl; a cell takes only the rows whose demos are that
draw's (checksums, from the card where the .npz is not made here), so no draw's row can stand in
for another's. The shipped column reads results/stages_runs.jsonl, as stages.md does.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from experiments.stages_store import SPEC, table_cells  # noqa: E402
from spffo_jax.reporting import render, store  # noqa: E402

SHIPPED = REPO_ROOT / "data" / "demos"
DRAWS = REPO_ROOT / "data" / "demos" / "draws"


def demos_sets(draws_dir: Path = DRAWS) -> list[tuple[str, Path]]:
    """(column name, folder) of the shipped demos and of every draw with cards, in name order."""
    return [("shipped", SHIPPED)] + [(d.name, d) for d in sorted(draws_dir.iterdir()) if any(d.glob("*.json"))]


def card_facts(folder: Path, task: str) -> str:
    """What a column's demos are, from the task's card: demos, action noise, and how well one
    observation predicts the stage (held out, against the majority class)."""
    path = folder / f"{task}.json"
    if not path.exists():
        return "no card"
    card = json.loads(path.read_text())
    obs = card.get("mode_observability") or {}
    facts = f"{card['N']} demos, noise {card['dart_noise']:g}, generator seed {card['seed']}"
    if obs:
        facts += f"; one observation predicts the stage at {obs['accuracy']:.2f} (majority {obs['majority']:.2f})"
    return facts


def selections(columns, shipped_rows: list[dict], draw_rows: list[dict]) -> dict:
    """{column name: {(row, task): Selection}}: each column's cells on its own demos."""
    return {name: store.select_all(shipped_rows if folder == SHIPPED else draw_rows, table_cells(folder))
            for name, folder in columns}


def task_table(task: str, columns, sel: dict) -> list[str]:
    """One task: a row per method measured on any of the columns' demos, mean ± std over seeds."""
    names = [name for name, _ in columns]
    lines = ["| method | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for r in SPEC["rows"]:
        mine = [sel[name].get((r["row"], task)) for name in names]
        if any(s is not None and s.members for s in mine) and any(
                s is not None and s.members for s in mine[1:]):  # a row with a draw measured
            cells = ["" if s is None or not s.members else render.marked(s, render.fmt(s.stat("success"), 1, scale=100))
                     for s in mine]
            lines.append(f"| {r['row']} | " + " | ".join(cells) + " |")
    return lines


def per_seed(task: str, columns, sel: dict) -> list[str]:
    lines = []
    for name, _ in columns[1:]:
        for (row, t), s in sel[name].items():
            if t == task and s.members:
                lines.append(f"- {row}, {name}: " + ", ".join(f"{100 * v:.1f}" for v in s.values("success"))
                             + f" ({len(s.members)} seeds x {s.episodes} episodes)")
    return lines


def write(path: Path, shipped_runs: Path, draw_runs: Path, draws_dir: Path = DRAWS) -> list[str]:
    columns = demos_sets(draws_dir)
    draw_rows = store.read(draw_runs)
    sel = selections(columns, store.read(shipped_runs), draw_rows)
    tasks = [c["task"] for c in store.columns_of(SPEC)]
    text = ["# The staged tasks on fresh draws of the demos", "",
            "Success in percent of 32 MJX episodes per seed, mean ± population std over seeds (5 seeds unless "
            "marked), with the settings of `stages.md`'s row of the same name (its definitions), on the shipped "
            "demos (the `stages.md` cell) and on each fresh draw (`make draws`; rows in `stages_draws_runs.jsonl`, "
            "whose demos are the draw's by checksum). Written by `experiments/stages_draws.py`. A row is shown "
            "where some draw has it measured.", ""]
    tables = []
    for task in tasks:
        lines = task_table(task, columns, sel)
        tables += [f"## {task}", "", *lines, ""]
        text += [f"## {task}", "", *(f"- {name}: {card_facts(folder, task)}" for name, folder in columns), "",
                 *lines, "", "Per seed on the draws:", "", *(per_seed(task, columns, sel) or ["- none"]), ""]
    used = [s for cols in sel.values() for s in cols.values()]
    rest = store.unmatched(draw_rows, used)
    text += ["Rows of `stages_draws_runs.jsonl` no cell uses (other settings, seeds or episodes):", "",
             *([f"- {r['method']}, {r['task']}, seeds {r['seeds']} x {r['episodes']} episodes, {r['commit']}"
                for r in rest] or ["- none"]), ""]
    path.write_text("\n".join(text))
    return tables


@store.one_line_errors
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(REPO_ROOT / "results" / "stages_draws.md"))
    p.add_argument("--shipped-runs", default=str(REPO_ROOT / "results" / "stages_runs.jsonl"))
    p.add_argument("--draw-runs", default=str(REPO_ROOT / "results" / "stages_draws_runs.jsonl"))
    opts = p.parse_args(argv)
    print("\n".join(write(Path(opts.out), Path(opts.shipped_runs), Path(opts.draw_runs))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
