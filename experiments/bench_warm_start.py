"""How well the warm starts (spffo_jax/spffo/warm_start.py) match the shipped demos' hidden variables.

    .venv/bin/python experiments/bench_warm_start.py --out results     # results/warm_start.md

decision_points' thresholds (top, low, high, max_gap) were chosen on the shipped patrol demos,
so their figure there is a measurement of this data, not a test of the rule (the tests use
generated problems whose decisions are known: tests/test_warm_start.py). Each row is the
option recovery (accuracy of the best one-to-one matching, evaluation/metrics.py) of one
start's labels against the hidden variable over every valid step of every demo, before any
network is trained, and the start's wall time on this machine.
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import numpy as np

from spffo_jax.data import Demonstrations
from spffo_jax.evaluation import summary
from spffo_jax.evaluation.metrics import option_recovery
from spffo_jax.spffo import warm_start

REPO_ROOT = Path(__file__).resolve().parents[1]
DEMOS = REPO_ROOT / "data" / "demos"


def _patrol_target(ds: Demonstrations) -> np.ndarray:
    from envs import patrol

    return patrol.next_target_labels(ds)


#: (task, what the labels are matched to, K, the starts) of every row.
CASES = (
    ("patrol", "next target", _patrol_target, 3, ("decision_points", "residual_clusters", "linear_hmm")),
    ("cue", "cue (the hidden mode)", lambda ds: ds.mode, 3, ("piece_mixture", "residual_clusters", "linear_hmm")),
)


def measure() -> list[dict]:
    rows = []
    for task, against, truth_of, k, starts in CASES:
        ds = Demonstrations.load(DEMOS / f"{task}.npz")
        truth = truth_of(ds)
        for start in starts:
            t0 = time.time()
            # piece_mixture with no dwell sorts whole trials (one piece per demo): the cue lasts a trial
            labels = warm_start.labels_for(start, ds, k, seed=0, dwell=1000 if start == "piece_mixture" else None)
            wall = time.time() - t0
            rows.append({"task": task, "against": against, "k": k, "start": start, "demos": ds.num_trajectories,
                         "accuracy": float(option_recovery(labels, truth, ds.mask)["accuracy"]), "wall_s": wall})
    return rows


def write_markdown(rows: list[dict], path: Path) -> None:
    prov = summary.provenance()
    lines = ["# Warm starts on the shipped demos", "",
             "Option recovery of each warm start's labels (`spffo_jax/spffo/warm_start.py`, seed 0) against the "
             "hidden variable, over every valid step of every demo, before any network. decision_points' thresholds "
             "were chosen on the patrol demos, so its row measures this data rather than tests the rule (the tests "
             "use generated problems). Written by `experiments/bench_warm_start.py`.", "",
             f"Machine: {prov['device']} ({platform.processor() or platform.machine()}, host {prov['host']}); "
             f"commit {prov['commit']}; {prov['date'][:10]}.", "",
             "| task | matched to | K | demos | start | recovery | wall s |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['task']} | {r['against']} | {r['k']} | {r['demos']} | {r['start']} | "
                     f"{r['accuracy']:.3f} | {r['wall_s']:.1f} |")
    path.write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default=str(REPO_ROOT / "results"), help="output folder (default: results)")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = measure()
    write_markdown(rows, out / "warm_start.md")
    for r in rows:
        print(f"{r['task']:8s} {r['start']:18s} {r['accuracy']:.3f} ({r['wall_s']:.1f} s)")
    print(f"wrote {out / 'warm_start.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
