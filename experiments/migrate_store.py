"""One-off (2026-12-24): the stores of the results tables before the run store, as its rows.

    .venv/bin/python experiments/migrate_store.py table2 stages recovery restarts

Reads each old store as commit BASE holds it (`git show BASE:results/...`), so the migration
can be rerun after the files it replaces are gone, and writes results/<family>_runs.jsonl in
the run store's format (spffo_jax/reporting/store.py). What the old stores did not record is
read from git, never assumed:

- settings: the rows recorded a few; every other setting is the default of the commit the row
  names (its Config read from that commit's source), and a field that commit did not have yet
  takes the behaviour before it: one initialisation (`restarts` 1), a random start (`init`
  "random"); the rest (nll_beta 0, no dwell prior, no std floor, a warm-up that a random
  start without labels never uses) are today's defaults, which do what no field did;
- data: the sha256 of the demos file in that commit's tree;
- provenance: a row whose commit the old store lacks says so (commit null) and names the
  commit that stored it; typed-in numbers are not carried, only where they came from.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

BASE = "df09f06"  # the last commit with the old stores
RESULTS = REPO_ROOT / "results"
#: A Config field absent at a row's commit: what the fit did before the field existed.
BEFORE = {"restarts": 1, "init": "random"}
CONFIG_FILES = {"spffo": ("spffo_jax/spffo/objective.py", "spffo_jax/objective.py", "spffo_jax/spffo.py"),
                **{m: (f"spffo_jax/baselines/{m}.py",) for m in ("bc", "pffo", "hips", "iswbc", "dvl")}}
CONFIG_FILES["spffo_plain"] = CONFIG_FILES["spffo"]


def git(*args: str) -> bytes:
    return subprocess.run(["git", *args], cwd=REPO_ROOT, capture_output=True, check=True).stdout


def old(path: str) -> str:
    """A file as commit BASE holds it."""
    return git("show", f"{BASE}:{path}").decode()


def base(commit: str | None) -> str | None:
    return None if commit is None else commit.split("+")[0]


@functools.lru_cache(maxsize=None)
def commit_date(commit: str) -> str:
    return git("log", "-1", "--format=%cI", base(commit)).decode().strip()


@functools.lru_cache(maxsize=None)
def blob_sha(commit: str, path: str) -> str | None:
    """sha256 of `path` in `commit`'s tree (None where it has no such file)."""
    try:
        return hashlib.sha256(git("show", f"{base(commit)}:{path}")).hexdigest()
    except subprocess.CalledProcessError:
        return None


def data_at(commit: str, *files: str) -> dict:
    return {Path(f).name: blob_sha(commit, f) for f in files}


def _class_defaults(src: str, name: str) -> tuple[dict, list[str]]:
    """({field: default} of class `name` in `src`, its base classes), by ast (nothing imported)."""
    for node in ast.parse(src).body:
        if isinstance(node, ast.ClassDef) and node.name == name:
            fields = {b.target.id: ast.literal_eval(b.value) for b in node.body
                      if isinstance(b, ast.AnnAssign) and b.value is not None and _literal(b.value)}
            return fields, [ast.unparse(x).split(".")[-1] for x in node.bases]
    return {}, []


def _literal(node) -> bool:
    try:
        ast.literal_eval(node)
        return True
    except ValueError:
        return False


@functools.lru_cache(maxsize=None)
def _config_at(commit: str, method: str) -> str:
    for path in CONFIG_FILES[method]:
        try:
            src = git("show", f"{base(commit)}:{path}").decode()
        except subprocess.CalledProcessError:
            continue
        fields, bases = _class_defaults(src, "Config")
        if not fields and not bases:
            continue
        if bases and bases[0] != "object":  # the baselines' shared fields (baselines/_fit.py)
            fit = git("show", f"{base(commit)}:spffo_jax/baselines/_fit.py").decode()
            for name in reversed(bases):
                while name:
                    more, up = _class_defaults(fit, name)
                    fields = {**more, **fields}
                    name = up[0] if up else None
        return json.dumps(fields)
    raise SystemExit(f"no Config of {method} at {commit}")


def config_at(commit: str, method: str) -> dict:
    """{field: default} of `method`'s Config at `commit` (literal defaults; tuples as lists)."""
    return json.loads(_config_at(commit, method))


def settings_at(commit: str, method: str, today: dict, explicit: set, recorded: dict) -> dict:
    """A row's complete settings: today's for the fields the run's code set explicitly (its
    flags, which `explicit` names), those the method pins (Method.fixed) and those the commit
    lacks a literal for, the commit's defaults
    for the others, BEFORE (or today's default) for a field the commit did not have, and the
    `recorded` values on top."""
    from spffo_jax.pipeline import methods

    then = config_at(commit, method)
    fixed = set(methods.get(method).fixed)  # what defines the method (plain EM: no constraints)
    out = dict(today)
    for name, value in today.items():
        if name in explicit or name in recorded or name in fixed:
            continue
        if name in then:
            out[name] = then[name]
        elif name in BEFORE:
            out[name] = BEFORE[name]
    return {**out, **recorded}


# --------------------------------------------------------------------------- Table 2


#: What `spffo experiment` sets in every method's Config from its flags and the task
#: (experiment.method_config; unchanged since commit 9ae8d77, the oldest stored row's).
EXPERIMENT_SETS = {"max_epochs", "patience", "eval_every", "num_options", "train_window", "task_constraints",
                   "min_usage", "head_smoothing", "hidden_sizes", "horizon"}
# The dates of the sweeps the old store kept without one (results/README.md, Table 2).
SWEEP_EPOCHS = 3000  # `spffo sweep`'s default, which these sweeps ran with (results/timing.md)


def table2() -> list[dict]:
    from spffo_jax.pipeline import methods
    from spffo_jax.reporting import cells as cells_lib

    rows = []
    for name, cell in json.loads(old("results/table2_cells.json")).items():
        method = methods.by_label(cell["method"])
        k = int(cell["method"].split(" K=")[1]) if " K=" in cell["method"] else methods.DEFAULT_OPTIONS
        options = {"num_options": k} if method.has_options else {}
        task = cell["task"]
        files = [f"data/demos/{task}.npz"] + ([f"data/demos/{task}_supp.npz"] if method.supplementary else [])
        today = cells_lib.defaults(method.key, task)
        source = cell.get("source", "")
        extra = {key: cell[key] for key in ("gait", "gait_marginal", "expert_return", "random_return", "curve", "decoder")
                 if cell.get(key) is not None}
        summary = _summary(cell)
        if source.startswith("typed in"):
            code = "a85e3cb"  # the ant sweep's code (results/timing.md); a4284e1 typed its numbers in
            rows.append({"method": method.key, "task": task, "settings": {"max_epochs": SWEEP_EPOCHS, **options},
                         "data": {}, "episodes": cell["episodes"], "seeds": list(range(cell["seeds"])), "values": {},
                         "commit": code, "device": cell["device"], "date": "2026-12-12", "run": cell["run"],
                         "provenance": "typed_in",
                         "source": source + "; its numbers are in `git show a4284e1:results/table2.md`, not in this "
                                            "store" + (f" (options: {cell['decoder']})" if cell.get("decoder") else "")})
        elif "stored by make table at commit" in source:
            stored = source.split("stored by make table at commit ")[1].split(";")[0]
            rows.append(_measured(method.key, task, cell, stored, today, {"max_epochs": SWEEP_EPOCHS, **options}, files,
                                  list(range(cell["seeds"])), summary, extra, commit=None,
                                  source=source + f"; the run did not record its commit: settings and demos are those "
                                                  f"of commit {stored}, which stored the cell ({SWEEP_EPOCHS} epochs, "
                                                  "`spffo sweep`'s), its date that commit's"))
        else:  # a run of the two-seed fidelity rows, whose cell kept its commit
            rows.append(_measured(method.key, task, cell, cell["commit"], today, options, files,
                                  list(range(cell["seeds"])), summary, extra, commit=cell["commit"],
                                  source=source + "; settings: `spffo experiment`'s defaults at its commit (read from "
                                                  "git), its date that commit's: the old store kept neither"))
        lent = cell.get("fidelity_of")
        if lent:  # a smaller run the old store lent this cell its fidelity from: a row of its own
            rows.append(_measured(method.key, task, lent, lent["commit"], today, options, files,
                                  list(range(lent["seeds"])), _summary(lent), {}, commit=lent["commit"],
                                  source=lent["source"] + "; settings: `spffo experiment`'s defaults at its commit "
                                                          "(read from git), its date that commit's"))
    return rows


def _summary(cell: dict) -> dict:
    """The {"mean", "std"} an old cell kept of each statistic (it kept no per-seed values)."""
    out = {name: cell[name] for name in ("return", "normalized_score", "option_accuracy", "heldout_ll")
           if cell.get(name) is not None}
    if cell.get("return_marginal"):
        out["return_marginal"] = {k: cell["return_marginal"][k] for k in ("mean", "std")}
    for dist, stat in (cell.get("fidelity") or {}).items():
        out[f"fidelity/{dist}"] = {"mean": stat["mean"], "std": stat["std"],
                                   **({"n": stat["seeds"]} if stat.get("seeds") is not None else {})}
    return out


def _measured(method, task, cell, at, today, recorded, files, seeds, summary, extra, commit, source) -> dict:
    return {"method": method, "task": task, "settings": settings_at(at, method, today, EXPERIMENT_SETS, recorded),
            "data": data_at(at, *files), "episodes": cell["episodes"], "seeds": seeds, "values": {},
            "summary": summary, "commit": commit, "device": cell["device"], "date": commit_date(at), "run": cell["run"],
            "provenance": "measured", "source": source, "extra": extra}


# --------------------------------------------------------------------------- the staged tasks


#: What experiments/stages.py sets in a row's Config from its options (stages.bc_config,
#: learner_config, variant_config); the CLI defaults of every commit the lines name: patience 300,
#: BC's pieces 50 steps (neither recorded in a line).
STAGES_SETS = {"max_epochs", "patience", "train_window", "num_options", "nll_beta"}
STAGES_UNRECORDED = {"patience": 300, "train_window": 50}
VARIANT_KEYS = ("min_dwell", "init", "min_std", "label_warmup_steps", "train_window")


def stages() -> list[dict]:
    from experiments import stages as st
    from experiments import stages_store

    lines = [json.loads(x) for x in old("results/stages_runs.jsonl").splitlines() if x.strip()]
    groups: dict = {}
    for n, line in enumerate(lines, 1):  # one invocation's (task, method): one commit and date
        key = (line["task"], line["method"], line["commit"], line["date"], line["episodes"], line["max_epochs"],
               line["option_window"], line.get("nll_beta", "absent"), *(line.get(k) for k in VARIANT_KEYS))
        groups.setdefault(key, []).append((n, line))
    rows = []
    for group in groups.values():
        n0, first = group[0]
        name, task, commit = first["method"], first["task"], first["commit"]
        beta = first.get("nll_beta")
        opts = SimpleNamespace(max_epochs=first["max_epochs"], option_window=first["option_window"],
                               nll_beta=0.0 if beta is None else beta, **STAGES_UNRECORDED)  # before the field: 0
        variant = {k: first[k] for k in VARIANT_KEYS if k in first} if name in (st.DWELL, st.FLOORED, st.DECISIONS) \
            else None
        today = stages_store.row_settings(name, task, opts, variant)
        key = "bc" if name in ("BC", st.ORACLE) else stages_store.LEARNER_ROWS.get(name) or \
            ("spffo" if name in (st.LABELLED, st.DWELL, st.FLOORED, st.DECISIONS) else None)
        explicit = STAGES_SETS | ({"restarts", *variant_fields_of(st, name, task, variant)} if key == "spffo" and
                                  name not in stages_store.LEARNER_ROWS else set())
        settings = settings_at(commit, key, today, explicit, {}) if key else today
        data = {} if name == "Expert" else data_at(commit, f"data/demos/{task}{'_markov' if name == st.ORACLE else ''}.npz")
        values = {"success": [line["success"] for _, line in group]}
        for field in ("option_match", "option_observability"):
            if any(line.get(field) is not None for _, line in group):
                values[field] = [line.get(field) for _, line in group]
        rows.append({"method": name, "task": task, "settings": settings, "data": data, "episodes": first["episodes"],
                     "seeds": [line["seed"] for _, line in group], "values": values, "commit": commit,
                     "device": first["device"], "date": first["date"], "run": "experiments/stages.py",
                     "provenance": "measured", "extra": {"wall_s": first["wall_s"]},
                     "source": f"results/stages_runs.jsonl of commit {BASE}, lines {n0}-{group[-1][0]}; patience and "
                               "BC's pieces the CLI's defaults (300, 50), the rest of the Config its commit's defaults "
                               "(read from git), the demos that commit's"})
    return rows


def variant_fields_of(st, name: str, task: str, variant: dict | None) -> dict:
    return st.variant_fields(name, task) if variant is None else variant


# --------------------------------------------------------------------------- the recovery benchmark


RECOVERY_VALUES = ("labelled", "oracle", "recovery", "nmi", "heldout_ll", "epochs", "chosen_restart", "restart_heldout",
                   "wall_s", "elapsed_s")


def recovery() -> list[dict]:
    """Each old line (one instance) as a row. Its fit: what the line recorded (restarts, init,
    warm-up, linear_hmm's k-means starts) and its commit's Config defaults for the rest (max_epochs
    3000 at every commit named; no line ran a shorter fit: the fewest epochs any ran is 680)."""
    sys.path.insert(0, str(REPO_ROOT / "experiments"))
    import bench_recovery
    from spffo_jax.spffo import Config

    rows = []
    lines = [json.loads(x) for x in old("results/recovery_runs.jsonl").splitlines() if x.strip()]
    for n, line in enumerate(lines, 1):
        recorded = {"num_options": line["K"], "restarts": line["restarts"], **({"init": line["init"]} if "init" in line
                                                                                else {}),
                    **({"label_warmup_steps": line["warmup"]} if "warmup" in line else {})}
        today = bench_recovery.fit_settings(Config(num_options=line["K"]))
        settings = {**settings_at(line["commit"], "spffo", today, set(), recorded),
                    "linear_hmm_inits": line.get("linear_hmm_inits")}  # not recorded before the warm start: none
        prov = {"commit": line["commit"], "device": line["device"], "date": commit_date(line["commit"])}
        extra = {k: line[k] for k in ("processes", "sharing") if k in line}
        row = bench_recovery.store_row(line["family"], line["N"], line["T"], line["instance"], settings,
                                       {k: line[k] for k in RECOVERY_VALUES if k in line}, prov, extra)
        row["source"] = (f"results/recovery_runs.jsonl of commit {BASE}, line {n}; the fields it did not record are "
                         "its commit's Config defaults (read from git), its date that commit's")
        rows.append(row)
    return rows


# --------------------------------------------------------------------------- restarts


#: The probe's rows named no commit or device: restarts.md of the commit that stored them
#: (879c475, 2026-12-16) names its writer's, commit 7ab834b+dirty on the CPU.
PROBE_COMMIT, PROBE_DEVICE = "7ab834b+dirty", "cpu"
RESTARTS_SETS = {"num_options", "max_epochs", "restarts", "patience"}


def restarts() -> list[dict]:
    sys.path.insert(0, str(REPO_ROOT / "experiments"))
    import restarts as probe

    lines = [json.loads(x) for x in old("results/restarts_runs.jsonl").splitlines() if x.strip()]
    rows = []
    for family, data_seed in dict.fromkeys((x["family"], x["data_seed"]) for x in lines):
        mine = sorted((x for x in lines if (x["family"], x["data_seed"]) == (family, data_seed)), key=lambda x: x["init"])
        today = probe.fit_settings(family, data_seed, probe.probe_config(1500))  # restarts.md: 1500 epochs at most
        rows.append({"method": "spffo", "task": family, "settings": settings_at(PROBE_COMMIT, "spffo", today,
                                                                                 RESTARTS_SETS, {}),
                     "data": {}, "episodes": None, "seeds": [x["init"] for x in mine],
                     "values": {k: [x[k] for x in mine] for k in ("recovery", "heldout_ll", "epochs", "heldout_by")},
                     "commit": PROBE_COMMIT, "device": PROBE_DEVICE, "date": commit_date(PROBE_COMMIT),
                     "run": "experiments/restarts.py", "provenance": "measured",
                     "extra": {"wall_s_all_members": mine[0]["wall_s_all_members"]},
                     "source": f"results/restarts_runs.jsonl of commit {BASE}; commit and device from the header of "
                               "restarts.md of commit 879c475, which stored the lines; the date that commit's; the "
                               "Config its commit's defaults (read from git: no warm start yet, so init random)"})
    return rows


def restarts_timing() -> list[dict]:
    sys.path.insert(0, str(REPO_ROOT / "experiments"))
    import restarts as probe

    rows = []
    for line in (json.loads(x) for x in old("results/restarts_timing.jsonl").splitlines() if x.strip()):
        today = probe.fit_settings("switching_linear", 0, probe.timing_config(line["members"], line["epochs"]))
        row = {"method": "spffo", "task": "switching_linear",
               "settings": settings_at(line["commit"], "spffo", today, RESTARTS_SETS, {}), "data": {},
               "episodes": None, "seeds": [0], "values": {"wall_s": [line["wall_s"]]}, "commit": line["commit"],
               "device": line["device"], "date": line["date"], "run": "experiments/restarts.py --timing-only",
               "provenance": "measured", "extra": {k: line[k] for k in ("backend", "jax")}}
        if "source" in line:  # copied by hand from a table, rounded: not carried as measured
            row.update(values={}, provenance="typed_in",
                       source=f"the {line['device']} times of commit {line['commit']} were copied by hand from "
                              "restarts.md (rounded to 1 s) and that run's own lines were not kept: they are in "
                              "`git show 879c475:results/restarts.md`")
        rows.append(row)
    return rows


FAMILIES = {"table2": (table2, "table2_runs.jsonl"), "stages": (stages, "stages_runs.jsonl"),
            "recovery": (recovery, "recovery_runs.jsonl"), "restarts": (restarts, "restarts_runs.jsonl"),
            "restarts_timing": (restarts_timing, "restarts_timing.jsonl")}


def main(argv=None) -> int:
    from spffo_jax.reporting import store

    names = list(sys.argv[1:] if argv is None else argv) or list(FAMILIES)
    for name in names:
        make, file = FAMILIES[name]
        rows = make()
        path = RESULTS / file
        path.unlink(missing_ok=True)
        for row in rows:
            store.add(path, row)
        print(f"{name}: {len(rows)} rows -> {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
