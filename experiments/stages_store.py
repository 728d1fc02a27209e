"""The staged tasks in the run store (spffo_jax/reporting/store.py): which settings each row of
experiments/stages.py fits with and the demos it reads, SPEC (the cells of results/stages.md),
and `run`, which fits, rolls out and stores a row per (task, method), so that a row and the
cell it fills are built by the same functions."""

from __future__ import annotations

import json
import time
from pathlib import Path
from types import SimpleNamespace

import jax
import numpy as np

from envs.registry import STAGED_NAMES, VARIANT_NAMES
from experiments import stages, stages_report
from experiments.stages import (BC_RNN, DECISIONS, DWELL, DWELL_PRIOR, FLOORED, LABELLED, LEARNERS, LIBRARY_LABELLED,
                                LIBRARY_ROWS, MATCH_LABELS, METHODS, OPTION_LABELS, ORACLE, RECURRENT, Data, bc_config,
                                learner_config, num_stages, variant_config, variant_fields)
from spffo_jax import data as D
from spffo_jax.evaluation import summary
from spffo_jax.pipeline import methods
from spffo_jax.reporting import store

#: The table of stages.md (store.py's spec): every row of METHODS on the tasks it can run, at
#: seeds 0-4 x 32 MJX episodes each, with the options below, which are also the CLI's defaults.
#: On cue the learners' pieces are its whole trials (150 steps).
TASK_OPTIONS = {"cue": {"option_window": 150}}


def spec_of(tasks) -> dict:
    """The table's spec with a column per task of `tasks`."""
    return {"title": "stages.md", "seeds": list(range(5)), "episodes": 32,
            "settings": {"max_epochs": 1500, "patience": 300, "train_window": 50, "option_window": 50,
                         "nll_beta": 0.5, **store.LEGACY_SPLIT},
            "columns": [{"column": t, "task": t, "settings": TASK_OPTIONS.get(t, {})} for t in tasks],
            "rows": [{"row": name, "method": name,
                      **({"columns": list(DWELL_PRIOR)} if name in (DWELL, FLOORED) else
                         {"columns": list(OPTION_LABELS)} if name == LABELLED else
                         {"columns": list(MATCH_LABELS)} if name == LIBRARY_LABELLED else {})} for name in METHODS]}


SPEC = spec_of(STAGED_NAMES)
#: The cells of the other demo sets (experiments/stages_sets.py): the staged tasks and the variants
#: with an env of their own (envs.registry.VARIANT_NAMES), each with the staged tasks' settings.
SETS_SPEC = spec_of(STAGED_NAMES + VARIANT_NAMES)
LEARNER_ROWS = {methods.get(k).label: k for k in LEARNERS}


def fit_config(name: str, task: str, opts, variant: dict | None = None):
    """The Config the row `name` fits on `task` with `opts` (max_epochs, patience, train_window,
    option_window, nll_beta); `variant`: the SPFFO variants' fields (default variant_fields).
    None for the rows that fit none of the library's learners (the expert, the GRU reference)."""
    if name in ("BC", ORACLE):
        return bc_config(opts)
    if name in LEARNER_ROWS:
        return learner_config(LEARNER_ROWS[name], task, opts)
    if name in (LABELLED, DWELL, FLOORED, DECISIONS):
        return variant_config(task, opts, variant_fields(name, task) if variant is None else variant)
    if name in LIBRARY_ROWS:
        return methods.get("spffo").config(**LIBRARY_ROWS[name])
    return None


def row_settings(name: str, task: str, opts, variant: dict | None = None) -> dict:
    """Every setting of a row's fit, as the run store keys it: its Config (config.json's form),
    the GRU reference's size and steps, BC-RNN's candidates and budgets, nothing for the expert."""
    from spffo_jax.pipeline import plan

    cfg = fit_config(name, task, opts, variant)
    if cfg is not None:
        return plan.config_json(cfg)
    if name == RECURRENT:
        from experiments import recurrent_bc

        return {"hidden": recurrent_bc.HIDDEN, "steps": recurrent_bc.STEPS}
    if name == BC_RNN:
        import dataclasses

        from experiments import bc_rnn

        return {"configs": [dataclasses.asdict(c) for c in bc_rnn.CONFIGS], "tune_steps": bc_rnn.TUNE_STEPS,
                "steps": bc_rnn.STEPS}
    return {}


def row_defaults(name: str, task: str) -> dict:
    """The defaults of a row's method: its Config with nothing given (one option per stage)."""
    from spffo_jax.pipeline import plan

    if name in LIBRARY_ROWS:
        return plan.config_json(methods.get("spffo").config())
    if name not in (*LEARNER_ROWS, "BC", ORACLE, LABELLED, DWELL, FLOORED, DECISIONS):
        return row_settings(name, task, None)
    method = methods.get(LEARNER_ROWS.get(name, "bc" if name in ("BC", ORACLE) else "spffo"))
    return plan.config_json(method.config(**({"num_options": num_stages(task)} if method.has_options else {})))


def data_files(name: str, task: str, data_dir) -> dict:
    """{file: sha256} of the demos a row fits on: the Markov control for the oracle, none for the
    scripted expert. A file that is not there (a fresh draw's .npz is not in git: `make draws`)
    takes the checksum its card records, so a table of stored rows needs only the cards."""
    if name == "Expert":
        return {}
    path = Path(data_dir) / f"{task}{'_markov' if name == ORACLE else ''}.npz"
    sums = D.checksums(path)
    card = Path(data_dir) / f"{task}.json"
    if sums[path.name] is None and card.exists():
        sums[path.name] = json.loads(card.read_text())["markov_control" if name == ORACLE else "demos"]["checksum"]
    return sums


def table_cells(data_dir, spec: dict = SPEC) -> list:
    from spffo_jax.reporting import store

    return store.cells(spec, row_defaults, lambda name, task, over: row_settings(name, task, SimpleNamespace(**over)),
                       lambda name, task: data_files(name, task, data_dir))


def task_options(opts, task: str) -> SimpleNamespace:
    """`opts` with the task's pieces for the learners: --option-window, or the table's for the task."""
    window = opts.option_window
    if window is None:
        window = {**SPEC["settings"], **TASK_OPTIONS.get(task, {})}["option_window"]
    return SimpleNamespace(**{**vars(opts), "option_window": window or None})


def store_row(name: str, task: str, opts, seeds, values: dict, wall: float, prov: dict) -> dict:
    """The run store's row of one (task, method) of `run`: `values` per seed (success; the option
    match and observability where the fit has options, what its selection chose: BC-RNN's tuned
    configuration, SPFFO's restart and every restart's score), `opts` the task's options."""
    return {"method": name, "task": task, "settings": row_settings(name, task, opts),
            "data": data_files(name, task, opts.data), "episodes": opts.episodes, "seeds": [int(s) for s in seeds],
            "values": {k: v for k, v in values.items() if k == "success" or any(x is not None for x in v)},
            "commit": prov["commit"], "device": prov["device"], "date": prov["date"],
            "run": f"experiments/stages.py (first seed's paths: {stages_report.paths_name(name, task)})", "provenance": "measured",
            "extra": {"wall_s": wall}}


def run(tasks, names, seeds, opts, log=print, runs_path: Path | None = None) -> tuple[dict, dict]:
    """{method: {task: [success per seed]}}, and {(method, task): rollout of the first seed} for
    the figure. With `runs_path`, every (task, method) result is a row of the run store there as
    it finishes (its settings, demos, seeds' success, commit, device), so a cut run keeps what it
    measured."""
    results = {m: {} for m in names}
    rollouts = {}
    prov = summary.provenance()
    for task in tasks:
        data = Data(D.Demonstrations.load(Path(opts.data) / f"{task}.npz"),
                    D.Demonstrations.load(Path(opts.data) / f"{task}_markov.npz"))
        topts = task_options(opts, task)
        for name in names:
            t0 = time.perf_counter()
            policies = METHODS[name](task, data, seeds, topts)
            rates, matches = [], [p.option_match for p in policies]
            observability = [p.option_observability for p in policies]
            for seed, policy in zip(seeds, policies):
                rate, out = stages.evaluate(policy, opts.episodes, seed, trajectory=True)
                rates.append(rate)
                if seed == seeds[0]:
                    rollouts[(name, task)] = jax.tree.map(np.asarray, out)
                    if runs_path is not None:
                        stages_report.save_paths(runs_path.parent, name, task, rollouts[(name, task)])
            results[name][task] = rates
            wall = time.perf_counter() - t0
            log(f"{task:7s} {name:26s} success {100 * np.mean(rates):5.1f} ± {100 * np.std(rates):4.1f} %  "
                f"{wall:5.0f} s", flush=True)
            if runs_path is not None:
                store.add(runs_path, store_row(name, task, topts, seeds, {"success": [float(r) for r in rates],
                                                                         "option_match": matches,
                                                                         "option_observability": observability,
                                                                         "chosen": [p.chosen for p in policies]},
                                               wall, prov))
    return results, rollouts
