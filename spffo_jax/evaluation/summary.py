"""The one summary.json schema of a fit, whichever method or command made it.

`fit_summary(method, result, ds)` holds what the fit itself says: the log-likelihood per step
on the validation split (`heldout_log_likelihood_per_step`: the demos that selected the
parameters) and on the test split (`test_log_likelihood_per_step`: demos no selection saw),
the score the selection maximised (`selection_score`; the dwell prior's penalised one where it
differs), option recovery against the hidden mode (where the data has one and the method has
options; on the test split), the splits' sizes, the restarts, epochs and timings, and the
provenance (commit, machine, date). The experiment adds its evaluation (returns, scores,
fidelity, gait) to the same dict.
"""

from __future__ import annotations

import datetime
import functools
import os
import platform
import subprocess
from pathlib import Path

import jax
import numpy as np

from spffo_jax.data import Demonstrations
from spffo_jax.evaluation.metrics import option_recovery
from spffo_jax.evaluation.rollouts import over_seeds
from spffo_jax.training.result import FitResult

REPO_ROOT = Path(__file__).resolve().parents[2]


@functools.lru_cache(maxsize=1)
def commit() -> str | None:
    """The repository's commit (short), with '+dirty' if tracked files differ from it; None outside git.

    SPFFO_COMMIT, when set, is taken as it is: a device machine's copy of the tree can carry an
    older .git than the tree it runs (on 2026-12-24 runs of commit e132b8d recorded the session's
    first commit), so the caller names the commit it sent."""
    if os.environ.get("SPFFO_COMMIT"):
        return os.environ["SPFFO_COMMIT"]
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True,
                              timeout=10)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO_ROOT,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return head.stdout.strip() + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return None


def provenance(run_dir=None) -> dict:
    """Where and when a result was made: every stored result names its run, device and commit."""
    return {"commit": commit(), "device": str(jax.devices()[0].device_kind), "backend": jax.default_backend(),
            "host": platform.node(), "jax": jax.__version__,
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "run": None if run_dir is None else str(run_dir)}


def option_scores(method, result: FitResult, ds: Demonstrations) -> list[dict] | None:
    """Option recovery of each seed on the test trajectories (the validation ones without a test
    split: FitResult.report_indices), or None (no mode or no options)."""
    if ds.mode is None:
        return None
    test = ds.subset(result.report_indices)
    scores = []
    for i in range(len(result.seeds)):
        labels = method.segment(result, test, i)
        if labels is None:
            return None
        scores.append(option_recovery(np.asarray(labels), test.mode, test.mask))
    return scores


def _number(x) -> float | None:
    """A float for JSON, None for NaN (no such measurement: a fit without a test split)."""
    return None if np.isnan(x) else float(x)


def _over_seeds_or_none(values) -> dict | None:
    values = np.asarray(values, float)
    return None if np.isnan(values).all() else over_seeds(values)


def fit_summary(method, result: FitResult, ds: Demonstrations, run_dir=None) -> dict:
    cfg = result.cfg
    per_seed = []
    recovery = option_scores(method, result, ds)
    for i, seed in enumerate(result.seeds):
        row = {"seed": int(seed), "best_epoch": int(result.best_epoch[i]),
               "heldout_log_likelihood_per_step": _number(result.heldout_ll[i]),
               "test_log_likelihood_per_step": _number(result.test_ll[i]),
               "selection_score": _number(result.selection_score[i])}
        if result.restart_scores is not None:
            row["chosen_restart"] = int(result.chosen_restart[i])
            row["restart_selection_scores"] = [_number(v) for v in result.restart_scores[i]]
        if recovery is not None:
            row["option_accuracy"], row["option_nmi"] = recovery[i]["accuracy"], recovery[i]["nmi"]
        per_seed.append(row)
    num_options = getattr(cfg, "num_options", None) if method.has_options else None
    return {
        "method": method.name(num_options),
        "method_key": method.key,
        "num_options": num_options,
        "restarts": result.num_restarts,
        "seeds": [int(s) for s in result.seeds],
        "per_seed": per_seed,
        "heldout_log_likelihood_per_step": _over_seeds_or_none(result.heldout_ll),
        "test_log_likelihood_per_step": _over_seeds_or_none(result.test_ll),
        "selection_score": _over_seeds_or_none(result.selection_score),
        "splits": {"train": ds.num_trajectories - len(result.validation_indices) - len(result.test_indices),
                   "validation": len(result.validation_indices), "test": len(result.test_indices)},
        "option_accuracy": None if recovery is None else over_seeds([r["accuracy"] for r in recovery]),
        "option_nmi": None if recovery is None else over_seeds([r["nmi"] for r in recovery]),
        "option_decoder": (f"Viterbi path of the {'test' if len(result.test_indices) else 'validation'} demos "
                           "(option recovery)") if recovery is not None else None,
        "epochs_run": int(result.epochs_run),
        "resumed_from_epoch": int(result.resumed_from),
        "best_epoch": [int(e) for e in result.best_epoch],
        "fit_wall_time_s": float(result.wall_time_s),
        "compile_time_s": float(result.compile_time_s),
        "devices": int(result.devices),
        **provenance(run_dir),
    }
