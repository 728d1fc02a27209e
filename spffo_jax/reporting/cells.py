"""Table 2's and the fidelity table's rows and specs: every `spffo experiment` run, one store.

`row_from_run(run)` turns a run directory (its summary.json and config.json) into a row of
the run store (store.py); `spffo table` adds the rows of the runs under --runs that are not
stored yet to results/table2_runs.jsonl, so a table rebuilt on a checkout without the runs
keeps them. The cells come from two specs:

    TABLE2    the sweep (`spffo sweep --seeds 5`, 3000 epochs, 64 evaluation episodes per seed)
    FIDELITY  the two-seed runs of `spffo experiment --seeds 0 1` with its defaults (1000
              epochs, 8 evaluation episodes per seed on the CPU)

A cell's settings are `spffo experiment`'s on that task (`defaults`, the same resolution a run
makes: the biped's pieces, head smoothing and Table 1 constraints included) with the spec's and
the row's settings on top, and its data the checksums of the shipped demos; a run with other
settings or other demos is another row, never the cell.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np

import envs
from spffo_jax.pipeline import methods, sweep
from spffo_jax.reporting import store

TASKS: tuple[str, ...] = envs.NAMES
METHODS: tuple[str, ...] = tuple(m.label for m in methods.METHODS.values())
STORE_FILE = "table2_runs.jsonl"
REPO_ROOT = Path(__file__).resolve().parents[2]
DEMOS = REPO_ROOT / "data" / "demos"

#: The rows every spec here has: each method at its defaults, then SPFFO at the sweep's other K.
ROWS = [{"row": m.label, "method": m.key} for m in methods.METHODS.values()] + \
    [{"row": methods.get("spffo").name(k), "method": "spffo", "settings": {"num_options": k}} for k in sweep.ABLATION_K]
TABLE2 = {"title": "Table 2", "rows": ROWS, "columns": list(TASKS), "seeds": list(range(5)),
          # `spffo sweep`'s epochs at today's three-way split; the GPU sweeps pass --eval-episodes 64
          # (results/timing.md). The rows of the one 80/20 split (store.LEGACY_SPLIT) made before
          # 2026-12-24 are listed apart, with how they differ.
          "settings": {"max_epochs": sweep.Args().max_epochs}, "episodes": 64}
FIDELITY = {"title": "the fidelity table", "rows": ROWS, "columns": list(TASKS), "seeds": [0, 1],
            "settings": dict(store.LEGACY_SPLIT), "episodes": 8}

#: How the evaluation picks an option, for runs whose summary does not say (runs made since
#: commit 6f720c3, 2026-12-12: the most likely option of the filtered chain).
FILTERED = "the most likely option of the filtered chain (deterministic)"
#: The summary.json names of a seed's held-out log-likelihood per step, newest first: read
#: defensively, as summaries of several commits live in one store.
HELDOUT_KEYS = ("heldout_log_likelihood_per_step",)
TEST_KEYS = ("test_log_likelihood_per_step",)


@functools.lru_cache(maxsize=None)
def _defaults(method: str, task: str) -> str:
    from spffo_jax.pipeline import experiment, plan

    cfg = plan.method_config(methods.get(method), experiment.Args(task=task, method=method))
    card = DEMOS / f"{task}.json"
    horizon = json.loads(card.read_text()).get("T") if card.exists() else None
    return json.dumps({**plan.config_json(cfg), "horizon": horizon})


def defaults(method: str, task: str) -> dict:
    """The settings `spffo experiment --task TASK --method METHOD` runs with: its Config (as
    config.json stores it) and the evaluation horizon (the demos' length)."""
    return json.loads(_defaults(method, task))


def data_of(method: str, task: str) -> dict:
    """{file: sha256} of the demos a run of `method` on `task` reads (and the supplementary ones):
    of the file where this machine has it, else the one its card (data/demos/<task>.json) names,
    since the datasets drawn from the PPO/SAC experts are made where they are needed, not shipped."""
    from spffo_jax.data import checksums

    files = [DEMOS / f"{task}.npz"] + ([DEMOS / f"{task}_supp.npz"] if methods.get(method).supplementary else [])
    sums = checksums(*files)
    card_path = DEMOS / f"{task}.json"
    if None in sums.values() and card_path.exists():
        card = json.loads(card_path.read_text())
        named = {card[k]["file"]: card[k].get("checksum") for k in ("demos", "supplementary") if k in card}
        sums = {f: h if h is not None else named.get(f) for f, h in sums.items()}
    return sums


def row_label(row: dict) -> str:
    """A stored row as Table 2 names it: "SPFFO K=8 on ant"."""
    method = methods.get(row["method"])
    return f"{method.name(row['settings'].get('num_options'))} on {row['task']}"


def _first(d: dict, names):
    return next((d[n] for n in names if d.get(n) is not None), None)


def load_eval(run: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """(epochs [E], deterministic returns [E, S]) from run/eval.jsonl, or None."""
    path = run / "eval.jsonl"
    if not path.exists():
        return None
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    rows = [r for r in rows if "deterministic_return_per_seed" in r]
    if not rows:
        return None
    return (np.array([r["epoch"] for r in rows]),
            np.array([r["deterministic_return_per_seed"] for r in rows], dtype=float))


def row_from_run(run: Path) -> dict | None:
    """The store row of one `spffo experiment` run directory; None for a directory without the
    evaluation (a bare `spffo train`) or without config.json (whose settings nobody knows)."""
    from spffo_jax.evaluation.rollouts import normalized_score

    try:
        s = json.loads((run / "summary.json").read_text())
    except json.JSONDecodeError as e:  # a run left out silently would change a table
        raise ValueError(f"{run / 'summary.json'}: not JSON ({e}); rerun or remove that run") from None
    if "return_deterministic" not in s or not (run / "config.json").exists():
        return None
    c = json.loads((run / "config.json").read_text())
    seeds = [int(x) for x in s.get("seeds") or c["seeds"]]
    per = s.get("per_seed") or [{} for _ in seeds]
    values = {"return": s["return_deterministic"]["per_seed"]}
    for variant in ("marginal", "stochastic"):
        if (s.get(f"return_{variant}") or {}).get("per_seed") is not None:
            values[f"return_{variant}"] = s[f"return_{variant}"]["per_seed"]
    score = (s.get("normalized_score_deterministic") or {}).get("per_seed")
    if score is None and None not in (s.get("expert_return"), s.get("random_return")):
        score = normalized_score(values["return"], s["expert_return"], s["random_return"])
    if score is not None:
        values["normalized_score"] = [float(x) for x in score]
    for name, names in (("option_accuracy", ("option_accuracy",)), ("heldout_ll", HELDOUT_KEYS),
                        ("test_ll", TEST_KEYS)):
        got = [_first(p, names) for p in per]
        if any(v is not None for v in got):
            values[name] = got
    if (s.get("success_deterministic") or {}).get("per_seed") is not None:
        values["success"] = s["success_deterministic"]["per_seed"]
    fid = s.get("fidelity") or {}
    for name in (fid.get("mean") or {}) if fid.get("per_seed") else ():
        values[f"fidelity/{name}"] = [p.get(name) for p in fid["per_seed"]]
    has_options = methods.get(c["method"]).has_options
    extra = {k: s[k] for k in ("gait", "gait_marginal", "expert_return", "random_return") if s.get(k) is not None}
    extra["decoder"] = s.get("option_decoder_eval", FILTERED if has_options else None)
    curve = load_eval(run)
    if curve is not None:
        extra["curve"] = {"epochs": curve[0].tolist(), "per_seed": curve[1].tolist()}
    data = s.get("data_sha256") or {Path(c["data"]).name: None}  # runs before it was recorded: unknown
    return {"method": c["method"], "task": s["task"], "settings": {**c["config"], "horizon": c.get("horizon")},
            "data": data, "episodes": c.get("eval_episodes") or s["return_deterministic"].get("episodes_per_seed"),
            "seeds": seeds, "values": values, "commit": s.get("commit"), "device": s.get("device", "?"),
            "date": s.get("date") or "not recorded", "run": str(run), "provenance": "measured",
            "source": f"run {run} (summary.json, config.json)", "extra": extra}


def collect(runs: Path) -> list[dict]:
    """The rows of every runs/<task>/<method>/**/ run with an evaluation, in path order."""
    found = (row_from_run(p.parent) for p in sorted(Path(runs).glob("*/*/**/summary.json")))
    return [r for r in found if r is not None]


def add_new(store_path: Path, stored: list[dict], found: list[dict]) -> list[dict]:
    """Append to the store the rows of `found` it lacks (a run is stored once per date, so
    `make table` can be rerun; a resumed run's new summary is a new row); returns all rows."""
    from spffo_jax.reporting import store

    have = {(r.get("run"), r["date"]) for r in stored}
    rows = list(stored)
    for r in found:
        if (r["run"], r["date"]) not in have:
            rows.append(store.add(store_path, r))
            have.add((r["run"], r["date"]))
    return rows
