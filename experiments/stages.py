"""Success on the staged memory tasks: the expert, flat BC, the oracle, and the learners with options.

    .venv/bin/python experiments/stages.py --methods Expert BC "Oracle (BC + true stage)" --seeds 0 1 2 3 4
    .venv/bin/python experiments/stages.py --tasks patrol --methods SPFFO --seeds 0 --figure
    .venv/bin/python experiments/stages.py --tasks cue --seeds 0 --episodes 16 --max-epochs 200 --out /tmp/s

For each task of envs.registry.STAGED_NAMES it reads data/demos/<task>.npz (the stage dropped
from obs) and <task>_markov.npz (the stage appended as a one-hot), builds one policy per seed
with each chosen method of METHODS, rolls it out in the MJX env (``envs.rollout``: episodes
vmapped, one jitted program per policy and env) and scores success with the env's own
bookkeeping (``envs.pointmass.episode_success``). Every (task, method) is a row of the run store
OUT/stages_runs.jsonl, of whose rows OUT/stages.md shows those of its cells' settings
(stages_spec.SPEC), so methods can be run in separate invocations; first-seed paths go to
OUT/stages_paths/, which ``--figure`` draws (both in experiments/stages_report.py).

A method is one entry of METHODS: a function ``(task, Data, seeds, opts) -> [Policy per
seed]``; the learners of spffo_jax.pipeline.methods enter through ``registry``. The flat policy must do
visibly worse than the oracle, or the task does not test memory.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import hashlib
import re
import sys
import time
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

import envs  # noqa: E402
from envs import patrol, pointmass  # noqa: E402
from envs.registry import STAGED_NAMES, VARIANT_NAMES  # noqa: E402
from spffo_jax import data as D, spffo  # noqa: E402
from spffo_jax.baselines import bc  # noqa: E402
from spffo_jax.evaluation.metrics import option_recovery  # noqa: E402
from spffo_jax.evaluation.observability import mode_observability  # noqa: E402
from spffo_jax.pipeline import methods  # noqa: E402
from spffo_jax.reporting import store  # noqa: E402

from experiments import stages_report  # noqa: E402
from experiments.stage_policy import Policy, evaluate  # noqa: E402,F401  (stages.Policy, stages.evaluate)


class Data(NamedTuple):
    demos: D.Demonstrations  # stage not in obs
    markov: D.Demonstrations  # stage appended to obs as a one-hot


def expert(task, data: Data, seeds, opts) -> list[Policy]:
    """The scripted expert, reading the true stage (its seeds differ only in the episodes)."""
    env = pointmass.StageObservation(envs.make(task))
    params, init_carry, policy_fn = env.expert
    return [Policy(env, policy_fn, params, init_carry) for _ in seeds]


ORACLE = "Oracle (BC + true stage)"


@functools.lru_cache(maxsize=None)
def num_stages(task: str) -> int:
    return envs.make(task).num_stages


#: The split of every fit here: the one its stored rows were made with (store.LEGACY_SPLIT, the
#: table's spec), until the table is rerun on the three-way split of today's defaults.
SPLIT = store.LEGACY_SPLIT


def bc_config(opts) -> bc.Config:
    """The Config of BC and the oracle (their pieces: --train-window)."""
    return bc.Config(max_epochs=opts.max_epochs, patience=opts.patience, train_window=opts.train_window,
                     nll_beta=opts.nll_beta, **SPLIT)


#: Epochs between a library fit's checkpoints under --checkpoints (SPFFO's, the baselines', BC's):
#: ten chunks, not one. An orbax save of a small fit took 40 ms on the 2-core CPU, paid after every
#: chunk otherwise; a cut process loses at most these epochs.
CHECKPOINT_EPOCHS = 100


def checkpointed(opts, task: str, row: str, seeds, cfg, ds: D.Demonstrations) -> dict:
    """The host loop's out_dir and resume for a row's fit under --checkpoints DIR, {} without it:
    one directory per (task, row, seeds, Config, demos), so that a process cut by a device call's
    time limit goes on from its last checkpoint in the next call (loop.run: the same parameters
    as an uninterrupted fit), and a fit of other settings or other demos never resumes another's."""
    root = getattr(opts, "checkpoints", None)
    if not root:
        return {}
    key = hashlib.sha256(repr(cfg).encode() + np.ascontiguousarray(ds.obs).tobytes()
                         + np.ascontiguousarray(ds.act).tobytes()).hexdigest()[:12]
    name = "s" + "-".join(str(int(s)) for s in seeds) + f"-{key}"
    return {"out_dir": str(Path(root) / task / re.sub(r"[^A-Za-z0-9]+", "_", row).strip("_") / name),
            "resume": True, "checkpoint_every": CHECKPOINT_EPOCHS}


def _bc_policies(ds: D.Demonstrations, env, seeds, opts, task: str, row: str) -> list[Policy]:
    cfg = bc_config(opts)
    result = bc.fit(ds, cfg, seeds=seeds, **checkpointed(opts, task, row, seeds, cfg, ds))
    _, init_carry, policy_fn = bc.make_policy(result)
    return [Policy(env, policy_fn, jax.tree.map(lambda x: x[i], result.params), init_carry)
            for i in range(len(seeds))]


def flat_bc(task, data: Data, seeds, opts) -> list[Policy]:
    """BC on the demos: a Markov policy of the observation alone."""
    return _bc_policies(data.demos, envs.make(task), seeds, opts, task, "BC")


def oracle(task, data: Data, seeds, opts) -> list[Policy]:
    """BC on the Markov control (obs + stage one-hot), acting with the env's own true stage."""
    return _bc_policies(data.markov, pointmass.StageObservation(envs.make(task)), seeds, opts, task, ORACLE)


def options_observability(options: np.ndarray, demos: D.Demonstrations) -> dict:
    """How well the current observation alone predicts a fit's options [N, T] on every demo: them
    as the mode of `observability.mode_observability` (held-out accuracy of a classifier from one
    observation, against the majority rate). Options near 1 carry what the state already tells,
    which a flat policy knows too; options that carry the stage sit where the stage does
    (patrol's next target: 0.47 against a majority of 0.34, its card)."""
    rates = mode_observability(dataclasses.replace(demos, mode=np.where(demos.mask, options, 0)))
    return {"accuracy": rates["accuracy"], "majority": rates["majority"]}


def _deterministic_policies(method, result, task, demos: D.Demonstrations) -> list[Policy]:
    """One Policy per fitted seed of `result`: the method's deterministic variant in the task's env,
    with, for a method with options, how well its options on the held-out demos match the stage
    success needs (OPTION_LABELS: the next target, the cue), after matching options to stages,
    and how well the observation alone predicts its options on every demo (options_observability).
    Each seed's demos are segmented once; the held-out rows are taken from that."""
    init_carry, policy_fn = method.policies(result)["deterministic"]
    test = demos.subset(result.report_indices)
    seeds = range(len(result.seeds))
    match, observability = [None] * len(seeds), [None] * len(seeds)
    # what the restart selection chose, per seed: its score and every restart's (SPFFO's fits)
    chosen = [None] * len(seeds) if result.restart_scores is None else [
        {"restart": int(result.chosen_restart[i]), "score": float(result.selection_score[i]),
         "restart_scores": [float(x) for x in np.asarray(result.restart_scores[i])]} for i in seeds]
    if method.has_options:
        options = [np.asarray(method.segment(result, demos, i)) for i in seeds]
        observability = [options_observability(o, demos) for o in options]
        if task in MATCH_LABELS:
            match = [option_recovery(o[np.asarray(result.report_indices)], MATCH_LABELS[task](test), test.mask)["accuracy"]
                     for o in options]
    return [Policy(envs.make(task), policy_fn, jax.tree.map(lambda x: x[i], result.params), init_carry, match[i],
                   observability[i], chosen[i]) for i in seeds]


def registry(key: str) -> Callable[..., list[Policy]]:
    """A learner of spffo_jax.pipeline.methods fitted on the demos (stage not in obs), every seed in one
    program; methods with options get one option per stage. Its deterministic policy acts."""

    def fit(task, data: Data, seeds, opts) -> list[Policy]:
        method = methods.get(key)
        cfg = learner_config(key, task, opts)
        result = method.fit(data.demos, cfg, seeds=seeds, progress=opts.progress,
                            **checkpointed(opts, task, method.label, seeds, cfg, data.demos))
        return _deterministic_policies(method, result, task, data.demos)

    fit.__doc__ = f"{key} through spffo_jax.pipeline.methods"
    return fit


#: SPFFO's rows of the harness (the learners' and the variants') keep the fit they were measured
#: with: Config's defaults before 2026-12-25, when auto starts and pieces, the std floor and the
#: decision-weighted score became the library's. SPFFO as a user calls it now is LIBRARY's row.
HARNESS_SPFFO = {k: v for k, v in store.FORMER_DEFAULTS.items() if k != "train_window"}  # the harness sets its pieces


def learner_config(key: str, task: str, opts):
    """The Config of a learner's row: one option per stage, the run's epochs, patience, pieces
    (--option-window) and nll_beta where its Config has the field; SPFFO's at HARNESS_SPFFO."""
    method = methods.get(key)
    fields = dict(max_epochs=opts.max_epochs, patience=opts.patience, train_window=opts.option_window, **SPLIT)
    if method.module == "spffo_jax.spffo":
        fields.update(HARNESS_SPFFO)
    if method.has_options:
        fields["num_options"] = num_stages(task)
    if _takes_nll_beta(method):
        fields["nll_beta"] = opts.nll_beta
    return method.config(**fields)


def _takes_nll_beta(method) -> bool:
    return "nll_beta" in {f.name for f in dataclasses.fields(method.config_cls)}


def mode_labels(ds) -> np.ndarray:
    """int [N, T]: the demos' own mode as option labels."""
    return np.asarray(ds.mode, np.int32)


#: Labels a fit with options may be handed in place of EM's own options (the diagnostic row
#: below): per task, a function of the demos -> int [N, T]: the target the expert is heading
#: for next (on cue the cued goal, which is the demos' mode and constant over a trial).
OPTION_LABELS = {"patrol": patrol.next_target_labels, "patrol_signal": patrol.next_target_labels,
                 "cue": mode_labels}


def _far_labels(ds) -> np.ndarray:
    """patrol_far's next target: patrol's labels with the variant's own trident and radii."""
    env = envs.make("patrol_far")
    return patrol.next_target_labels(ds, env.maze, env.visit_radius, env.hub_radius)


#: The labels a fit's options are matched against (its rows' option match): OPTION_LABELS', and on
#: patrol_far its own trident's (not a diagnostic row's column: the labelled row has no cell there).
MATCH_LABELS = {**OPTION_LABELS, "patrol_far": _far_labels}
LABELLED = "SPFFO on next-target labels (diagnostic)"


def labelled_spffo(task, data: Data, seeds, opts) -> list[Policy]:
    """SPFFO's model fitted with its options given (OPTION_LABELS: the E-step's posterior replaced
    by the labels for the whole fit, Config.label_warmup_steps), acting as SPFFO does, without
    them. Not a learner: it asks whether the model class can solve the task once it has the
    right options, which separates EM's choice of options from everything after it."""
    if task not in OPTION_LABELS:
        raise SystemExit(f"{LABELLED}: no option labels for {task} (only {', '.join(OPTION_LABELS)})")
    # one initialisation (_spffo_variant): restarts choose among EM's optima, and with the options given there is none
    return _spffo_variant(task, data, seeds, opts, variant_fields(LABELLED, task), LABELLED,
                          init_labels=OPTION_LABELS[task](data.demos))


def _spffo_variant(task, data: Data, seeds, opts, fields: dict, row: str, init_labels=None) -> list[Policy]:
    """SPFFO fitted as the learners' rows are (one option per stage, the run's epochs, patience,
    pieces and nll_beta), with one initialisation per seed and `fields` of Config on top (they
    may replace any of those)."""
    method = methods.get("spffo")
    cfg = variant_config(task, opts, fields)
    result = method.fit(data.demos, cfg, seeds=seeds, progress=opts.progress, init_labels=init_labels,
                        **checkpointed(opts, task, row, seeds, cfg, data.demos))
    return _deterministic_policies(method, result, task, data.demos)


def variant_config(task: str, opts, fields: dict):
    """SPFFO's Config as the learners' rows have it, one initialisation, `fields` on top."""
    return methods.get("spffo").config(**{**HARNESS_SPFFO, **dict(num_options=num_stages(task), max_epochs=opts.max_epochs,
                                                 patience=opts.patience, train_window=opts.option_window,
                                                 nll_beta=opts.nll_beta, restarts=1, **SPLIT), **fields})


#: The dwell row's prior (Config.min_dwell), per task: how many steps the hidden variable lasts.
#: On cue the cue holds for the whole trial, so no option may switch within one (1000 steps, more
#: than a trial's 150). Patrol's next target changes at every visit: a prior of one leg's length
#: did not help there (results/README.md), so it has no row.
DWELL_PRIOR = {"cue": 1000.0}
DWELL = "SPFFO (dwell prior)"
DWELL_INIT = "piece_mixture"  # the warm start that honours the prior: one option per piece that long


def dwell_spffo(task, data: Data, seeds, opts) -> list[Policy]:
    """SPFFO with a dwell prior (Config.min_dwell = DWELL_PRIOR[task]), started from a mixture of
    linear regressions with one option per piece as long as the dwell (DWELL_INIT: on cue, per
    trial), one initialisation per seed. One restart: under the prior the held-out likelihood
    still ranks a fit whose options ignore the cue above one that carries it
    (results/README.md), so a choice among restarts by it would undo what the prior does."""
    return _spffo_variant(task, data, seeds, opts, variant_fields(DWELL, task), DWELL)


FLOORED = "SPFFO (dwell prior, std floor)"
FLOOR_STD = 0.3  # m/s, about the demos' action std per dimension (0.2-0.3 on patrol and cue)


def floored_spffo(task, data: Data, seeds, opts) -> list[Policy]:
    """The dwell row with a floor on pi_L's std (Config.min_std = FLOOR_STD). Why: a std below the
    floor buys nothing, so the likelihood stops paying options for precision on steps where
    nothing is at stake; on cue, seed 3, the dwell row's options matched the cue at 0.40 (25%),
    with the floor at 1.00 (100%) (results/README.md)."""
    return _spffo_variant(task, data, seeds, opts, variant_fields(FLOORED, task), FLOORED)


DECISIONS = "SPFFO (decision-point start, std floor)"
#: Adam steps the decision-point labels hold the posterior before EM goes on alone: as in the
#: measurement of how close a start must be (results/README.md), where 3000 steps from labels
#: that matched the next target at 0.86 ended in 100% success.
DECISION_WARMUP = 3000
#: The row's pieces (Config.train_window), longer than the other rows' 50 steps: a piece must hold
#: the visit that sets the option as well as the wait and the stem it is carried over, or its
#: posterior there is the model's own guess. Patrol's memory spans 39-186 steps (median 66, 98%
#: within 150; `envs.patrol.memory_spans`). With 50-step pieces, seeds 2 and 3 kept the next target
#: in their options on the demos (0.95-0.96) but their filter let it leak at the hub (the option
#: switched with no visit 115-148 times in 32 episodes) and failed in every episode; seed 2 with
#: 150-step pieces: no such switch, 100% (results/README.md).
DECISION_WINDOW = 150


def decision_spffo(task, data: Data, seeds, opts) -> list[Policy]:
    """SPFFO started from hindsight labels (Config.init = "decision_points": each step labelled with
    the choice its demo makes at its next decision, a place where the demos act differently from
    the same state), held for DECISION_WARMUP Adam steps, with the std floor (Config.min_std =
    FLOOR_STD), on DECISION_WINDOW-step pieces, one initialisation per seed. Why the floor and
    the start: with the floor the options that carry the next target score above EM's motion
    phases, and EM started near them keeps them, but no start that clusters what happens at a
    step comes near (results/README.md); the next choice does."""
    return _spffo_variant(task, data, seeds, opts, variant_fields(DECISIONS, task), DECISIONS)


def variant_fields(name: str, task: str) -> dict:
    """The Config fields the SPFFO variant rows (LABELLED, DWELL, FLOORED, DECISIONS) set on top
    of SPFFO's; {} for any other row."""
    if name == LABELLED:
        return dict(label_warmup_steps=spffo.LABELS_THROUGHOUT)
    if name == DECISIONS:
        return dict(init="decision_points", label_warmup_steps=DECISION_WARMUP, min_std=FLOOR_STD,
                    train_window=DECISION_WINDOW)
    if name not in (DWELL, FLOORED):
        return {}
    if task not in DWELL_PRIOR:
        raise SystemExit(f"{name}: no dwell prior for {task} (only {', '.join(DWELL_PRIOR)})")
    return dict(min_dwell=DWELL_PRIOR[task], init=DWELL_INIT, **({"min_std": FLOOR_STD} if name == FLOORED else {}))


RECURRENT = "BC with memory (GRU, reference)"


def recurrent_bc_row(task, data: Data, seeds, opts) -> list[Policy]:
    """BC whose policy carries a GRU state (experiments/recurrent_bc.py, its defaults), on the demos
    with the stage dropped. Not a learner of the library and not one of the paper's methods: a
    reference for what a policy that may remember learns from the same demos, without options.
    Under --checkpoints each seed's fit checkpoints (recurrent_bc.SAVE_EVERY) and resumes."""
    from experiments import recurrent_bc  # imported here: it loads flax modules only this row needs

    policies = []
    for seed in seeds:
        settings = (recurrent_bc.STEPS, recurrent_bc.HIDDEN)
        folder = checkpointed(opts, task, RECURRENT, (seed,), settings, data.demos).get("out_dir")
        model, params, norm, _ = recurrent_bc.fit(data.demos, recurrent_bc.STEPS, seed, checkpoint_dir=folder)
        init_carry, policy_fn = recurrent_bc.policy(model, norm)
        policies.append(Policy(envs.make(task), policy_fn, params, init_carry))
    return policies


BC_RNN = "BC-RNN (LSTM 2x400, GMM 5, reference)"


def bc_rnn_row(task, data: Data, seeds, opts) -> list[Policy]:
    """BC-RNN as robomimic builds it (experiments/bc_rnn.py): per seed, its CONFIGS tuned by the
    held-out NLL of that seed's validation split (TUNE_STEPS each, no evaluation episodes), then
    the chosen one fitted for STEPS, on the demos with the stage dropped. A reference, as the GRU's.
    Under --checkpoints, each seed's tuning and fit checkpoint every chunk in the folder
    `checkpointed` names for its task, row, seed, settings and demos, and resume from there."""
    from experiments import bc_rnn  # imported here: it loads flax modules only this row needs

    policies = []
    for seed in seeds:
        log, folder = _bc_rnn_seed(bc_rnn, task, data, seed, opts)
        best, tuned = bc_rnn.tune(data.demos, bc_rnn.CONFIGS, seed, bc_rnn.TUNE_STEPS, log=log, checkpoint_dir=folder)
        fit = bc_rnn.fit(data.demos, best, bc_rnn.STEPS, seed, log=log, checkpoint_dir=folder)
        init_carry, policy_fn = bc_rnn.policy(fit)
        chosen = tuned[bc_rnn.CONFIGS.index(best)]  # its fields, held-out NLL after TUNE_STEPS, seconds
        policies.append(Policy(envs.make(task), policy_fn, fit.params, init_carry, chosen=chosen))
    return policies


def _bc_rnn_seed(bc_rnn, task, data: Data, seed: int, opts):
    """(progress log or None, checkpoint folder or None) of BC-RNN's seed: one folder for its tuning
    and fit, so that `bc_rnn_pretune`'s groups are the row's own."""
    log = (lambda line: print(f"{task} seed {seed} {line}", flush=True)) if opts.progress else None
    settings = (bc_rnn.CONFIGS, bc_rnn.TUNE_STEPS, bc_rnn.STEPS)
    return log, checkpointed(opts, task, BC_RNN, (seed,), settings, data.demos).get("out_dir")


def bc_rnn_pretune(task, data: Data, seeds, opts, horizons) -> None:
    """BC-RNN's tuning groups of `horizons` alone, per seed, into the row's checkpoint folders
    (--bc-rnn-pretune): a process beside the row's own, which then reads them (bc_rnn.tune)."""
    from experiments import bc_rnn

    for seed in seeds:
        log, folder = _bc_rnn_seed(bc_rnn, task, data, seed, opts)
        _, rows = bc_rnn.tune(data.demos, bc_rnn.CONFIGS, seed, bc_rnn.TUNE_STEPS, log=log, checkpoint_dir=folder,
                              horizons=set(horizons))
        print(f"{task} seed {seed}: BC-RNN tuning groups {sorted({r['rnn_horizon'] for r in rows}, key=str)} in {folder}",
              flush=True)


#: Rows of SPFFO fitted as a user would call it, `spffo.fit(demos, Config(**fields))`: none of the
#: table's settings (K, epochs, pieces, split: the library's defaults), the fields below on top.
LIBRARY = "SPFFO (library defaults)"
#: The defaults' fit started from the next target (MATCH_LABELS) instead of its own starts, one
#: restart: not a learner. Its restart score beside the defaults' row (rows record both, `chosen`)
#: asks whether the defaults' selection would keep options that carry the stage once a start
#: reaches them, and its success whether such options, refined by EM at the defaults, still win.
LIBRARY_LABELLED = "SPFFO (library defaults) from next-target labels (diagnostic)"
LIBRARY_ROWS = {LIBRARY: {}, LIBRARY_LABELLED: {"restarts": 1}}


def library_spffo(name: str) -> Callable[..., list[Policy]]:
    def fit(task, data: Data, seeds, opts) -> list[Policy]:
        method = methods.get("spffo")
        cfg = method.config(**LIBRARY_ROWS[name])
        labels = None
        if name == LIBRARY_LABELLED:
            if task not in MATCH_LABELS:
                raise SystemExit(f"{name}: no option labels for {task} (only {', '.join(MATCH_LABELS)})")
            labels = MATCH_LABELS[task](data.demos)
        result = method.fit(data.demos, cfg, seeds=seeds, progress=opts.progress, init_labels=labels,
                            **checkpointed(opts, task, name, seeds, cfg, data.demos))
        return _deterministic_policies(method, result, task, data.demos)

    fit.__doc__ = f"{name}: spffo.fit with Config({LIBRARY_ROWS[name]})" + (
        ", started from the next target" if name == LIBRARY_LABELLED else "")
    return fit


#: The learners of spffo_jax.pipeline.methods with a row here.
LEARNERS = ("spffo", "spffo_plain", "pffo", "hips")
#: Row name -> method; the learners' rows are named as in Table 2.
METHODS: dict[str, Callable[..., list[Policy]]] = {
    "Expert": expert,
    "BC": flat_bc,
    ORACLE: oracle,
    **{methods.get(k).label: registry(k) for k in LEARNERS},
    DWELL: dwell_spffo,
    FLOORED: floored_spffo,
    DECISIONS: decision_spffo,
    LABELLED: labelled_spffo,
    RECURRENT: recurrent_bc_row,
    BC_RNN: bc_rnn_row,
    **{name: library_spffo(name) for name in LIBRARY_ROWS},
}


def _rnn_horizon(text: str) -> int | None:
    """--bc-rnn-pretune's values, parsed by bc_rnn.horizon_arg; imported only when the flag is given
    (the module loads flax, which no other row of this file needs at start-up)."""
    from experiments import bc_rnn

    return bc_rnn.horizon_arg(text)


@store.one_line_errors
def main(argv=None) -> int:
    from experiments.stages_store import SPEC, TASK_OPTIONS, run, table_cells

    opts_default = SPEC["settings"]
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", choices=STAGED_NAMES + VARIANT_NAMES, default=list(STAGED_NAMES),
                   help="the staged tasks (default), or a variant with an env of its own (with --data its demos)")
    p.add_argument("--methods", nargs="+", choices=list(METHODS), default=list(METHODS))
    p.add_argument("--seeds", nargs="+", type=int, default=SPEC["seeds"])
    p.add_argument("--episodes", type=int, default=SPEC["episodes"], help="evaluation episodes per seed")
    p.add_argument("--max-epochs", type=int, default=opts_default["max_epochs"])
    p.add_argument("--patience", type=int, default=opts_default["patience"])
    p.add_argument("--train-window", type=int, default=opts_default["train_window"],
                   help="BC trains on pieces of this many steps (more, smaller batches per epoch); 0: whole")
    p.add_argument("--option-window", type=int, default=None,
                   help=f"the methods with options train on pieces of this many steps, as BC does (default: "
                        f"{opts_default['option_window']}; on cue {TASK_OPTIONS['cue']['option_window']}, a whole "
                        "trial); 0: whole trajectories (on patrol's 76 x 500 training steps an epoch is then one Adam "
                        "step of 64, 11x fewer than BC's; the smoothed posterior of a piece still sees the arm it visits)")
    p.add_argument("--nll-beta", type=float, default=opts_default["nll_beta"],
                   help="BC's, the oracle's and SPFFO's training loss weighs each action dimension's log-density by "
                        "its stop-gradient sigma^(2 beta) (spffo_jax.spffo.models.beta_weighted_log_prob); 0: maximum "
                        "likelihood, under which the policies' std took the error of the expert's turn at the "
                        "junction and their mean did not turn")
    p.add_argument("--progress", action="store_true", help="progress lines of every fit")
    p.add_argument("--figure", action="store_true",
                   help="draw stages_paths.png from the stored paths (OUT/stages_paths/: the first seed of each "
                        "method, from this or an earlier invocation)")
    p.add_argument("--table-only", action="store_true",
                   help="fit and roll out nothing: rewrite OUT/stages.md (and, with --figure, the figure) from "
                        "OUT/stages_runs.jsonl, e.g. after appending the lines of a run made elsewhere")
    p.add_argument("--checkpoints", default=None, metavar="DIR",
                   help="checkpoint every fit of the library's learners (BC, the oracle, SPFFO's rows, PFFO, HIPS) "
                        "under DIR, one folder per task, row, seeds, settings and demos, and resume from what is "
                        "there: a process cut by a time limit goes on where it stopped (experiments/gpu_stages.sh)")
    p.add_argument("--bc-rnn-pretune", nargs="+", type=_rnn_horizon, default=None, metavar="H",
                   help="write no row: train only the BC-RNN row's tuning groups of these horizons (an integer or "
                        "'episode') into --checkpoints, for the process of that row beside this one to read")
    p.add_argument("--data", default=str(REPO_ROOT / "data" / "demos"))
    p.add_argument("--out", default=str(REPO_ROOT / "results"))
    opts = p.parse_args(argv)
    if opts.bc_rnn_pretune is not None and (opts.methods != [BC_RNN] or not opts.checkpoints or opts.table_only):
        p.error(f"--bc-rnn-pretune trains groups for another process's row: give --methods \"{BC_RNN}\" alone and "
                "--checkpoints, without --table-only")
    opts.train_window = opts.train_window or None
    missing = [f"{t}{s}.npz" for t in opts.tasks for s in ("", "_markov") if not (Path(opts.data) / f"{t}{s}.npz").exists()]
    if missing and not opts.table_only:
        p.error(f"missing in {opts.data}: {', '.join(missing)}; make them with experiments/make_demos.py --tasks "
                + " ".join(opts.tasks))
    t0 = time.perf_counter()
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    if opts.bc_rnn_pretune is not None:
        for task in opts.tasks:
            data = Data(D.Demonstrations.load(Path(opts.data) / f"{task}.npz"), None)
            bc_rnn_pretune(task, data, tuple(opts.seeds), opts, opts.bc_rnn_pretune)
        print(f"{time.perf_counter() - t0:.0f} s (BC-RNN tuning groups {opts.bc_rnn_pretune}, no row)")
        return 0
    if not opts.table_only:
        run(opts.tasks, opts.methods, tuple(opts.seeds), opts, runs_path=out / "stages_runs.jsonl")
        print(f"{time.perf_counter() - t0:.0f} s (fits and rollouts, compilation included)")
    rows = store.read(out / "stages_runs.jsonl")
    lines = stages_report.write_markdown(out / "stages.md", SPEC, table_cells(opts.data), rows)
    if opts.figure:
        paths = stages_report.load_paths(out, opts.tasks, list(METHODS))
        drawn = [t for t in opts.tasks if any(task == t for _, task in paths)]  # no empty rows
        stages_report.figure(out / "stages_paths.png", paths, drawn, list(METHODS))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
