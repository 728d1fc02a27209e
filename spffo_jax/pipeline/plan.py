"""`spffo experiment`'s first stage: from the command line to a checked `Plan` (task, demos,
method, config, evaluation settings, run directory), or one UsageError line, before anything
is written. experiment.py runs the plan: fit, evaluate, write.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
from pathlib import Path
from typing import TYPE_CHECKING

import jax

from spffo_jax.data import DataError, Demonstrations, checksums, datasets
from spffo_jax.pipeline import methods

if TYPE_CHECKING:  # annotations only: experiment.py imports this module
    from spffo_jax.pipeline.experiment import Args

REPO_ROOT = Path(__file__).resolve().parents[2]
# On the biped a pi_L head acting one step off its option makes the robot fall: with plain EM its
# error there is larger than the zero action's (experiments/option_diagnostics.py), and the
# filtered option is off on about 1% of steps, at the switches. eps = 0.5 cut that error about
# 5x and two of three seeds walked (results/biped.md).
BIPED_HEAD_SMOOTHING = 0.5
# The biped's 20 training demos of 1000 steps (15 since the three-way split) fill one batch of 64
# trajectories, so an epoch was one Adam step and 3000 epochs left every method under-fitted
# (held-out likelihood and return still rising). Pieces of 100 steps give 3 batches per epoch
# for the same work per epoch (2 for 15 demos' 150 pieces).
BIPED_TRAIN_WINDOW = 100


def tasks() -> tuple[str, ...]:
    """Every task envs.make knows: the choices of --task."""
    import envs

    return tuple(getattr(envs, "ALL_NAMES", envs.NAMES))


class UsageError(ValueError):
    """Bad input: the run stops with this one line and exit code 2, before writing anything."""


@dataclasses.dataclass
class Plan:
    """Everything a run needs, resolved and checked."""

    args: Args
    method: methods.Method
    cfg: object
    ds: Demonstrations
    data: str  # the demos' --data spec
    supplementary: Demonstrations | None
    card: dict
    out: Path
    env: object
    episodes: int
    horizon: int
    eval_every_epochs: int
    settings: dict  # what config.json stores and a resume must match
    checksums: dict  # {file name: sha256} of the demos (and supplementary demos) read: the result's data


def default_eval_episodes() -> int:
    """A small batch on a CPU, a large one where JAX sees an accelerator."""
    return 8 if jax.default_backend() == "cpu" else 256


def default_eval_every_epochs() -> int:
    """Sparse learning curves on a CPU, where one biped evaluation costs about 30 s; dense on a GPU."""
    return 500 if jax.default_backend() == "cpu" else 100


def method_config(method: methods.Method, args: Args):
    """The method's Config from the flags that apply to it, the task's defaults and --baseline-config."""
    fields = {"max_epochs": args.max_epochs, "patience": args.patience or None, "eval_every": args.eval_every}
    if args.restarts is not None:
        fields["restarts"] = args.restarts
    if method.has_options:
        fields["num_options"] = args.options
    window = args.train_window
    if window is None:
        window = BIPED_TRAIN_WINDOW if args.task == "biped" and method.windowed else 0
    if window < 0:
        raise UsageError(f"--train-window must be a number of steps >= 1, or 0 for whole trajectories; got {window}")
    if window and not method.windowed:
        raise UsageError(f"--train-window: {method.label} does not train on batches of demonstrations")
    if window:
        fields["train_window"] = window
    spffo_like = method.module == "spffo_jax.spffo"
    if spffo_like:
        physics = args.task == "biped" if args.physics_constraints is None else args.physics_constraints
        if physics and method.fixed.get("task_constraints") == ():
            if args.physics_constraints:
                raise UsageError(f"--method {method.key} is SPFFO without Lagrangian constraints: drop "
                                 "--physics-constraints")
            physics = False
        if physics and args.task != "biped":
            raise UsageError("--physics-constraints are Table 1's limits of the biped; other tasks have none")
        if physics:
            from envs import biped_constraints

            fields["task_constraints"] = biped_constraints.table1_constraints()
        if "min_usage" not in method.fixed:
            fields["min_usage"] = None if args.no_usage_constraint else args.min_usage
        fields["head_smoothing"] = (args.head_smoothing if args.head_smoothing is not None
                                    else BIPED_HEAD_SMOOTHING if args.task == "biped" else 0.0)
        if args.hidden:
            fields["hidden_sizes"] = tuple(args.hidden)
    else:
        for flag, value in (("--hidden", args.hidden), ("--head-smoothing", args.head_smoothing),
                            ("--physics-constraints", args.physics_constraints)):
            if value:
                raise UsageError(f"{flag} is SPFFO's; give {method.label}'s Config fields with --baseline-config")
    if args.baseline_config:
        text = args.baseline_config
        if text.startswith("@"):  # a file: JSON with quotes and spaces survives no shell or make layer
            try:
                text = Path(text[1:]).read_text()
            except OSError as e:
                raise UsageError(f"--baseline-config {args.baseline_config}: {e.strerror}") from None
        try:
            extra = json.loads(text)
        except json.JSONDecodeError as e:
            raise UsageError(f"--baseline-config is not JSON: {e}") from None
        if not isinstance(extra, dict):
            raise UsageError("--baseline-config must be a JSON object of Config fields")
        fields.update({k: tuple(v) if isinstance(v, list) else v for k, v in extra.items()})
    try:
        return method.config(**fields)
    except ValueError as e:
        raise UsageError(f"--baseline-config: {e}" if args.baseline_config and "not a field" in str(e) else str(e))


def config_json(cfg) -> dict:
    """A Config as JSON: tuples as lists, constraints by name."""
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if f.name == "task_constraints":
            v = [c.name for c in v]
        out[f.name] = list(v) if isinstance(v, tuple) else v
    return out


def resolve(args: Args) -> Plan:
    import envs

    method = methods.get(args.method)
    demos_dir = REPO_ROOT / "data" / "demos"
    data = args.data or str(demos_dir / f"{args.task}.npz")
    data = data if data.startswith("minari:") else str(Path(data))  # a path as config.json has always held it
    hint = f"make it with `make demos TASKS={args.task}`" if args.task in tasks() and not args.data else ""
    ds = _load(data, hint)
    if ds.meta.get("task") not in (None, args.task):
        raise UsageError(f"{data} holds demos of {ds.meta['task']!r}, not {args.task!r}")
    # The card and the imperfect demos sit beside a local file (the shipped demos' folder for Minari).
    beside = demos_dir if data.startswith("minari:") else Path(data.split("?")[0]).parent
    card_path = beside / f"{args.task}.json"
    card = json.loads(card_path.read_text()) if card_path.exists() else {}
    supplementary, files = None, [data]
    if method.supplementary:
        files.append(args.supplementary or str(beside / f"{args.task}_supp.npz"))
        supplementary = _load(files[-1],
                              f"{method.label} needs imperfect demos: make them with "
                              f"`python experiments/make_supplementary.py --tasks {args.task}`")
    cfg = method_config(method, args)
    if args.episode_length is not None and args.episode_length < 1:
        raise UsageError(f"--episode-length must be a number of steps >= 1, got {args.episode_length}")
    try:  # what the fit would refuse (seeds, splits, options, the warm start), before anything is written
        method.check(ds, cfg, args.seeds)
    except ValueError as e:
        raise UsageError(f"{data}: {e}") from None
    eval_every_epochs = args.eval_every_epochs or default_eval_every_epochs()
    if eval_every_epochs < 1 or (args.eval_episodes is not None and args.eval_episodes < 1):
        raise UsageError("--eval-every-epochs and --eval-episodes must be positive")
    env = envs.make(args.task)
    if env.observation_size != ds.obs_dim or env.action_size != ds.act_dim:
        raise UsageError(f"{data}: obs/act dims {ds.obs_dim}/{ds.act_dim} do not match the {args.task} env's "
                         f"{env.observation_size}/{env.action_size}")
    episodes = args.eval_episodes or default_eval_episodes()
    horizon = ds.horizon if args.episode_length is None else args.episode_length
    num_options = getattr(cfg, "num_options", None)
    out = Path(args.out or REPO_ROOT / "runs" / args.task / method.run_dir(num_options)
               / datetime.datetime.now().strftime("%Y%m%d-%H%M%S"))
    settings = {"method": method.key, "config": config_json(cfg), "seeds": list(args.seeds), "task": args.task,
                "data": data, "eval_episodes": episodes, "eval_every_epochs": eval_every_epochs,
                "horizon": horizon}
    _check_run_dir(out, args.resume, settings)
    # A Minari id or an HDF5 spec with its '?mode=' names no one file: its checksum is unknown (None).
    sums = checksums(*(f.split("?")[0] for f in files if not f.startswith("minari:")))
    return Plan(args, method, cfg, ds, data, supplementary, card, out, env, episodes, horizon, eval_every_epochs,
                settings, {**{f: None for f in files if f.startswith("minari:")}, **sums})


def _load(spec: str, hint: str = "") -> Demonstrations:
    """datasets.load_any(spec), its errors (and a missing Minari/HDF5 reader) one UsageError line."""
    try:
        return datasets.load_any(spec)
    except DataError as e:
        raise UsageError(f"{e}" + (f" ({hint})" if hint else "")) from None
    except ImportError as e:
        raise UsageError(str(e)) from None


def _check_run_dir(out: Path, resume: bool, settings: dict) -> None:
    """A run directory that holds a run is continued only with --resume and the same settings."""
    holds_run = (out / "checkpoints").exists() and any((out / "checkpoints").iterdir())
    if holds_run and not resume:
        raise UsageError(f"{out} already holds a run: pass --resume to continue it, or choose another --out")
    saved_path = out / "config.json"
    if resume and saved_path.exists():
        saved = json.loads(saved_path.read_text())
        saved = {k: saved.get(k) for k in settings}
        fresh = json.loads(json.dumps(settings))
        if isinstance(saved["config"], dict):  # a resume may extend the budget (main records it)
            saved["config"] = {**saved["config"], "max_epochs": fresh["config"]["max_epochs"]}
        differ = sorted(k for k in settings if saved[k] != fresh[k])
        if differ:
            details = []
            for k in differ:
                if k == "config" and isinstance(saved[k], dict):
                    details += [f"config.{f}: {saved[k].get(f)!r} -> {fresh[k].get(f)!r}" for f in fresh[k]
                                if saved[k].get(f) != fresh[k].get(f)]
                else:
                    details.append(f"{k}: {saved[k]!r} -> {fresh[k]!r}")
            raise UsageError(f"--resume with settings that differ from {saved_path}: {'; '.join(details)}")
