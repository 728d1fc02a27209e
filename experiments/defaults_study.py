"""Which library defaults let SPFFO find the options that carry a staged task's stage.

    .venv/bin/python experiments/defaults_study.py --task patrol --cfg '{"init": "auto", "min_std": 0.3}'
    .venv/bin/python experiments/defaults_study.py --report          # results/defaults_study.md

Each call fits `spffo.fit(demos, Config(**CFG))` (the library's defaults with CFG's fields on top:
K = 4, 3000 epochs, the three-way split) on one staged task's demos, rolls its deterministic policy
out in the MJX env (experiments/stage_policy.py) and appends one JSON line to
results/defaults_study.jsonl: success per seed, how well its options match the stage on the
held-out demos, every restart's validation score and which one each seed kept, with commit,
device and date. Probes, not cells: results/stages.md's rows are the 5-seed table. `--data DIR`
reads a fresh draw (`make draws`) instead of the shipped demos.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from envs.registry import STAGED_NAMES  # noqa: E402
from experiments import stages  # noqa: E402
from experiments.stage_policy import emit, evaluate  # noqa: E402
from spffo_jax import data as D  # noqa: E402
from spffo_jax.pipeline import methods  # noqa: E402
from spffo_jax.spffo.warm_start import DECISION_THRESHOLDS  # noqa: E402

RUNS = REPO_ROOT / "results" / "defaults_study.jsonl"
REPORT = REPO_ROOT / "results" / "defaults_study.md"


def probe(task: str, fields: dict, seeds, episodes: int, data_dir: Path) -> dict:
    method = methods.get("spffo")
    path = Path(data_dir) / f"{task}.npz"
    demos = D.Demonstrations.load(path)
    t0 = time.time()
    result = method.fit(demos, method.config(**fields), seeds=seeds, progress=False, log=lambda s: print(s, flush=True))
    fit_s = time.time() - t0
    policies = stages._deterministic_policies(method, result, task, demos)
    return {"task": task, "data": D.checksums(path), "data_dir": _where(data_dir),
            "cfg": fields, "window": result.cfg.train_window, "seeds": list(seeds), "episodes": episodes,
            "success": [evaluate(p, episodes, s) for p, s in zip(policies, seeds)],
            "option_match": [p.option_match for p in policies],
            "chosen_restart": np.asarray(result.chosen_restart).tolist(),
            "restart_scores": np.round(np.asarray(result.restart_scores), 4).tolist(), "fit_s": round(fit_s)}


def starts(task: str, num_options: int, data_dir: Path, decision: tuple[float, float] | None = None) -> dict:
    """How well each warm start's labels (drawn on the training split, seed 0, as a fit's restarts
    draw them) match the stage success needs (stages.OPTION_LABELS), before any EM. `decision`
    (low, high): decision_points' run thresholds as fractions of its top spread, in place of
    warm_start.DECISION_THRESHOLDS (a diagnosis of that start on noisier demos, not a default)."""
    from spffo_jax.evaluation.metrics import option_recovery
    from spffo_jax.spffo import warm_start
    from spffo_jax.training import split as splits

    method = methods.get("spffo")
    path = Path(data_dir) / f"{task}.npz"
    demos = D.Demonstrations.load(path)
    train = demos.subset(splits.of(demos, method.config()).train)
    target = stages.OPTION_LABELS[task](train)
    low, high = decision or DECISION_THRESHOLDS
    match = {k: round(option_recovery(warm_start.labels_for(k, train, num_options, 0, decision=(low, high)), target,
                                      train.mask)["accuracy"], 3)
             for k in warm_start.AUTO_STARTS if k != "random"}
    return {"kind": "starts", "task": task, "data": D.checksums(path), "data_dir": _where(data_dir),
            "num_options": num_options, "start_match": match, "decision": [low, high]}


def _where(data_dir) -> str:
    where = Path(data_dir).resolve()
    return str(where.relative_to(REPO_ROOT)) if where.is_relative_to(REPO_ROOT) else str(data_dir)


def _seeds(seeds) -> str:
    """'seed 3' or 'seeds 0-4': which training seeds a probe ran, so that a probe of one weak seed
    of a 5-seed row reads as that seed's, not as seed 0's."""
    seeds = list(seeds)
    if len(seeds) == 1:
        return f"seed {seeds[0]}"
    if seeds == list(range(seeds[0], seeds[0] + len(seeds))):
        return f"seeds {seeds[0]}-{seeds[-1]}"
    return "seeds " + ", ".join(map(str, seeds))


def _five_seed_table(rows: list[dict]) -> list[str]:
    """The probes of 5 seeds or more side by side: one line per task and demo set, one column per
    fields tried, success as mean ± population std (ddof 0) over the seeds. A later probe of the
    same task, demos and fields replaces an earlier one in its cell (the list above keeps both)."""
    wide = [r for r in rows if len(r["seeds"]) >= 5]
    if not wide:
        return []
    fields = list(dict.fromkeys(json.dumps(r["cfg"]) for r in wide))
    sets = sorted({(r["task"], r.get("data_dir", "data/demos")) for r in wide})
    cells = {(r["task"], r.get("data_dir", "data/demos"), json.dumps(r["cfg"])): r for r in wide}
    out = ["", "The probes of 5 or more seeds side by side (success %, mean ± population std over the seeds; "
           "seeds x episodes, device and commit in parentheses where they differ from the first's; the defaults' own 5-seed "
           "cells are `stages.md`'s and `stages_draws.md`'s \"SPFFO (library defaults)\" rows):", "",
           "| task | demos | " + " | ".join(f"`{f}`" for f in fields) + " |", "|---|---|" + "---|" * len(fields)]
    first = wide[0]
    how = lambda x: (len(x["seeds"]), x["episodes"], x["device"], x["commit"])  # noqa: E731
    for task, demos in sets:
        row = []
        for f in fields:
            r = cells.get((task, demos, f))
            if r is None:
                row.append("")
                continue
            v = 100 * np.asarray(r["success"], float)
            note = "" if how(r) == how(first) else f" ({len(r['seeds'])} x {r['episodes']}, {r['device']}, {r['commit']})"
            row.append(f"{v.mean():.1f} ± {v.std():.1f}{note}")
        out.append(f"| {task} | {demos} | " + " | ".join(row) + " |")
    return out + ["", f"First: {len(first['seeds'])} seeds x {first['episodes']} episodes on {first['device']}, "
                      f"commit {first['commit']}."]


def report(rows: list[dict]) -> str:
    lines = ["# SPFFO's library defaults on the staged tasks: probes", "",
             "Written by `experiments/defaults_study.py --report` from `results/defaults_study.jsonl`. Each row: "
             "`spffo.fit` with `Config()`'s defaults (K = 4, 3000 epochs, 4 restarts, the three-way split) and "
             "the fields shown; success in % of the MJX episodes per seed; the options' match with the stage on "
             "the held-out demos; each restart's validation score per step, the kept restart marked *. Restarts "
             "under init auto: linear_hmm, decision_points, piece_mixture, random.", "",
             "| task | demos | fields on top of the defaults | pieces | success % per seed | option match | "
             "restart scores | device, commit |", "|---|---|---|---|---|---|---|---|"]
    start_rows = [r for r in rows if r.get("kind") == "starts"]
    rows = [r for r in rows if r.get("kind") != "starts"]
    for r in rows:
        scores = "; ".join(", ".join(f"{v:.4f}{'*' if j == c else ''}" for j, v in enumerate(s))
                           for s, c in zip(r["restart_scores"], r["chosen_restart"]))
        match = ", ".join("" if m is None else f"{m:.2f}" for m in r["option_match"])
        lines.append(f"| {r['task']} | {r.get('data_dir', 'data/demos')} | `{json.dumps(r['cfg'])}` | "
                     f"{r.get('window') or 'whole demos'} | {', '.join(f'{100 * x:.0f}' for x in r['success'])} "
                     f"({len(r['seeds'])} x {r['episodes']}; {_seeds(r['seeds'])}) | {match} | {scores} | {r['device']}, {r['commit']} |")
    lines += _five_seed_table(rows)
    if start_rows:
        lines += ["", "How well each warm start's labels match the stage before any EM (the training split, seed 0; "
                  "`--starts`; decision runs: decision_points' thresholds as fractions of its top spread, "
                  "`--decision`):", "", "| task | demos | K | decision runs (low, high) | start: match | device, commit |",
                  "|---|---|---|---|---|---|"]
        lines += [f"| {r['task']} | {r['data_dir']} | {r['num_options']} | "
                  f"{', '.join(f'{x:g}' for x in r.get('decision', DECISION_THRESHOLDS))} | "
                  f"{', '.join(f'{k} {v:.3f}' for k, v in r['start_match'].items())} | {r['device']}, {r['commit']} |"
                  for r in start_rows]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", choices=STAGED_NAMES, default="patrol")
    p.add_argument("--cfg", default="{}", help="Config fields on top of the defaults, as JSON")
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--data", default=str(REPO_ROOT / "data" / "demos"), metavar="DIR")
    p.add_argument("--runs", default=str(RUNS), metavar="FILE")
    p.add_argument("--report", action="store_true", help="rewrite results/defaults_study.md from --runs only")
    p.add_argument("--starts", type=int, default=None, metavar="K",
                   help="no fit: how well each warm start's K-option labels match the stage")
    p.add_argument("--decision", type=float, nargs=2, default=None, metavar=("LOW", "HIGH"),
                   help="with --starts: decision_points' run thresholds, fractions of its top spread "
                        f"(default {' '.join(f'{x:g}' for x in DECISION_THRESHOLDS)})")
    a = p.parse_args(argv)
    if a.report:
        rows = [json.loads(x) for x in Path(a.runs).read_text().splitlines() if x.strip()]
        REPORT.write_text(report(rows))
        return 0
    try:
        fields = json.loads(a.cfg)
        methods.get("spffo").config(**fields)
    except (ValueError, TypeError) as e:
        p.error(f"--cfg: {e}")
    if a.episodes < 1:
        p.error("--episodes must be >= 1")
    if a.starts is not None:
        if a.starts < 1:
            p.error("--starts must be >= 1")
        if a.decision is not None:
            try:  # Config's check of the pair (0 < LOW <= HIGH <= 1), the one home of that rule
                methods.get("spffo").config(decision_thresholds=tuple(a.decision))
            except ValueError as e:
                p.error(f"--decision: {e}")
        emit(starts(a.task, a.starts, Path(a.data), a.decision), a.runs)
        return 0
    emit(probe(a.task, fields, a.seeds, a.episodes, Path(a.data)), a.runs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
