"""The staged tasks on other demo sets than the shipped ones: the fresh draws and the harder variants.

    .venv/bin/python experiments/stages_sets.py draws    # results/stages_draws.md (make stages-draws)
    .venv/bin/python experiments/stages_sets.py hard     # results/stages_hard.md (make stages-hard)

Why: a recipe developed on the shipped demos may be tuned to them, and the shipped tasks may be
too easy to separate options from a recurrent policy.
- **Draws** (`make draws`: other generator seeds, fewer demos, more action noise; cards in
  data/demos/draws/<draw>/) are kept aside for checking the first: one table per task, the
  shipped demos beside each draw.
- **Variants** (`make variants`; cards in data/demos/variants/<variant>/) are where structure
  should matter (today: patrol with 8, 16 and 32 demos): one table, a column per variant, and
  each variant's checks, which it must pass before its learners' cells count (below).

Each method's rows on a set are fitted with the settings of stages.md's row of the same name
(`experiments/stages.py --data <folder>`, or `experiments/gpu_stages.sh` with the folder as a
spec's DATA) and stored in the set's run file; a cell takes only the rows whose demos are that
folder's (checksums, from the card where the .npz is not made here), so no folder's row can
stand in for another's. The shipped column reads results/stages_runs.jsonl, as stages.md does.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import NamedTuple

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from experiments import stages_report  # noqa: E402
from experiments.stages import ORACLE  # noqa: E402
from experiments.stages_store import SETS_SPEC, SPEC, table_cells  # noqa: E402
from spffo_jax.reporting import render, store  # noqa: E402

SHIPPED = REPO_ROOT / "data" / "demos"
RESULTS = REPO_ROOT / "results"
#: A variant's checks: the expert and the oracle succeed in at least this share of episodes...
MIN_SUCCESS = 0.95
#: ... and one observation predicts the stage at most this much above the majority class.
MAX_OBSERVABILITY_MARGIN = 0.2


class Column(NamedTuple):
    name: str
    folder: Path
    task: str


def random_target_success(task: str) -> float:
    """Success of a policy that picks a target uniformly at random at every choice, from the env's
    definition: patrol's first visit is free and each of the other n_required - 1 must be the
    successor (1 in NUM_TARGETS); cue's one choice is 1 in NUM_CUES."""
    if task == "cue":
        from envs.cue import NUM_CUES

        return 1.0 / NUM_CUES
    import envs
    from envs.patrol import NUM_TARGETS

    return (1.0 / NUM_TARGETS) ** (envs.make(task).n_required - 1)


def card(folder: Path, task: str) -> dict | None:
    path = folder / f"{task}.json"
    return json.loads(path.read_text()) if path.exists() else None


def observability(column: Column) -> tuple[dict | None, str]:
    """(the stage's observability, where it was measured). A variant that is a prefix of the
    shipped demos (the same generator seed, noise and version, fewer demos) has the shipped env
    and expert, so it takes the shipped card's estimate: a classifier held out on 2-6 of 8-32
    demos estimates it poorly (its own estimate is listed beside)."""
    mine, shipped = card(column.folder, column.task), card(SHIPPED, column.task)
    same = mine and shipped and all(mine.get(k) == shipped.get(k) for k in ("seed", "dart_noise", "generator_version"))
    if same and mine["N"] < shipped["N"]:
        return shipped.get("mode_observability"), f"the shipped {shipped['N']} demos (the same env and expert)"
    return (mine or {}).get("mode_observability"), "its own demos"


def card_facts(column: Column) -> str:
    """What a column's demos are: demos, action noise, generator seed, how well one observation
    predicts the stage (held out, against the majority class)."""
    c = card(column.folder, column.task)
    if c is None:
        return "no card"
    facts = f"{c['N']} demos, noise {c['dart_noise']:g}, generator seed {c['seed']}"
    obs = c.get("mode_observability") or {}
    if obs:
        facts += f"; one observation predicts the stage at {obs['accuracy']:.2f} (majority {obs['majority']:.2f})"
    return facts


def selections(columns, shipped_rows: list[dict], set_rows: list[dict]) -> dict:
    """{column name: {(row, task): Selection}}: each column's cells on its own demos. A row that
    reads no demos (the scripted expert) is the same measurement on every set of its task's env."""
    demo_free = [r for r in shipped_rows if not r.get("data")]
    return {c.name: store.select_all(shipped_rows if c.folder == SHIPPED else set_rows + demo_free,
                                     table_cells(c.folder, SETS_SPEC)) for c in columns}


def _cell(sel: dict, column: Column, row: str):
    s = sel[column.name].get((row, column.task))
    return s if s is not None and s.members else None


def table(columns, sel: dict, rows=None) -> list[str]:
    """A row per method measured on any column off the shipped demos, mean ± std over seeds."""
    lines = ["| method | " + " | ".join(c.name for c in columns) + " |", "|---|" + "---|" * len(columns)]
    for r in SPEC["rows"]:
        if rows is not None and r["row"] not in rows:
            continue
        mine = [_cell(sel, c, r["row"]) for c in columns]
        if any(s is not None for s, c in zip(mine, columns) if c.folder != SHIPPED):
            cells = ["" if s is None else render.marked(s, render.fmt(s.stat("success"), 1, scale=100)) for s in mine]
            lines.append(f"| {r['row']} | " + " | ".join(cells) + " |")
    return lines


def checks(column: Column, sel: dict) -> tuple[bool | None, list[str]]:
    """(passed: True, False, or None while a check is unmeasured; one line per check) of a
    variant: expert and oracle >= MIN_SUCCESS, flat BC <= a random target choice, the stage's
    observability <= majority + MAX_OBSERVABILITY_MARGIN."""
    results, lines = [], []
    for row, test in (("Expert", "expert"), (ORACLE, "oracle")):
        s = _cell(sel, column, row)
        ok = None if s is None or not s.complete else s.stat("success")["mean"] >= MIN_SUCCESS
        results.append(ok)
        lines.append(f"{test} >= {100 * MIN_SUCCESS:.0f}%: "
                     + ("not measured at 5 seeds" if ok is None else f"{100 * s.stat('success')['mean']:.1f}%"))
    chance = random_target_success(column.task)
    s = _cell(sel, column, "BC")
    ok = None if s is None or not s.complete else s.stat("success")["mean"] <= chance
    results.append(ok)
    lines.append(f"BC <= a random target choice ({100 * chance:.1f}%): "
                 + ("not measured at 5 seeds" if ok is None else f"{100 * s.stat('success')['mean']:.1f}%"))
    obs, where = observability(column)
    ok = None if not obs else obs["accuracy"] - obs["majority"] <= MAX_OBSERVABILITY_MARGIN
    results.append(ok)
    lines.append(f"observability <= majority + {MAX_OBSERVABILITY_MARGIN:g}: "
                 + ("not measured" if not obs else f"{obs['accuracy']:.2f} against {obs['majority']:.2f}, on {where}"))
    passed = False if False in results else None if None in results else True
    return passed, lines


def per_seed(columns, sel: dict) -> list[str]:
    lines = []
    for c in columns:
        if c.folder == SHIPPED:
            continue
        for (row, task), s in sel[c.name].items():
            if task == c.task and s.members:
                facts = [f"{len(s.members)} seeds x {s.episodes} episodes", *stages_report.fit_facts(s)]
                lines.append(f"- {row}, {c.name}: " + ", ".join(f"{100 * v:.1f}" for v in s.values("success"))
                             + f" ({'; '.join(facts)})")
    return lines


def demos_curves(columns, sel: dict) -> dict:
    """{row: [(demos, mean success, std)]} of every row measured at 5 seeds on at least two of the
    columns of patrol (the few-demo variants, with the shipped demos' cell as the full set)."""
    points: dict = {}
    for c in columns:
        n = (card(c.folder, c.task) or {}).get("N")
        for r in SPEC["rows"]:
            s = _cell(sel, c, r["row"])
            if c.task == "patrol" and n and s is not None and s.complete and r["row"] != "Expert":
                stat = s.stat("success")
                points.setdefault(r["row"], []).append((n, 100 * stat["mean"], 100 * stat["std"]))
    return {row: sorted(pts) for row, pts in points.items() if len(pts) >= 2}


def demos_figure(path: Path, curves: dict) -> None:
    """Success against the number of demos, one line per row (mean ± std over seeds)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for row, pts in curves.items():
        n, mean, std = (np.asarray(v) for v in zip(*pts))
        ax.errorbar(n, mean, yerr=std, marker="o", capsize=3, label=row)
    ax.set_xscale("log", base=2)
    ticks = sorted({n for pts in curves.values() for n, _, _ in pts})
    ax.set_xticks(ticks, [str(n) for n in ticks])
    ax.minorticks_off()
    ax.set_xlabel("demonstrations (patrol)")
    ax.set_ylabel("success, % (mean ± std over 5 seeds)")
    ax.set_ylim(-5, 105)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def folders(root: Path) -> list[Path]:
    return sorted(d for d in root.iterdir() if d.is_dir() and any(d.glob("*.json"))) if root.exists() else []


def _unused(set_rows, sel) -> list[str]:
    used = [s for cols in sel.values() for s in cols.values()]
    return [f"- {r['method']}, {r['task']}, seeds {r['seeds']} x {r['episodes']} episodes, {r['commit']}"
            for r in store.unmatched(set_rows, used)] or ["- none"]


def write_draws(path: Path, shipped_runs: Path, draw_runs: Path, draws_dir: Path) -> list[str]:
    """One table per task: the shipped demos, then each draw."""
    tasks = [c["task"] for c in store.columns_of(SPEC)]
    columns = [Column(name, folder, t) for t in tasks
               for name, folder in [("shipped", SHIPPED)] + [(d.name, d) for d in folders(draws_dir)]]
    set_rows = store.read(draw_runs)
    sel = selections(columns, store.read(shipped_runs), set_rows)
    text = ["# The staged tasks on fresh draws of the demos", "",
            "Success in percent of 32 MJX episodes per seed, mean ± population std over seeds (5 seeds unless "
            "marked), with the settings of `stages.md`'s row of the same name (its definitions), on the shipped "
            "demos (the `stages.md` cell) and on each fresh draw (`make draws`; rows in `stages_draws_runs.jsonl`, "
            "whose demos are the draw's by checksum). Written by `experiments/stages_sets.py draws`. A row is "
            "shown where some draw has it measured.", ""]
    tables = []
    for task in tasks:
        mine = [c for c in columns if c.task == task]
        lines = table(mine, sel)
        tables += [f"## {task}", "", *lines, ""]
        text += [f"## {task}", "", *(f"- {c.name}: {card_facts(c)}" for c in mine), "", *lines, "",
                 "Per seed on the draws:", "", *(per_seed(mine, sel) or ["- none"]), ""]
    text += ["Rows of `stages_draws_runs.jsonl` no cell uses (other settings, seeds or episodes, or each seed "
             "measured again in a later row):", "",
             *_unused(set_rows, sel), ""]
    path.write_text("\n".join(text))
    return tables


def write_hard(path: Path, shipped_runs: Path, hard_runs: Path, variants_dir: Path) -> list[str]:
    """One table, a column per variant (its task from its card), and each variant's checks."""
    cards = {d: json.loads(next(d.glob("*.json")).read_text()) for d in folders(variants_dir)}
    order = sorted(cards, key=lambda d: (cards[d]["task"], cards[d]["N"]))  # patrol_n8 before patrol_n16
    columns = [Column(d.name, d, cards[d]["task"]) for d in order]
    set_rows = store.read(hard_runs)
    shipped_patrol = Column("patrol (shipped)", SHIPPED, "patrol")  # the full-data end of the curves
    sel = selections([shipped_patrol, *columns], store.read(shipped_runs), set_rows)
    verdicts = {c.name: checks(c, sel) for c in columns}
    lines = table(columns, sel)
    curves = demos_curves([shipped_patrol, *columns], sel)
    figure = path.with_name(path.stem + "_demos.png")
    if curves:  # only measured cells are drawn
        demos_figure(figure, curves)
    text = ["# The staged tasks, harder variants", "",
            "Success in percent of 32 MJX episodes per seed, mean ± population std over seeds (ddof 0; 5 seeds "
            "unless marked), with the settings of `stages.md`'s row of the same name (its definitions); SPFFO's "
            "row is the library's defaults, not tuned on any variant. Variants: `make variants`; rows in "
            "`stages_hard_runs.jsonl`, whose demos are the variant's by checksum. Written by "
            "`experiments/stages_sets.py hard`.", "",
            "A variant counts once it passes its checks, measured before its learners: the expert and the oracle "
            f"(BC given the true stage) succeed in at least {100 * MIN_SUCCESS:.0f}% of episodes, flat BC at most as "
            "often as a policy that picks a target uniformly at random, and one observation predicts the stage at "
            f"no more than the majority class + {MAX_OBSERVABILITY_MARGIN:g}.", ""]
    for c in columns:
        passed, lines_c = verdicts[c.name]
        state = {True: "passes", False: "FAILS", None: "checks not all measured"}[passed]
        text += [f"- **{c.name}** ({c.task}; {card_facts(c)}): {state}", *(f"  - {x}" for x in lines_c)]
    text += ["", *lines, ""]
    if curves:
        text += [f"![success against the number of demos]({figure.name})", "",
                 f"`{figure.name}`: success on patrol against the number of demos (the variants' cells and the "
                 "shipped 96 demos' `stages.md` cell), each row measured at 5 seeds on at least two of them.", ""]
    text += ["Per seed:", "", *(per_seed(columns, sel) or ["- none"]), "",
             "Rows of `stages_hard_runs.jsonl` no cell uses (other settings, seeds or episodes, or each seed "
             "measured again in a later row):", "",
             *_unused(set_rows, sel), ""]
    path.write_text("\n".join(text))
    return lines


SETS = {"draws": (write_draws, "stages_draws.md", "stages_draws_runs.jsonl", SHIPPED / "draws"),
        "hard": (write_hard, "stages_hard.md", "stages_hard_runs.jsonl", SHIPPED / "variants")}


@store.one_line_errors
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("set", choices=list(SETS), help="draws: the fresh draws; hard: the harder variants")
    p.add_argument("--out", default=None, help="default: results/stages_<set>.md")
    p.add_argument("--shipped-runs", default=str(RESULTS / "stages_runs.jsonl"))
    p.add_argument("--runs", default=None, help="the set's rows (default: results/stages_<set>_runs.jsonl)")
    opts = p.parse_args(argv)
    write, out, runs, root = SETS[opts.set]
    lines = write(Path(opts.out or RESULTS / out), Path(opts.shipped_runs), Path(opts.runs or RESULTS / runs), root)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
