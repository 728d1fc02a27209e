"""Option recovery of the default SPFFO fit on generated non-Markov problems: results/recovery.md.

    .venv/bin/python experiments/bench_recovery.py --out results                # the CPU grid
    .venv/bin/python experiments/bench_recovery.py --out results --grid full    # K x N x T x 5 (a GPU job)

Three families of problems (spffo_jax/data/synthetic.py), each with a known hidden mode:
  switching_linear  a first-order point steering to one of K goals (the state is its position)
  point_mass        a second-order point mass (position and velocity observed) steering by
                    acceleration to one of K goals: the state partly gives the goal away
  hidden_stage      a command in the action that depends on a hidden stage only, the state
                    being independent of it: no Markov policy can infer it
on a grid of K (modes = options), N (demos), T (horizon), several instance seeds per cell.

For each instance: the **oracle** decodes the held-out demos with the generator's own action
model and a Markov approximation of the schedule (stay with probability 1 - 1/mean duration);
an instance is *identifiable* when the oracle recovers the mode at >= 0.95. Then the default
fit (`spffo.Config(num_options=K)`, every other field at its default: restarts included)
is scored on the held-out demos: recovery accuracy (options matched to modes), NMI, held-out
log-likelihood, wall time. Goal: >= 0.9 recovery on >= 90% of identifiable instances.

Every finished instance is a row of the run store OUT/recovery_runs.jsonl (its fit's settings,
machine, commit and date), so a killed run resumes where it stopped; the table is rewritten
from the rows of the default fit (SPEC) each time, every other fit listed apart, and
OUT/recovery.png draws each instance's recovery beside its labelled model's, at the end.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np

import jax

from spffo_jax import inference, spffo
from spffo_jax.data import synthetic
from spffo_jax.evaluation import summary
from spffo_jax.evaluation.metrics import option_recovery
from spffo_jax.pipeline import methods
from spffo_jax.reporting import render, store
from spffo_jax.spffo import warm_start

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:  # `python experiments/bench_recovery.py` puts experiments/ there, not the root
    sys.path.insert(0, str(REPO_ROOT))
from experiments import recovery_figure  # noqa: E402
from experiments.recovery_schedule import SHARING, deadline_queue, shard_of  # noqa: E402

GRIDS = {
    # What the 2-core CPU runs in a few hours: every K, the smaller N x T.
    "cpu": dict(K=(2, 3, 5), N=(16, 64), T=(100,), instances=5),
    "full": dict(K=(2, 3, 5), N=(16, 64, 256), T=(100, 1000), instances=5),
    "smoke": dict(K=(2,), N=(16,), T=(50,), instances=1),
}
FAMILIES = tuple(synthetic.GENERATORS)
IDENTIFIABLE = 0.95


def instance(family: str, k: int, n: int, t: int, seed: int):
    """The demos of one instance: durations scale with T so that a trajectory sees a few switches."""
    dur = dict(min_duration=max(5, t // 10), max_duration=max(10, t // 4))
    return synthetic.GENERATORS[family](num_trajectories=n, horizon=t, num_modes=k, seed=1000 * seed + 7, **dur)


def oracle_schedule(ds) -> tuple[np.ndarray, np.ndarray]:
    """(log_init [K], log_trans [K, K]), float32: the generator's schedule as a Markov chain, a
    uniform first mode and a stay of 1 - 1/mean duration, the rest spread over the other modes."""
    prm = ds.meta["params"]
    k = prm["num_modes"]
    stay = 1.0 - 2.0 / (prm["min_duration"] + prm["max_duration"])
    trans = np.full((k, k), (1.0 - stay) / max(k - 1, 1))
    np.fill_diagonal(trans, stay if k > 1 else 1.0)
    return np.full(k, -np.log(k), np.float32), np.log(trans).astype(np.float32)


def oracle_recovery(ds, test_idx) -> float:
    test = ds.subset(test_idx)
    log_emit = synthetic.oracle_log_emit(test)
    log_init, log_trans = oracle_schedule(ds)
    log_trans = np.broadcast_to(log_trans, (test.horizon,) + log_trans.shape)
    path = jax.vmap(inference.viterbi, in_axes=(None, None, 0, 0))(
        log_init, log_trans, log_emit.astype(np.float32), test.mask)
    return option_recovery(np.asarray(path), test.mode, test.mask)["accuracy"]


def labelled_fit(ds, k: int, max_epochs=None):
    """The SPFFO model fitted on the true mode throughout (no EM, one initialisation)."""
    cfg = spffo.Config(num_options=k, restarts=1, init="random", label_warmup_steps=spffo.LABELS_THROUGHOUT,
                       **({} if max_epochs is None else {"max_epochs": max_epochs}))
    return spffo.fit(ds, cfg, seeds=[0], progress=False, init_labels=np.where(ds.mask, ds.mode, 0).astype(np.int32))


def labelled_recovery(ds, k: int, max_epochs=None) -> float:
    """Held-out recovery of `labelled_fit`: what the model itself can do given the answer, with
    these few demos."""
    return summary.option_scores(methods.get("spffo"), labelled_fit(ds, k, max_epochs), ds)[0]["accuracy"]


def spec_fit(**fields) -> spffo.Config:
    """The default Config with the spec's settings (the split its stored rows were made with),
    `fields` on top: the fit the table shows."""
    return spffo.Config(**{**SPEC["settings"], **fields})


def fit_config(k: int, restarts=None, max_epochs=None, init=None, fields=None) -> spffo.Config:
    """The fit of an instance: the spec's fit with K options, the CLI's overrides on top (`fields`:
    --config's Config fields, then --restarts, --max-epochs and --init)."""
    given = {"restarts": restarts, "max_epochs": max_epochs, "init": init}
    return spec_fit(**{**(fields or {}), "num_options": k, **{f: v for f, v in given.items() if v is not None}})


def fit_settings(cfg) -> dict:
    """What a row's fit was, as the run store keys it: every Config field and linear_hmm's number
    of k-means starts (a constant of the code that changes what the default start is)."""
    return {**cfg.to_json(), "linear_hmm_inits": warm_start.LINEAR_HMM_INITS}


def store_row(family: str, n: int, t: int, seed: int, settings: dict, values: dict, prov: dict, extra=None) -> dict:
    """The run store's row of one instance: its grid point (N, T; K is num_options) and fit in the
    settings, the instance seed, one value of each measurement."""
    return {"method": "spffo", "task": family, "settings": {**settings, "N": n, "T": t}, "data": {}, "episodes": None,
            "seeds": [seed], "values": {name: [v] for name, v in values.items()}, "commit": prov["commit"],
            "device": prov["device"], "date": prov["date"], "run": "experiments/bench_recovery.py",
            "provenance": "measured", "extra": extra or {}}


def flat(row: dict) -> dict:
    """A row as the tables, the figure and the schedule read it: one instance's grid point, fit and
    measurements at the top level."""
    s = row["settings"]
    return {"family": row["task"], "K": s["num_options"], "N": s["N"], "T": s["T"], "instance": row["seeds"][0],
            "restarts": s["restarts"], "init": s["init"], "warmup": s["label_warmup_steps"],
            **{name: v[0] for name, v in row["values"].items()}, "device": row["device"], "commit": row["commit"],
            **row.get("extra", {})}


def fit_key(settings: dict) -> str:
    """The fit settings of a row, without its grid point: what `done` and the schedule compare."""
    return json.dumps(store.canonical({k: v for k, v in settings.items() if k not in ("num_options", "N", "T")}))


def run_instance(family, k, n, t, seed, restarts=None, max_epochs=None, init=None, fields=None) -> dict:
    ds = instance(family, k, n, t, seed)
    cfg = fit_config(k, restarts, max_epochs, init, fields)
    t0 = time.time()
    result = spffo.fit(ds, cfg, seeds=[0], progress=False)
    wall = time.time() - t0
    rec = summary.option_scores(methods.get("spffo"), result, ds)[0]
    values = {"labelled": labelled_recovery(ds, k, max_epochs), "oracle": oracle_recovery(ds, result.report_indices),
              "recovery": rec["accuracy"], "nmi": rec["nmi"], "heldout_ll": float(result.heldout_ll[0]),
              "test_ll": float(result.test_ll[0]),
              "epochs": int(result.epochs_run), "chosen_restart": int(result.chosen_restart[0]),
              "restart_heldout": [float(x) for x in result.restart_scores[0]], "wall_s": wall}
    return store_row(family, n, t, seed, fit_settings(cfg), values, summary.provenance())


#: The table of recovery.md (store.py's spec): the default fit with K options on every instance of
#: the full grid; rows of any other fit, or of other grid points, are listed apart.
SPEC = {"title": "recovery.md", "settings": dict(store.LEGACY_SPLIT), "seeds": list(range(GRIDS["full"]["instances"])), "episodes": None,
        "rows": [{"row": f, "method": "spffo", "task": f} for f in FAMILIES],
        "columns": [{"column": f"K={k} N={n} T={t}", "task": None, "settings": {"num_options": k, "N": n, "T": t}}
                    for k, n, t in itertools.product(GRIDS["full"]["K"], GRIDS["full"]["N"], GRIDS["full"]["T"])]}


def table_cells() -> list:
    return store.cells(SPEC, lambda method, task: fit_settings(spffo.Config()))


def cell_key(r: dict) -> tuple:
    """The grid cell of a row: the tables group by it."""
    return r["family"], r["K"], r["N"], r["T"]


def table(rows: list[dict]) -> list[str]:
    lines = ["| family | K | N | T | instances | identifiable | recovery mean | recovery min | >= 0.9 (identifiable) "
             "| oracle mean | labelled mean | >= 0.9 (labelled >= 0.9) | wall s (mean) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for key, group in itertools.groupby(sorted(rows, key=cell_key), key=cell_key):
        g = list(group)
        ok = [r for r in g if r["oracle"] >= IDENTIFIABLE]
        rec = np.array([r["recovery"] for r in g])
        good = sum(r["recovery"] >= 0.9 for r in ok)
        lab = [r["labelled"] for r in g if "labelled" in r]
        fit_ok = [r for r in g if r.get("labelled", 0.0) >= 0.9]
        lines.append(f"| {key[0]} | {key[1]} | {key[2]} | {key[3]} | {len(g)} | {len(ok)} | {rec.mean():.3f} | "
                     f"{rec.min():.3f} | {good}/{len(ok)} | {np.mean([r['oracle'] for r in g]):.3f} | "
                     f"{f'{np.mean(lab):.3f}' if lab else '-'} | "
                     f"{sum(r['recovery'] >= 0.9 for r in fit_ok)}/{len(fit_ok)} | "
                     f"{np.mean([r['wall_s'] for r in g]):.0f} |")
    return lines


def others(rows: list[dict]) -> list[str]:
    """One line per other fit among the store's rows no cell uses (store rows): how it differs
    from the default fit, its instances and commits, and its count against the goal."""
    default = fit_settings(spec_fit())
    lines = []
    for key in sorted({fit_key(r["settings"]) for r in rows}):
        g = [r for r in rows if fit_key(r["settings"]) == key]
        fl = [flat(r) for r in g]
        ok = [r for r in fl if r["oracle"] >= IDENTIFIABLE]
        filled = store.fill(g[0]["settings"], default)  # what the row omits: the value it ran at
        diff = store.differences({k: v for k, v in filled.items() if k not in ("num_options", "N", "T")}, default)
        lines.append(f"- {render.describe(diff)}: {len(g)} instances ({render.provenance(g)}), "
                     f">= 0.9 on {sum(r['recovery'] >= 0.9 for r in ok)}/{len(ok)} identifiable")
    return lines


def starts(cfg) -> str:
    """Where the fit's restarts start, in words."""
    if cfg.init == "auto":
        return f"restart r from the r-th of {', '.join(warm_start.AUTO_STARTS)} (linear_hmm with " \
               f"{warm_start.LINEAR_HMM_INITS} k-means starts), the validation score choosing"
    return f"init {cfg.init} for restart 0 (with {warm_start.LINEAR_HMM_INITS} k-means starts) and random for the others"


def write(rows: list[dict], path: Path, note: str = "", earlier: list[dict] = ()) -> None:
    """recovery.md from the instances of the table (flat rows) and the store rows no cell uses."""
    ok = [r for r in rows if r["oracle"] >= IDENTIFIABLE]
    good = sum(r["recovery"] >= 0.9 for r in ok)
    frac = good / len(ok) if ok else float("nan")
    fit_ok = [r for r in rows if r.get("labelled", 0.0) >= 0.9]
    fit_good = sum(r["recovery"] >= 0.9 for r in fit_ok)
    default = spec_fit()
    split = ", ".join(f"{k} {v}" for k, v in store.differences(fit_settings(default), fit_settings(spffo.Config())).items())
    md = ["# Option recovery of the default SPFFO fit (`make bench-recovery`)", "",
          "| row | method | settings that differ from the method's defaults |", "|---|---|---|",
          f"| every (family, K, N, T) | SPFFO | num_options K (the generator's modes){', ' + split if split else ''} |", "",
          f"Every cell needs instances {render.span(SPEC['seeds'])} (the instance seed; N demos of T steps); "
          f"every other setting is the default: {default.restarts} restarts per seed, {starts(default)}, label "
          f"warm-up {default.label_warmup_steps} steps, at most {default.max_epochs} epochs.", "",
          f"Written by `experiments/bench_recovery.py` from the rows of `recovery_runs.jsonl` of these settings "
          f"({len(rows)} instances; device {', '.join(sorted({r['device'] for r in rows}))}; commit "
          f"{', '.join(sorted({str(r['commit']) for r in rows}))}). "
          "Recovery: accuracy of the Viterbi options on the held-out demos after matching options to modes "
          "(with test_fraction 0, the split every stored row was made with, the validation demos, which also "
          "chose the epoch and restart). "
          f"Identifiable: the generator's own model recovers the mode at >= {IDENTIFIABLE} (oracle column). "
          "Labelled: the SPFFO model fitted on the true mode throughout (no EM), decoded the same way: what the "
          "network model can do with the answer given and this few demos; where it is below 0.9 the goal "
          "is out of reach for any initialisation.", "",
          f"**Goal: >= 0.9 recovery on >= 90% of identifiable instances. Measured: {good}/{len(ok)} "
          f"({100 * frac:.0f}%); on the instances whose labelled model reaches 0.9: {fit_good}/{len(fit_ok)} "
          f"({100 * fit_good / max(len(fit_ok), 1):.0f}%).**", "", *table(rows), ""]
    if note:
        md += [note, ""]
    if earlier:
        md += ["Other fits in `recovery_runs.jsonl` (not in the table above), by how they differ from the default:", "",
               *others(earlier), ""]
    path.write_text("\n".join(md))


def warm_start_labels(grid: dict, families, path: Path) -> None:
    """How close each warm start's labels alone (no network, all demos) come to the mode, on
    every instance of `grid`: OUT/recovery_labels.md. Seconds per instance on the CPU."""
    starts = {"residual_clusters": warm_start.residual_clusters, "window_clusters": warm_start.window_clusters,
              "linear_hmm": warm_start.linear_hmm, "decision_points": warm_start.decision_points}
    rows = []
    for s in range(grid["instances"]):
        for f, k, n, t in itertools.product(families, grid["K"], grid["N"], grid["T"]):
            ds = instance(f, k, n, t, s)
            row = {"family": f, "K": k, "N": n, "T": t, "instance": s}
            for name, fn in starts.items():
                t0 = time.time()
                row[name] = option_recovery(fn(ds, k, 0), ds.mode, ds.mask)["accuracy"]
                row[f"{name}_s"] = time.time() - t0
            rows.append(row)
    prov = summary.provenance()
    md = ["# Warm-start labels alone (`bench_recovery.py --labels`)", "",
          f"Accuracy of each `warm_start` labelling against the mode on all demos of every instance "
          f"({len(rows)}), before any network; device {prov['device']}, commit {prov['commit']}, {prov['date'][:10]}. "
          "`linear_hmm` (the default `Config.init`) is EM of a switching linear regression started from both "
          "kinds of clusters. `decision_points` labels each step with its demo's next choice where demos act "
          "differently from the same state (the start for a rare choice carried over many steps; not a default).", "",
          "| family | K | N | T | instances | " + " | ".join(f"{n} mean (min)" for n in starts) + " | linear_hmm s |",
          "|---|---|---|---|---|" + "---|" * (len(starts) + 1)]
    for key, group in itertools.groupby(sorted(rows, key=cell_key), key=cell_key):
        g = list(group)
        md.append(f"| {' | '.join(map(str, key))} | {len(g)} | " + " | ".join(
            f"{np.mean([r[n] for r in g]):.3f} ({np.min([r[n] for r in g]):.2f})" for n in starts)
            + f" | {np.mean([r['linear_hmm_s'] for r in g]):.1f} |")
    path.write_text("\n".join(md) + "\n")
    (path.parent / "recovery_labels.jsonl").write_text("".join(json.dumps({**r, **{"commit": prov["commit"],
                                                        "device": prov["device"]}}) + "\n" for r in rows))


@store.one_line_errors
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results")
    p.add_argument("--grid", choices=sorted(GRIDS), default="cpu")
    p.add_argument("--families", nargs="+", choices=FAMILIES, default=list(FAMILIES))
    p.add_argument("--restarts", type=int, default=None, help="override Config.restarts (default: the default)")
    p.add_argument("--max-epochs", type=int, default=None, help="override Config.max_epochs (default: the default)")
    p.add_argument("--init", choices=warm_start.INITS, default=None,
                   help="override Config.init (default: the default); the table shows one init's rows")
    p.add_argument("--config", default="{}", metavar="JSON",
                   help="Config fields on top of the default fit, e.g. '{\"init\": \"auto\", \"min_std\": 0.3}' "
                        "(a candidate default): its rows are another fit, counted against the goal apart from the table")
    p.add_argument("--runs-file", default=None, help="default OUT/recovery_runs.jsonl")
    p.add_argument("--shard", default="0/1", metavar="I/N",
                   help="run every N-th instance from the I-th: N processes share a machine (and one runs file)")
    p.add_argument("--deadline", type=float, default=None, metavar="SECONDS",
                   help="start no instance not expected to end SECONDS after this process started (each "
                        "cell's cost estimated from this device's rows), longest first, each claimed in --claims: "
                        "the processes of one device call share the instances left instead of a fixed split")
    p.add_argument("--claims", default=None, help="with --deadline and shards: a directory new to this call")
    p.add_argument("--table-only", action="store_true", help="rewrite recovery.md from the runs file, fit nothing")
    p.add_argument("--labels", action="store_true",
                   help="only score the warm starts' labels against the mode (no network): OUT/recovery_labels.md")
    opts = p.parse_args(argv)
    try:
        shard, num_shards = (int(x) for x in opts.shard.split("/"))
        assert 0 <= shard < num_shards
    except (ValueError, AssertionError):
        p.error(f"--shard must be I/N with 0 <= I < N; got {opts.shard!r}")
    fields = _config_fields(p, opts.config)
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    if opts.labels:
        warm_start_labels(GRIDS[opts.grid], opts.families, out / "recovery_labels.md")
        return 0
    runs_file = Path(opts.runs_file or out / "recovery_runs.jsonl")
    rows = store.read(runs_file)
    done = {(*cell_key(flat(r)), r["seeds"][0], fit_key(r["settings"])) for r in rows}
    grid = GRIDS[opts.grid]
    # Instance seeds outermost: a run cut short has covered every cell a few times, not some cells fully.
    todo = [(f, k, n, t, s) for s in range(grid["instances"]) for f in opts.families for k in grid["K"]
            for n in grid["N"] for t in grid["T"]]
    config = (fit_key(fit_settings(fit_config(2, opts.restarts, opts.max_epochs, opts.init, fields))),)  # K: the cell's
    t0 = time.time()
    if opts.table_only:
        queue = []
    elif opts.deadline is None:
        queue = shard_of(todo, done, config, shard, num_shards)
    else:
        queue = deadline_queue(todo, done, config, [flat(r) for r in rows], opts, num_shards, t0)
    for i, (f, k, n, t, s) in queue:
        start = time.time()
        row = run_instance(f, k, n, t, s, opts.restarts, opts.max_epochs, opts.init, fields)
        # The whole instance (generation, labelled fit, oracle, compiles) and how many processes
        # shared the machine, and how (experiments/gpu_recovery.sh): what a later call's estimate
        # needs, which wall_s (the fit) is not.
        row["values"]["elapsed_s"] = [time.time() - start]
        row["extra"].update(processes=num_shards, sharing=SHARING)
        rows.append(store.add(runs_file, row))
        r = flat(row)
        print(f"[{i}/{len(todo)}, {time.time() - t0:.0f} s] {f} K={k} N={n} T={t} #{s}: recovery {r['recovery']:.3f} "
              f"(oracle {r['oracle']:.3f}), {r['epochs']} epochs, {r['wall_s']:.0f} s", flush=True)
        if num_shards == 1:  # shards share the runs file but not their rows: the last table is written apart
            report(rows, out)
    report(store.read(runs_file) if num_shards > 1 else rows, out)
    return 0


def _config_fields(p: argparse.ArgumentParser, text: str) -> dict:
    """--config's fields, checked by building the fit they make (K = 2): a bad name or value is an
    error before any instance runs."""
    try:
        fields = json.loads(text)
        if not isinstance(fields, dict):
            raise ValueError(f"need a JSON object of Config fields, got {type(fields).__name__}")
        grid = {"num_options", "N", "T"} & set(fields)
        if grid:
            raise ValueError(f"{', '.join(sorted(grid))}: set by the grid, not by --config")
        fit_config(2, fields=fields)
    except (ValueError, TypeError) as e:
        p.error(f"--config {text!r}: {e}")
    return fields


def report(rows: list[dict], out: Path) -> None:
    """recovery.md and recovery.png from the store's rows: the table's cells (SPEC: the default
    fit on the full grid), then every other fit apart; the table never mixes two."""
    sel = store.select_all(rows, table_cells())
    mine = [flat(r) for s in sel.values() for r in s.members.values()]
    write(mine, out / "recovery.md", earlier=store.unmatched(rows, sel.values()))
    if mine:
        recovery_figure.figure(mine, out / "recovery.png", FAMILIES, IDENTIFIABLE, cell_key)


if __name__ == "__main__":
    sys.exit(main())
