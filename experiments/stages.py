"""Success on the staged memory tasks: the expert, flat BC, the oracle, and the learners with options.

    .venv/bin/python experiments/stages.py --methods Expert BC "Oracle (BC + true stage)" --seeds 0 1 2 3 4
    .venv/bin/python experiments/stages.py --tasks patrol --methods SPFFO --seeds 0 --figure
    .venv/bin/python experiments/stages.py --tasks cue --seeds 0 --episodes 16 --max-epochs 200 --out /tmp/s

For each task of envs.registry.STAGED_NAMES it reads data/demos/<task>.npz (the stage dropped
from obs) and <task>_markov.npz (the stage appended as a one-hot), builds one policy per seed
with each chosen method of METHODS, rolls it out in the MJX env (``envs.rollout``: episodes
vmapped, one jitted program per policy and env) and scores success with the env's own
bookkeeping (``envs.pointmass.episode_success``). Every result is appended to
OUT/stages_runs.jsonl, and OUT/stages.md (one row per method, one column per task, success in
percent as mean ± std over seeds) is rewritten from all of its lines, so methods can be run
in separate invocations; each method's first-seed paths are kept in OUT/stages_paths/ and
``--figure`` draws OUT/stages_paths.png from all of them (both in experiments/stages_report.py).

A method is one entry of METHODS: a function ``(task, Data, seeds, opts) -> [Policy per
seed]``; the learners of spffo_jax.pipeline.methods enter through ``registry``. The flat policy must do
visibly worse than the oracle, or the task does not test memory.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

import envs  # noqa: E402
from envs import patrol, pointmass  # noqa: E402
from envs.registry import STAGED_NAMES  # noqa: E402
from spffo_jax import data as D, spffo  # noqa: E402
from spffo_jax.baselines import bc  # noqa: E402
from spffo_jax.evaluation import summary  # noqa: E402
from spffo_jax.evaluation.metrics import option_recovery  # noqa: E402
from spffo_jax.evaluation.observability import mode_observability  # noqa: E402
from spffo_jax.pipeline import methods  # noqa: E402

from experiments import stages_report  # noqa: E402


class Data(NamedTuple):
    demos: D.Demonstrations  # stage not in obs
    markov: D.Demonstrations  # stage appended to obs as a one-hot


class Policy(NamedTuple):
    """What ``envs.rollout`` needs: the env it acts in (the oracle's shows the stage)."""

    env: Any
    policy_fn: Callable
    params: Any
    init_carry: Callable | None
    option_match: float | None = None  # a fit with options: its Viterbi options against OPTION_LABELS, held out
    # ... and how well the current observation alone predicts those options (options_observability)
    option_observability: dict | None = None


def expert(task, data: Data, seeds, opts) -> list[Policy]:
    """The scripted expert, reading the true stage (its seeds differ only in the episodes)."""
    env = pointmass.StageObservation(envs.make(task))
    params, init_carry, policy_fn = env.expert
    return [Policy(env, policy_fn, params, init_carry) for _ in seeds]


def _bc_policies(ds: D.Demonstrations, env, seeds, opts) -> list[Policy]:
    cfg = bc.Config(max_epochs=opts.max_epochs, patience=opts.patience, train_window=opts.train_window,
                    nll_beta=opts.nll_beta)
    result = bc.fit(ds, cfg, seeds=seeds)
    _, init_carry, policy_fn = bc.make_policy(result)
    return [Policy(env, policy_fn, jax.tree.map(lambda x: x[i], result.params), init_carry)
            for i in range(len(seeds))]


def flat_bc(task, data: Data, seeds, opts) -> list[Policy]:
    """BC on the demos: a Markov policy of the observation alone."""
    return _bc_policies(data.demos, envs.make(task), seeds, opts)


def oracle(task, data: Data, seeds, opts) -> list[Policy]:
    """BC on the Markov control (obs + stage one-hot), acting with the env's own true stage."""
    return _bc_policies(data.markov, pointmass.StageObservation(envs.make(task)), seeds, opts)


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
    if method.has_options:
        options = [np.asarray(method.segment(result, demos, i)) for i in seeds]
        observability = [options_observability(o, demos) for o in options]
        if task in OPTION_LABELS:
            match = [option_recovery(o[np.asarray(result.report_indices)], OPTION_LABELS[task](test), test.mask)["accuracy"]
                     for o in options]
    return [Policy(envs.make(task), policy_fn, jax.tree.map(lambda x: x[i], result.params), init_carry, match[i],
                   observability[i]) for i in seeds]


def registry(key: str) -> Callable[..., list[Policy]]:
    """A learner of spffo_jax.pipeline.methods fitted on the demos (stage not in obs), every seed in one
    program; methods with options get one option per stage. Its deterministic policy acts."""

    def fit(task, data: Data, seeds, opts) -> list[Policy]:
        method = methods.get(key)
        fields = dict(max_epochs=opts.max_epochs, patience=opts.patience, train_window=opts.option_window)
        if method.has_options:
            fields["num_options"] = envs.make(task).num_stages
        if _takes_nll_beta(method):
            fields["nll_beta"] = opts.nll_beta
        result = method.fit(data.demos, method.config(**fields), seeds=seeds, progress=opts.progress)
        return _deterministic_policies(method, result, task, data.demos)

    fit.__doc__ = f"{key} through spffo_jax.pipeline.methods"
    return fit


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
LABELLED = "SPFFO on next-target labels (diagnostic)"


def labelled_spffo(task, data: Data, seeds, opts) -> list[Policy]:
    """SPFFO's model fitted with its options given (OPTION_LABELS: the E-step's posterior replaced
    by the labels for the whole fit, Config.label_warmup_steps), acting as SPFFO does, without
    them. Not a learner: it asks whether the model class can solve the task once it has the
    right options, which separates EM's choice of options from everything after it."""
    if task not in OPTION_LABELS:
        raise SystemExit(f"{LABELLED}: no option labels for {task} (only {', '.join(OPTION_LABELS)})")
    # one initialisation (_spffo_variant): restarts choose among EM's optima, and with the options given there is none
    return _spffo_variant(task, data, seeds, opts, dict(label_warmup_steps=spffo.LABELS_THROUGHOUT),
                          init_labels=OPTION_LABELS[task](data.demos))


def _spffo_variant(task, data: Data, seeds, opts, fields: dict, init_labels=None) -> list[Policy]:
    """SPFFO fitted as the learners' rows are (one option per stage, the run's epochs, patience,
    pieces and nll_beta), with one initialisation per seed and `fields` of Config on top (they
    may replace any of those)."""
    method = methods.get("spffo")
    cfg = method.config(**{**dict(num_options=envs.make(task).num_stages, max_epochs=opts.max_epochs, patience=opts.patience,
                                  train_window=opts.option_window, nll_beta=opts.nll_beta, restarts=1), **fields})
    result = method.fit(data.demos, cfg, seeds=seeds, progress=opts.progress, init_labels=init_labels)
    return _deterministic_policies(method, result, task, data.demos)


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
    return _spffo_variant(task, data, seeds, opts, variant_fields(DWELL, task))


FLOORED = "SPFFO (dwell prior, std floor)"
FLOOR_STD = 0.3  # m/s, about the demos' action std per dimension (0.2-0.3 on patrol and cue)


def floored_spffo(task, data: Data, seeds, opts) -> list[Policy]:
    """The dwell row with a floor on pi_L's std (Config.min_std = FLOOR_STD). Why: a std below the
    floor buys nothing, so the likelihood stops paying options for precision on steps where
    nothing is at stake; on cue, seed 3, the dwell row's options matched the cue at 0.40 (25%),
    with the floor at 1.00 (100%) (results/README.md)."""
    return _spffo_variant(task, data, seeds, opts, variant_fields(FLOORED, task))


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
    return _spffo_variant(task, data, seeds, opts, variant_fields(DECISIONS, task))


def variant_fields(name: str, task: str) -> dict:
    """The Config fields the SPFFO variant rows (DWELL, FLOORED, DECISIONS) set on top of SPFFO's,
    as fitted and as recorded in their run lines; {} for any other row."""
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
    reference for what a policy that may remember learns from the same demos, without options."""
    from experiments import recurrent_bc  # it imports this module for the rollout

    policies = []
    for seed in seeds:
        model, params, norm, _ = recurrent_bc.fit(data.demos, recurrent_bc.STEPS, seed)
        init_carry, policy_fn = recurrent_bc.policy(model, norm)
        policies.append(Policy(envs.make(task), policy_fn, params, init_carry))
    return policies


#: The learners of spffo_jax.pipeline.methods with a row here.
LEARNERS = ("spffo", "spffo_plain", "pffo", "hips")
#: Row name -> method; the learners' rows are named as in Table 2.
METHODS: dict[str, Callable[..., list[Policy]]] = {
    "Expert": expert,
    "BC": flat_bc,
    "Oracle (BC + true stage)": oracle,
    **{methods.get(k).label: registry(k) for k in LEARNERS},
    DWELL: dwell_spffo,
    FLOORED: floored_spffo,
    DECISIONS: decision_spffo,
    LABELLED: labelled_spffo,
    RECURRENT: recurrent_bc_row,
}


def evaluate(policy: Policy, episodes: int, seed: int, trajectory: bool = False):
    """Success rate of ``episodes`` episodes (and the rollout, if ``trajectory``)."""
    out = envs.rollout(policy.env, policy.policy_fn, policy.params, jax.random.PRNGKey(10_000 + seed), episodes,
                       init_carry=policy.init_carry, return_trajectory=True)
    rate = float(pointmass.episode_success(out.info, out.mask).mean())
    return (rate, out) if trajectory else rate


def run(tasks, methods, seeds, opts, log=print, runs_path: Path | None = None) -> tuple[dict, dict]:
    """{method: {task: [success per seed]}}, and {(method, task): rollout of the first seed} for
    the figure. With `runs_path`, every (task, method) result is appended there as it finishes
    (one JSON line per seed, with the commit), so a cut run keeps what it measured."""
    results = {m: {} for m in methods}
    rollouts = {}
    prov = summary.provenance()
    for task in tasks:
        data = Data(D.Demonstrations.load(Path(opts.data) / f"{task}.npz"),
                    D.Demonstrations.load(Path(opts.data) / f"{task}_markov.npz"))
        for name in methods:
            t0 = time.perf_counter()
            policies = METHODS[name](task, data, seeds, opts)
            rates, matches = [], [p.option_match for p in policies]
            observability = [p.option_observability for p in policies]
            for seed, policy in zip(seeds, policies):
                rate, out = evaluate(policy, opts.episodes, seed, trajectory=True)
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
                with open(runs_path, "a") as f:
                    f.writelines(json.dumps({"task": task, "method": name, "seed": int(seed), "success": float(r),
                                             "episodes": opts.episodes, "max_epochs": opts.max_epochs,
                                             "option_window": opts.option_window, "wall_s": wall,
                                             "nll_beta": nll_beta_of(name, opts), "option_match": match,
                                             "option_observability": obs,
                                             **variant_fields(name, task),
                                             "commit": prov["commit"], "device": prov["device"], "date": prov["date"]})
                                 + "\n" for seed, r, match, obs in zip(seeds, rates, matches, observability))
    return results, rollouts


#: The rows whose fits train with --nll-beta: BC, the oracle, the diagnostic, the SPFFO variant rows and
#: the learners whose Config has the field (HIPS has none).
NLL_BETA_ROWS = frozenset({"BC", "Oracle (BC + true stage)", LABELLED, DWELL, FLOORED, DECISIONS,
                           *(methods.get(k).label for k in LEARNERS if _takes_nll_beta(methods.get(k)))})


def nll_beta_of(name: str, opts) -> float | None:
    """The nll_beta a row's fit trained with (None: the expert, and learners without the field)."""
    return opts.nll_beta if name in NLL_BETA_ROWS else None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tasks", nargs="+", choices=STAGED_NAMES, default=list(STAGED_NAMES))
    p.add_argument("--methods", nargs="+", choices=list(METHODS), default=list(METHODS))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--episodes", type=int, default=64, help="evaluation episodes per seed")
    p.add_argument("--max-epochs", type=int, default=1500)
    p.add_argument("--patience", type=int, default=300)
    p.add_argument("--train-window", type=int, default=50,
                   help="BC trains on pieces of this many steps (more, smaller batches per epoch); 0: whole")
    p.add_argument("--option-window", type=int, default=50,
                   help="the methods with options train on pieces of this many steps, as BC does; 0: whole "
                        "trajectories (on patrol's 76 x 500 training steps an epoch is then one Adam step of 64, "
                        "11x fewer than BC's; the smoothed posterior of a piece still sees the arm it visits)")
    p.add_argument("--nll-beta", type=float, default=0.5,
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
    p.add_argument("--data", default=str(REPO_ROOT / "data" / "demos"))
    p.add_argument("--out", default=str(REPO_ROOT / "results"))
    opts = p.parse_args(argv)
    opts.train_window = opts.train_window or None
    opts.option_window = opts.option_window or None
    missing = [f"{t}{s}.npz" for t in opts.tasks for s in ("", "_markov") if not (Path(opts.data) / f"{t}{s}.npz").exists()]
    if missing and not opts.table_only:
        p.error(f"missing in {opts.data}: {', '.join(missing)}; make them with experiments/make_demos.py --tasks "
                + " ".join(opts.tasks))
    t0 = time.perf_counter()
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    if not opts.table_only:
        run(opts.tasks, opts.methods, tuple(opts.seeds), opts, runs_path=out / "stages_runs.jsonl")
        print(f"{time.perf_counter() - t0:.0f} s (fits and rollouts, compilation included)")
    from experiments import recurrent_bc  # it imports this module for the rollout

    everything = stages_report.read_runs(out / "stages_runs.jsonl", list(METHODS))
    facts = stages_report.RowFacts(DWELL_INIT, FLOOR_STD, (recurrent_bc.HIDDEN, recurrent_bc.STEPS),
                                   (DECISION_WARMUP, DECISION_WINDOW))
    stages_report.write_markdown(out / "stages.md", everything, list(STAGED_NAMES), opts,
                                 stages_report.run_settings(out / "stages_runs.jsonl"), facts)
    if opts.figure:
        paths = stages_report.load_paths(out, opts.tasks, list(METHODS))
        drawn = [t for t in opts.tasks if any(task == t for _, task in paths)]  # no empty rows
        stages_report.figure(out / "stages_paths.png", paths, drawn, list(METHODS))
    print("\n".join(stages_report.table(everything, list(STAGED_NAMES))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
