"""How many restarts the default fit needs, and what they cost: results/restarts.md.

    .venv/bin/python experiments/restarts.py --out results

On problems where EM falls into bad optima (64 demos of up to 200 steps, 3 hidden modes: the
switching-linear point, the second-order point mass, the hidden stage; spffo_jax/data/synthetic.py),
one program fits S independent random initialisations (seeds 0..S-1, one restart each). Every
seed's held-out recovery and log-likelihood are recorded; a fit with R restarts per seed is then
simulated exactly by choosing, within each group of R consecutive seeds, the one with the best
held-out log-likelihood (what `loop.run` does with `Config.restarts = R`). The wall time of one
program of 1 and of R members is measured beside it. Each dataset's probe and each timing is a
row of the run store (OUT/restarts_runs.jsonl, OUT/restarts_timing.jsonl) with its settings,
commit, device and date; the tables show the rows of SPEC's settings, every other row apart.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from spffo_jax import spffo
from spffo_jax.data import synthetic
from spffo_jax.evaluation import summary
from spffo_jax.evaluation.metrics import option_recovery
from spffo_jax.reporting import render, store

PROBLEMS = {
    "switching_linear": dict(num_trajectories=64, horizon=200, num_modes=3, min_length=100),
    "point_mass": dict(num_trajectories=64, horizon=200, num_modes=3, min_length=100),
    "hidden_stage": dict(num_trajectories=64, horizon=200, num_modes=3, min_length=100),
}
EARLY = (50, 100, 200, 300, 500)
#: The table of restarts.md (store.py's spec): 8 initialisations (the seeds) of each of data seeds 0
#: and 1 of every problem, 1500 epochs at most. Each initialisation starts at random (init
#: "random"): the probe asks how many random starts a fit needs, so the default start of restart 0
#: (linear_hmm, since 2026-12-20) is not one of them.
SPEC = {"title": "restarts.md", "seeds": list(range(8)), "episodes": None,
        "settings": {"num_options": 3, "restarts": 1, "init": "random", "max_epochs": 1500, **store.LEGACY_SPLIT},
        "rows": [{"row": f, "method": "spffo", "task": f} for f in PROBLEMS],
        "columns": [{"column": f"data seed {d}", "task": None, "settings": {"data_seed": d}} for d in (0, 1)]}


def defaults(method: str, family: str) -> dict:
    """SPFFO's defaults on one problem: its Config and the generator's settings."""
    return {**spffo.Config().to_json(), **PROBLEMS[family]}


def probe_config(max_epochs: int) -> spffo.Config:
    """The probe's fit: the spec's settings, `max_epochs` at most."""
    return spffo.Config(**{**SPEC["settings"], "max_epochs": max_epochs})


def fit_settings(family: str, data_seed: int, cfg: spffo.Config) -> dict:
    """What the run store keys a fit on a generated problem by: its Config, the problem, the data seed."""
    return {**cfg.to_json(), **PROBLEMS[family], "data_seed": data_seed}


def probe(family: str, data_seed: int, members: int, max_epochs: int) -> dict:
    """The run store's row of one dataset: `members` initialisations fitted in one program, each
    one's held-out recovery, log-likelihood and best held-out score by each epoch of EARLY."""
    cfg = probe_config(max_epochs)
    settings = fit_settings(family, data_seed, cfg)
    ds = synthetic.GENERATORS[family](seed=data_seed, **PROBLEMS[family])
    t0 = time.time()
    result = spffo.fit(ds, cfg, seeds=list(range(members)), progress=False)
    wall = time.time() - t0
    test = ds.subset(result.report_indices)
    curve = np.asarray(result.history["selection_score"], float)  # [epochs, members], NaN between chunks
    best_so_far = np.fmax.accumulate(np.where(np.isnan(curve), -np.inf, curve), axis=0)
    values = {"recovery": [], "heldout_ll": [], "epochs": [], "heldout_by": []}
    for i in range(members):
        values["recovery"].append(option_recovery(np.asarray(spffo.segment(result, test, i)), test.mode,
                                                  test.mask)["accuracy"])
        values["heldout_ll"].append(float(result.heldout_ll[i]))
        values["epochs"].append(int(result.epochs_run))
        # the best held-out score by these epochs: would an early choice pick the same init?
        values["heldout_by"].append({str(e): float(best_so_far[min(e, len(curve)) - 1, i]) for e in EARLY})
    prov = summary.provenance()
    return {"method": "spffo", "task": family, "settings": settings, "data": {}, "episodes": None,
            "seeds": list(range(members)), "values": values, "commit": prov["commit"], "device": prov["device"],
            "date": prov["date"], "run": "experiments/restarts.py", "provenance": "measured",
            "extra": {"wall_s_all_members": wall}}


def inits(sel) -> list[dict]:
    """One dict per initialisation of a cell (its data seed, init, recovery, held-out scores)."""
    return [{"data_seed": r["settings"]["data_seed"], "init": seed,
             **{k: r["values"][k][r["seeds"].index(seed)] for k in ("recovery", "heldout_ll", "heldout_by")}}
            for seed, r in sel.members.items()]


def simulate(rows: list[dict], r: int, by: int | None = None) -> list[float]:
    """Recovery of each (data seed, group of r inits) when the best held-out one is kept (by the
    end of the fit, or by epoch `by`: a tournament that trains only the leader on)."""
    score = (lambda x: x["heldout_ll"]) if by is None else (lambda x: x["heldout_by"][str(by)])
    out = []
    for data_seed in sorted({x["data_seed"] for x in rows}):
        mine = sorted((x for x in rows if x["data_seed"] == data_seed), key=lambda x: x["init"])
        for g in range(len(mine) // r):
            group = mine[g * r:(g + 1) * r]
            out.append(max(group, key=score)["recovery"])
    return out


def timing_config(members: int, max_epochs: int = 300) -> spffo.Config:
    """The timed fit (on switching_linear's data seed 0): `members` restarts, no early stopping."""
    return spffo.Config(num_options=3, max_epochs=max_epochs, patience=None, restarts=members)


def timing(members=(1, 4, 8), max_epochs: int = 300) -> list[dict]:
    """Wall time of one fit (compile included, as a user meets it) with 1 and R members: rows of
    the run store (restarts_timing.jsonl), one per R."""
    ds = synthetic.GENERATORS["switching_linear"](seed=0, **PROBLEMS["switching_linear"])
    prov, rows = summary.provenance(), []
    for m in members:
        cfg = timing_config(m, max_epochs)
        t0 = time.time()
        spffo.fit(ds, cfg, seeds=[0], progress=False)
        rows.append({"method": "spffo", "task": "switching_linear", "settings": fit_settings("switching_linear", 0, cfg),
                     "data": {}, "episodes": None,
                     "seeds": [0], "values": {"wall_s": [time.time() - t0]}, "commit": prov["commit"],
                     "device": prov["device"], "date": prov["date"], "run": "experiments/restarts.py --timing-only",
                     "provenance": "measured", "extra": {"backend": prov["backend"], "jax": prov["jax"]}})
        print(f"restarts = {m}: {rows[-1]['values']['wall_s'][0]:.1f} s", flush=True)
    return rows


def timing_lines(rows: list[dict]) -> list[str]:
    """By device, commit, date and fit (restarts aside): the wall time of 1, 4 and 8 members, and
    how the fit differs from today's timed one; a number typed in from an older table is not
    shown, only where it came from."""
    def fit(settings):
        return store.canonical({k: v for k, v in settings.items() if k != "restarts"})

    md = ["Wall time of one fit (switching_linear, 64 demos, K = 3, 300 epochs without early stopping, compile "
          "included), by device: restarts are members of one compiled program.", "",
          "| device | commit | date | restarts = 1 | restarts = 4 | restarts = 8 | cost of 4 | fit, where not today's |",
          "|---|---|---|---|---|---|---|---|"]
    now = fit(fit_settings("switching_linear", 0, timing_config(1)))
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["device"], str(r["commit"]), r["date"][:10], json.dumps(fit(r["settings"]))), []).append(r)
    for (device, commit, date, _), group in sorted(groups.items()):
        by = {r["settings"]["restarts"]: r["values"]["wall_s"][0] for r in group if r["provenance"] == "measured"}
        typed = {r["settings"]["restarts"] for r in group if r["provenance"] == "typed_in"}
        cells = [f"{by[m]:.0f} s" if m in by else "not rerun" if m in typed else "-" for m in (1, 4, 8)]
        cost = f"{by[4] / by[1]:.1f}x" if 1 in by and 4 in by else "-"
        diff = store.differences(fit(group[0]["settings"]), now)
        md.append(f"| {device} | {commit} | {date} | {' | '.join(cells)} | {cost} | {render.describe(diff) if diff else ''} |")
    for src in sorted({r["source"] for r in rows if r["provenance"] == "typed_in"}):
        md += ["", f"'not rerun': {src}."]
    return md


@store.one_line_errors
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results")
    p.add_argument("--data-seeds", type=int, nargs="+", default=[c["settings"]["data_seed"] for c in SPEC["columns"]])
    p.add_argument("--members", type=int, default=len(SPEC["seeds"]))
    p.add_argument("--max-epochs", type=int, default=SPEC["settings"]["max_epochs"])
    p.add_argument("--families", nargs="+", default=list(PROBLEMS))
    p.add_argument("--timing-only", action="store_true",
                   help="only time fits of 1, 4 and 8 members on this device, appended to OUT/restarts_timing.jsonl")
    p.add_argument("--table-only", action="store_true",
                   help="fit nothing: rewrite OUT/restarts.md from the stored rows (a dataset not probed yet says so)")
    opts = p.parse_args(argv)
    out = Path(opts.out)
    timing_path = out / "restarts_timing.jsonl"
    timed = store.read(timing_path)
    measured_cpu = any(r.get("extra", {}).get("backend") == "cpu" and r["provenance"] == "measured" for r in timed)
    if opts.timing_only or not (measured_cpu or opts.table_only):
        for row in timing():
            timed.append(store.add(timing_path, row))
    if opts.timing_only:
        return 0
    rows_path = out / "restarts_runs.jsonl"
    rows = store.read(rows_path)
    cells = store.cells(SPEC, defaults)
    for family in [] if opts.table_only else opts.families:
        for data_seed in opts.data_seeds:
            want = store.canonical(fit_settings(family, data_seed, probe_config(opts.max_epochs)))
            if any(r["task"] == family and store.canonical(store.fill(r["settings"], defaults("spffo", family))) == want and
                   set(r["seeds"]) >= set(range(opts.members)) for r in rows):
                continue  # this dataset's probe is stored with these settings: not again
            row = store.add(rows_path, probe(family, data_seed, opts.members, opts.max_epochs))
            rows.append(row)
            print(family, data_seed, [round(x, 3) for x in row["values"]["recovery"]], flush=True)
    sel = store.select_all(rows, cells)
    used = [r for s in sel.values() for r in s.rows]
    md = ["# Restarts: how many the default fit needs (`experiments/restarts.py`)", "",
          "| row | method | settings that differ from the method's defaults |", "|---|---|---|",
          "| every problem and data seed | SPFFO | "
          f"{render.describe({k: v for k, v in cells[0].overrides.items() if k != 'data_seed'})} |", "",
          f"Every cell needs initialisations {render.span(SPEC['seeds'])} (the fit's seeds) of each of data seeds "
          f"{render.span([c['settings']['data_seed'] for c in SPEC['columns']])}: 64 demos of 100-200 steps, 3 hidden "
          "modes. A fit with R restarts keeps the initialisation with the best held-out log-likelihood; its recovery "
          "below is exact for every disjoint group of R initialisations. "
          + (f"From the rows of `restarts_runs.jsonl` of these settings ({render.provenance(used)})." if used else ""),
          "", "| problem | data seeds | R | fits | recovery mean | recovery min | fits >= 0.85 | fits >= 0.9 |",
          "|---|---|---|---|---|---|---|---|"]
    for family in PROBLEMS:
        fam = [x for c in cells if c.task == family for x in inits(sel[(c.row, c.column)])]
        seeds = ", ".join(map(str, sorted({x["data_seed"] for x in fam})))
        want = [c["settings"]["data_seed"] for c in SPEC["columns"]]
        if seeds != ", ".join(map(str, want)):
            seeds += f" (of {', '.join(map(str, want))})"
        for r in (1, 2, 4, 8):
            rec = np.array(simulate(fam, r))
            if r <= len(SPEC["seeds"]) and rec.size:
                md.append(f"| {family} | {seeds} | {r} | {len(rec)} | {rec.mean():.3f} | "
                          f"{rec.min():.3f} | {int((rec >= 0.85).sum())}/{len(rec)} | {int((rec >= 0.9).sum())}/{len(rec)} |")
    md += ["", "An early choice: the restart with the best held-out score by epoch E is the one kept (its "
           "recovery at the end of its fit); if it matches the choice at the end, a fit could train R "
           "initialisations for E epochs and only the leader after.", "",
           "| problem | R | " + " | ".join(f"E = {e}" for e in EARLY) + " | at the end |",
           "|---|---|" + "---|" * (len(EARLY) + 1)]
    for family in PROBLEMS:
        fam = [x for c in cells if c.task == family for x in inits(sel[(c.row, c.column)])]
        for r in (2, 4, 8):
            cells_r = [simulate(fam, r, by=e) for e in EARLY] + [simulate(fam, r)]
            if fam and r <= len(SPEC["seeds"]):
                md.append(f"| {family} | {r} | " + " | ".join(
                    f"{np.mean(c):.3f} (min {np.min(c):.2f})" for c in cells_r) + " |")
    md += ["", "Per initialisation (recovery, held-out log-likelihood per step):", ""]
    for c in cells:
        mine = sorted(inits(sel[(c.row, c.column)]), key=lambda x: x["init"])
        md.append(f"- {c.task}, {c.column}: " + (", ".join(f"{x['recovery']:.2f} ({x['heldout_ll']:.2f})" for x in mine)
                                                 or "not run"))
    rest = store.unmatched(rows, sel.values())
    if rest:
        md += ["", "Other rows in `restarts_runs.jsonl` (not in the tables above):", "",
               *render.others(rest, cells, lambda r: f"{r['task']}, data seed {r['settings'].get('data_seed')}")]
    md += [""] + timing_lines(timed) + [""]
    (out / "restarts.md").write_text("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
