"""The cells of Table 2 and its companion tables: one per (method, task), from the runs' summaries.

`collect` finds every runs/<task>/<method>/**/summary.json written by `spffo experiment`;
per (method, task) the run with the most seeds counts (the latest among equals). A cell keeps
the statistics of every table, the biped's gait report, the return curve and its provenance
(run directory, device, commit, option decoder, source), and the cells are stored in
results/table2_cells.json, so a table rebuilt on a checkout without the runs keeps them.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

import envs
from spffo_jax.pipeline import methods

TASKS: tuple[str, ...] = envs.NAMES
METHODS: tuple[str, ...] = tuple(m.label for m in methods.METHODS.values())


def collect(runs: Path) -> dict:
    """{(method, task): summary} keeping the run with most seeds, then the latest. A summary.json
    that is not JSON is a ValueError naming it: a run left out silently would change a table."""
    best: dict = {}
    for path in sorted(runs.glob("*/*/**/summary.json")):
        try:
            s = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not JSON ({e}); rerun or remove that run") from None
        if "return_deterministic" not in s or s.get("task") not in TASKS:
            continue
        key = (s.get("method", "SPFFO"), s["task"])
        rank = (len(s["return_deterministic"]["per_seed"]), path.stat().st_mtime)
        if key not in best or rank >= best[key][0]:
            best[key] = (rank, s, str(path.parent))
    return {k: (s, where) for k, (_, s, where) in best.items()}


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


# The cells of every table, kept across machines: runs/ is not committed, so a table rebuilt on a
# fresh checkout would otherwise lose every cell whose run lives elsewhere.
CELLS_FILE = "table2_cells.json"
CELL_METRICS = {"return": "return_deterministic", "normalized_score": "normalized_score_deterministic",
                "option_accuracy": "option_accuracy", "heldout_ll": "heldout_log_likelihood_per_step",
                # on demos no selection saw; runs made before the test split have none
                "test_ll": "test_log_likelihood_per_step"}


#: How the evaluation picks an option, for cells whose summary does not say (runs made since
#: commit 6f720c3, 2026-12-12: the most likely option of the filtered chain).
FILTERED = "the most likely option of the filtered chain (deterministic)"


def cells_from_runs(found: dict) -> dict:
    """{"method|task": cell} from collect()'s summaries; a cell holds the tables' statistics
    ({"mean", "std"} or None), the number of seeds, episodes per seed, and its provenance: the
    run directory, device, commit, the option decoder of the evaluation and `source`."""
    out = {}
    for (method, task), (s, where) in found.items():
        r = s["return_deterministic"]
        has_options = (methods.by_label(method) or methods.get("spffo")).has_options
        cell = {"method": method, "task": task, "seeds": len(r["per_seed"]), "episodes": r.get("episodes_per_seed"),
                "device": s.get("device", "?"), "run": where, "commit": s.get("commit"),
                "decoder": s.get("option_decoder_eval", FILTERED if has_options else None),
                "source": f"run {where} (summary.json)"}
        for name, key in CELL_METRICS.items():
            stat = s.get(key)
            cell[name] = None if stat is None else {"mean": float(stat["mean"]), "std": float(stat["std"])}
        fid = s.get("fidelity") or {}
        if fid.get("mean"):
            cell["fidelity"] = {k: {"mean": float(v), "std": float(fid.get("std", {}).get(k, 0.0)),
                                    "seeds": _seeds_measured(fid, k)} for k, v in fid["mean"].items()}
        # What biped.md and the curve figures need, so that they too survive without the run.
        for key in ("gait", "gait_marginal", "return_marginal", "expert_return", "random_return"):
            if key in s:
                cell[key] = s[key]
        curve = load_eval(Path(where))
        if curve is not None:
            cell["curve"] = {"epochs": curve[0].tolist(), "per_seed": curve[1].tolist()}
        out[f"{method}|{task}"] = cell
    return out


def merge_cells(stored: dict, new: dict) -> dict:
    """A run found now replaces the stored cell unless that one has more seeds (collect's rule).
    A run with fewer seeds that measured fidelity where the stored cell did not (it predates the
    metric) lends the cell its fidelity and held-out score under `fidelity_of`, naming that run:
    the fidelity table then shows the smaller run, and Table 2 keeps the larger one's return."""
    merged = dict(stored)
    for key, cell in new.items():
        if key not in merged or cell["seeds"] >= merged[key]["seeds"]:
            merged[key] = cell
        elif cell.get("fidelity") and not merged[key].get("fidelity"):
            merged[key] = dict(merged[key], fidelity_of=_fidelity_record(cell))
    return merged


def _seeds_measured(fid: dict, key: str) -> int | None:
    """How many seeds a fidelity mean is over: a seed whose policy fell before a gait phase ended,
    or never switched, has no distance. Runs from before fidelity.report counted them: its
    per-seed list; None where neither says."""
    if key in fid.get("seeds", {}):
        return int(fid["seeds"][key])
    per_seed = fid.get("per_seed")
    return sum(p.get(key) is not None for p in per_seed) if per_seed else None


def _fidelity_record(cell: dict) -> dict:
    """A cell's fidelity numbers with the run, held-out and test scores and return they go with."""
    return {**{k: cell.get(k) for k in ("run", "seeds", "episodes", "device", "commit", "source")},
            "fidelity": cell["fidelity"], "heldout_ll": cell.get("heldout_ll"), "test_ll": cell.get("test_ll"),
            "return": cell.get("return")}


def fidelity_source(cell: dict) -> dict | None:
    """The cell's fidelity numbers with the run they come from: its own, or the smaller run's it
    was lent (merge_cells); None where no run of the cell measured fidelity."""
    return _fidelity_record(cell) if cell.get("fidelity") else cell.get("fidelity_of")


