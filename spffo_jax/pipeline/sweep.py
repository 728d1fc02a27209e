"""`spffo sweep`: the same experiment for several methods, all seeds in one program each, resumable.

    spffo sweep --task ant --methods spffo,bc --seeds 5
    spffo sweep --all                       # every task with demos x every method x 5 seeds, + K = 1, 2, 8

Each (task, method, K) writes runs/<task>/<method>[-k<K>]/sweep-<S>seeds and passes --resume:
a finished run (its summary.json exists) is skipped, a killed one continues from its last
checkpoint, so chains of sweeps can run across sessions and machines. Arguments after `--`
go to every `spffo experiment` call (e.g. `-- --eval-episodes 64`).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

from spffo_jax import cli
from spffo_jax.pipeline import methods
from spffo_jax.pipeline.plan import REPO_ROOT, tasks as _tasks

# Args has a field named `methods` (the --methods flag): inside its class body that name is the
# field, so the body reads the registry through these module-level names instead.
_METHOD_KEYS = tuple(methods.METHODS)
_DEFAULT_OPTIONS = methods.DEFAULT_OPTIONS

ABLATION_K = (1, 2, 8)


@dataclasses.dataclass(frozen=True)
class Args:
    task: str | None = cli.arg(help="the task (or --all)", choices=_tasks())
    methods: str = cli.arg("spffo", help=f"comma-separated methods ({','.join(_METHOD_KEYS)})")
    seeds: int = cli.arg(5, help="seeds 0..SEEDS-1, fitted at once")
    options: int = cli.arg(_DEFAULT_OPTIONS, help="number of options K (methods with options)")
    max_epochs: int = cli.arg(3000, help="training epochs")
    runs: str = cli.arg("runs", help="where run directories go", metavar="DIR")
    data_dir: str = cli.arg(str(REPO_ROOT / "data" / "demos"), help="where <task>.npz demos are", metavar="DIR")
    all: bool = cli.arg(False, help="every task with demos x every method (ISW-BC and DVL where supplementary "
                                    f"demos exist) x SEEDS, plus SPFFO with K in {ABLATION_K}")
    dry_run: bool = cli.arg(False, help="print the runs it would make, make none")


def plan(args: Args, extra: list[str]) -> list[tuple[str, str, int, list[str]]]:
    """[(task, method, K, experiment argv)] in order; ValueError (one line) for a sweep that cannot run."""
    data = Path(args.data_dir)
    if args.all:
        tasks = [t for t in _tasks() if (data / f"{t}.npz").exists()]
        if not tasks:  # else a sweep of nothing would pass for a finished one
            raise ValueError(f"no <task>.npz demos in {data} for --all (make demos, or give --data-dir)")
        chosen = list(methods.METHODS)
    else:
        if args.task is None:
            raise ValueError("give --task (or --all)")
        tasks, chosen = [args.task], [m.strip() for m in args.methods.split(",") if m.strip()]
        for m in chosen:
            methods.get(m)  # an unknown method fails here, before any run
    out = []
    for task in tasks:
        jobs = [(m, args.options) for m in chosen]
        if args.all:
            jobs += [("spffo", k) for k in ABLATION_K]
        for key, k in jobs:
            method = methods.get(key)
            if method.supplementary and not (data / f"{task}_supp.npz").exists():
                if args.all:
                    continue  # ISW-BC and DVL only where their imperfect demos exist
                raise ValueError(f"{method.label} needs {data / f'{task}_supp.npz'} "
                                 f"(python experiments/make_supplementary.py --tasks {task})")
            run_dir = Path(args.runs) / task / method.run_dir(k) / f"sweep-{args.seeds}seeds"
            argv = ["--task", task, "--method", key, "--data", str(data / f"{task}.npz"), "--options", str(k),
                    "--seeds", *map(str, range(args.seeds)), "--max-epochs", str(args.max_epochs),
                    "--out", str(run_dir), "--resume", *extra]
            out.append((task, key, k, argv))
    return out


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    own = argv[: argv.index("--")] if "--" in argv else argv
    try:
        args = cli.parse(Args, own, prog="spffo sweep", description=__doc__.split("\n\n")[0])
    except cli.UsageExit as e:
        return e.code
    try:
        jobs = plan(args, extra)
    except ValueError as e:
        return cli.fail(str(e))
    from spffo_jax.pipeline import experiment

    for i, (task, key, k, run_argv) in enumerate(jobs, 1):
        out = Path(run_argv[run_argv.index("--out") + 1])
        label = f"[{i}/{len(jobs)}] {methods.get(key).name(k)} on {task}"
        if (out / "summary.json").exists():
            print(f"{label}: done, skipped ({out})")
            continue
        print(f"{label} -> {out}" + (" (dry run)" if args.dry_run else ""), flush=True)
        if args.dry_run:
            continue
        t0 = time.time()
        code = experiment.main(run_argv)
        if code != 0:
            print(f"{label}: failed with exit code {code}", file=sys.stderr)
            return code
        print(f"{label}: {time.time() - t0:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
