"""How many restarts the default fit needs, and what they cost: results/restarts.md.

    .venv/bin/python experiments/restarts.py --out results

On problems where EM falls into bad optima (64 demos of up to 200 steps, 3 hidden modes: the
switching-linear point, the second-order point mass, the hidden stage; spffo_jax/data/synthetic.py),
one program fits S independent initialisations (seeds 0..S-1, one restart each). Every seed's
held-out recovery and log-likelihood are recorded; a fit with R restarts per seed is then
simulated exactly by choosing, within each group of R consecutive seeds, the one with the best
held-out log-likelihood (what `loop.run` does with `Config.restarts = R`). The wall time of one
program of 1 and of R members is measured beside it.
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

PROBLEMS = {
    "switching_linear": dict(num_trajectories=64, horizon=200, num_modes=3, min_length=100),
    "point_mass": dict(num_trajectories=64, horizon=200, num_modes=3, min_length=100),
    "hidden_stage": dict(num_trajectories=64, horizon=200, num_modes=3, min_length=100),
}


def probe(family: str, data_seeds, members: int, max_epochs: int) -> list[dict]:
    rows = []
    for data_seed in data_seeds:
        ds = synthetic.GENERATORS[family](seed=data_seed, **PROBLEMS[family])
        cfg = spffo.Config(num_options=3, max_epochs=max_epochs, restarts=1)
        t0 = time.time()
        result = spffo.fit(ds, cfg, seeds=list(range(members)), progress=False)
        wall = time.time() - t0
        test = ds.subset(result.report_indices)
        curve = np.asarray(result.history["selection_score"], float)  # [epochs, members], NaN between chunks
        best_so_far = np.fmax.accumulate(np.where(np.isnan(curve), -np.inf, curve), axis=0)
        for i in range(members):
            rec = option_recovery(np.asarray(spffo.segment(result, test, i)), test.mode, test.mask)["accuracy"]
            rows.append({"family": family, "data_seed": data_seed, "init": i, "recovery": rec,
                         "heldout_ll": float(result.heldout_ll[i]), "epochs": int(result.epochs_run),
                         # the best held-out score by these epochs: would an early choice pick the same init?
                         "heldout_by": {str(e): float(best_so_far[min(e, len(curve)) - 1, i]) for e in EARLY},
                         "wall_s_all_members": wall})
    return rows


EARLY = (50, 100, 200, 300, 500)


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


def timing(members=(1, 4, 8), max_epochs: int = 300) -> list[dict]:
    """Wall time of one fit (compile included, as a user meets it) with 1 and R members."""
    ds = synthetic.GENERATORS["switching_linear"](seed=0, **PROBLEMS["switching_linear"])
    prov, rows = summary.provenance(), []
    for m in members:
        cfg = spffo.Config(num_options=3, max_epochs=max_epochs, patience=None, restarts=m)
        t0 = time.time()
        spffo.fit(ds, cfg, seeds=[0], progress=False)
        rows.append({"members": m, "epochs": max_epochs, "wall_s": time.time() - t0, "problem": "switching_linear",
                     **{k: prov[k] for k in ("device", "backend", "commit", "date", "jax")}})
        print(f"restarts = {m}: {rows[-1]['wall_s']:.1f} s", flush=True)
    return rows


def timing_lines(rows: list[dict]) -> list[str]:
    md = ["Wall time of one fit (switching_linear, 64 demos, K = 3, 300 epochs without early stopping, compile "
          "included), by device: restarts are members of one compiled program.", "",
          "| device | commit | date | restarts = 1 | restarts = 4 | restarts = 8 | cost of 4 |", "|---|---|---|---|---|---|---|"]
    for key in sorted({(r["device"], r["commit"], r["date"][:10]) for r in rows}):
        by = {r["members"]: r["wall_s"] for r in rows if (r["device"], r["commit"], r["date"][:10]) == key}
        cell = lambda m: f"{by[m]:.0f} s" if m in by else "-"
        cost = f"{by[4] / by[1]:.1f}x" if 1 in by and 4 in by else "-"
        md.append(f"| {key[0]} | {key[1]} | {key[2]} | {cell(1)} | {cell(4)} | {cell(8)} | {cost} |")
    return md


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results")
    p.add_argument("--data-seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    p.add_argument("--members", type=int, default=8)
    p.add_argument("--max-epochs", type=int, default=1500)
    p.add_argument("--families", nargs="+", default=list(PROBLEMS))
    p.add_argument("--timing-only", action="store_true",
                   help="only time fits of 1, 4 and 8 members on this device, appended to OUT/restarts_timing.jsonl")
    opts = p.parse_args(argv)
    out = Path(opts.out)
    timing_path = out / "restarts_timing.jsonl"
    timed = [json.loads(x) for x in timing_path.read_text().splitlines()] if timing_path.exists() else []
    if opts.timing_only or not any(r["backend"] == "cpu" for r in timed):
        new = timing()
        timed += new
        with open(timing_path, "a") as f:
            f.writelines(json.dumps(r) + "\n" for r in new)
    if opts.timing_only:
        return 0
    rows_path = out / "restarts_runs.jsonl"
    rows = [json.loads(x) for x in rows_path.read_text().splitlines()] if rows_path.exists() else []
    for family in opts.families:
        if any(r["family"] == family for r in rows):
            continue
        new = probe(family, opts.data_seeds, opts.members, opts.max_epochs)
        rows += new
        with open(rows_path, "a") as f:
            f.writelines(json.dumps(r) + "\n" for r in new)
        print(family, [round(r["recovery"], 3) for r in new], flush=True)
    prov = summary.provenance()
    md = ["# Restarts: how many the default fit needs (`experiments/restarts.py`)", "",
          f"{opts.members} initialisations of each of {len(opts.data_seeds)} datasets per problem (64 demos of "
          f"100-200 steps, 3 hidden modes, K = 3, {opts.max_epochs} epochs at most, every other setting the default). "
          "A fit with R restarts keeps the initialisation with the best held-out log-likelihood; its recovery "
          "below is exact for every disjoint group of R initialisations. Device "
          f"{prov['device']}, commit {prov['commit']}.", "",
          "| problem | R | fits | recovery mean | recovery min | fits >= 0.85 | fits >= 0.9 |", "|---|---|---|---|---|---|---|"]
    for family in opts.families:
        fam = [r for r in rows if r["family"] == family]
        for r in (1, 2, 4, 8):
            if r > opts.members:
                continue
            rec = np.array(simulate(fam, r))
            md.append(f"| {family} | {r} | {len(rec)} | {rec.mean():.3f} | {rec.min():.3f} | "
                      f"{int((rec >= 0.85).sum())}/{len(rec)} | {int((rec >= 0.9).sum())}/{len(rec)} |")
    md += ["", "An early choice: the restart with the best held-out score by epoch E is the one kept (its "
           "recovery at the end of its fit); if it matches the choice at the end, a fit could train R "
           "initialisations for E epochs and only the leader after.", "",
           "| problem | R | " + " | ".join(f"E = {e}" for e in EARLY) + " | at the end |",
           "|---|---|" + "---|" * (len(EARLY) + 1)]
    for family in opts.families:
        fam = [r for r in rows if r["family"] == family]
        for r in (2, 4, 8):
            if r > opts.members:
                continue
            cells = [simulate(fam, r, by=e) for e in EARLY] + [simulate(fam, r)]
            md.append(f"| {family} | {r} | " + " | ".join(
                f"{np.mean(c):.3f} (min {np.min(c):.2f})" for c in cells) + " |")
    md += ["", "Per initialisation (recovery, held-out log-likelihood per step):", ""]
    for family in opts.families:
        for ds_seed in opts.data_seeds:
            mine = [r for r in rows if r["family"] == family and r["data_seed"] == ds_seed]
            md.append(f"- {family}, data seed {ds_seed}: " + ", ".join(
                f"{r['recovery']:.2f} ({r['heldout_ll']:.2f})" for r in sorted(mine, key=lambda x: x["init"])))
    md += [""] + timing_lines(timed) + [""]
    (out / "restarts.md").write_text("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
