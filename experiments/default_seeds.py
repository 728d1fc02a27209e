"""Does the default fit recover the mode on every seed? results/default_seeds.md.

    .venv/bin/python experiments/default_seeds.py --out results

The problems on which bad EM optima were first seen (experiments/restarts.py's PROBLEMS: 64
demos of 100-200 steps, 3 hidden modes): the second-order point mass steering to one of 3
goals, the first-order switching-linear point, and the hidden stage. Each is fitted with
`spffo.Config(num_options=3, max_epochs=1500)`, every other field at its default (restarts
and warm start included), for training seeds 0-3 in one program; the table gives each seed's
held-out recovery and log-likelihood per step, and which restart the held-out score chose
(restart 0 is the warm start). The criterion: every seed >= 0.85.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:  # `python experiments/default_seeds.py` puts experiments/ there, not the root
    sys.path.insert(0, str(REPO_ROOT))
from experiments.restarts import PROBLEMS  # noqa: E402

from spffo_jax import spffo  # noqa: E402
from spffo_jax.data import synthetic  # noqa: E402
from spffo_jax.evaluation import summary  # noqa: E402
from spffo_jax.pipeline import methods  # noqa: E402
from spffo_jax.spffo import warm_start  # noqa: E402

CRITERION = 0.85


def run(family: str, data_seed: int, seeds, max_epochs: int) -> dict:
    ds = synthetic.GENERATORS[family](seed=data_seed, **PROBLEMS[family])
    cfg = spffo.Config(num_options=3, max_epochs=max_epochs)
    t0 = time.time()
    result = spffo.fit(ds, cfg, seeds=list(seeds), progress=False)
    wall = time.time() - t0
    rec = [score["accuracy"] for score in summary.option_scores(methods.get("spffo"), result, ds)]
    prov = summary.provenance()
    return {"family": family, "data_seed": data_seed, "seeds": list(seeds), "recovery": rec,
            "heldout_ll": [float(x) for x in result.heldout_ll], "chosen_restart": result.chosen_restart.tolist(),
            "restart_heldout": np.asarray(result.restart_scores).tolist(), "init": cfg.init,
            "restarts": cfg.restarts, "warmup": cfg.label_warmup_steps, "max_epochs": max_epochs,
            "linear_hmm_inits": warm_start.LINEAR_HMM_INITS,
            "epochs": int(result.epochs_run), "wall_s": wall, "device": prov["device"], "commit": prov["commit"],
            "date": prov["date"]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results")
    p.add_argument("--families", nargs="+", default=["point_mass", "switching_linear", "hidden_stage"])
    p.add_argument("--data-seed", type=int, default=0)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    p.add_argument("--max-epochs", type=int, default=1500)
    p.add_argument("--table-only", action="store_true", help="rewrite default_seeds.md from the runs file, fit nothing")
    opts = p.parse_args(argv)
    out = Path(opts.out)
    path = out / "default_seeds_runs.jsonl"
    rows = [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []
    cfg = spffo.Config()
    for family in [] if opts.table_only else opts.families:
        if any(r["family"] == family and r["data_seed"] == opts.data_seed and r["init"] == cfg.init
               and r["warmup"] == cfg.label_warmup_steps and r.get("linear_hmm_inits", 2) == warm_start.LINEAR_HMM_INITS
               for r in rows):
            continue
        row = run(family, opts.data_seed, opts.seeds, opts.max_epochs)
        rows.append(row)
        with open(path, "a") as f:
            f.write(json.dumps(row) + "\n")
        print(family, [round(x, 3) for x in row["recovery"]], f"{row['wall_s']:.0f} s", flush=True)
    md = ["# Every seed of the default fit (`experiments/default_seeds.py`)", "",
          "64 demos of 100-200 steps, 3 hidden modes, `spffo.Config(num_options=3, max_epochs=1500)` and every "
          "other field at its default, training seeds 0-3 fitted in one program. Recovery and log-likelihood "
          f"per step on the held-out demos; restart 0 is the warm start. Criterion: every seed >= {CRITERION}.", "",
          "| problem | data seed | init | restarts | recovery per seed | held-out per seed | chosen restart | "
          f"all >= {CRITERION} | wall s | device | commit |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        # rows from before the count was recorded (commit 4b60086 to 36de715) ran linear_hmm from 2 seeds
        md.append(f"| {r['family']} | {r['data_seed']} | {r['init']} (warm-up {r['warmup']}, "
                  f"{r.get('linear_hmm_inits', 2)} k-means seeds) | {r['restarts']} | "
                  + ", ".join(f"{x:.2f}" for x in r["recovery"]) + " | "
                  + ", ".join(f"{x:.2f}" for x in r["heldout_ll"]) + f" | {r['chosen_restart']} | "
                  f"{'yes' if min(r['recovery']) >= CRITERION else '**no**'} | {r['wall_s']:.0f} | {r['device']} | "
                  f"{r['commit']} |")
    (out / "default_seeds.md").write_text("\n".join(md) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
