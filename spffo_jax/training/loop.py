"""The one host loop every learner runs: step -> epoch -> chunk, compiled once, for many members.

A learner is four pure functions (`Learner`):

    init(key) -> state                          one member's train state (any pytree)
    step(state, batch, key) -> (state, metrics) one update on a batch of trajectories
    score(state) -> scalar                      selection score on the validation split (higher is
                                                better): the log-likelihood per valid step, or
                                                what a method ranks fits by (spffo.heldout_score)
    params(state) -> pytree                     what is kept, selected and returned (the policy's parameters)

`run` trains every member at once: the members are the seeds times `restarts` independent
initialisations, one leading vmap axis of the whole train state, so S seeds x R restarts
are one compiled program. An epoch is one pass over the training trajectories in shuffled
batches (`batch_size`; remainder dropped, so every step has a full batch) under `lax.scan`;
a learner without data (an online one) takes one step per epoch with `batch=None`. A chunk
is `eval_every` epochs, also under `lax.scan`. Every step gets its own PRNG key.

Between chunks the host only: scores every member on the validation split, keeps each member's
best parameters (early stopping after `patience` epochs without improvement, once every
member is stale), writes `metrics.jsonl` (one row per epoch and member), orbax checkpoints
(`resume=True` continues from the last one and reaches the same parameters as an
uninterrupted run, also with a larger budget: chunks end on multiples of `eval_every`
counted from epoch 0, and a budget's end off that grid is scored for that run's result
only), shows progress, and calls `evaluate` (e.g. env rollouts). At the end,
each seed keeps the restart with the best score: EM has bad local optima, and the held-out
likelihood ranks them (results/recovery.md). The score is `selection_score` in metrics.jsonl
and the result; a fit's test split, which it never sees, is for reporting (training/split.py).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
import warnings
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from spffo_jax.training import checkpoint, history as history_lib


class Learner(NamedTuple):
    init: Callable[..., Any]  # init(key) or, with run(init_inputs=... and/or restart_inputs=...), init(key, input)
    step: Callable[[Any, Any, jax.Array], tuple[Any, dict]]
    score: Callable[[Any], jax.Array]
    params: Callable[[Any], Any] = lambda state: state


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """How long and how a learner trains; every method's Config has these fields (`of`)."""

    max_epochs: int = 3000  # Table 3
    eval_every: int = 10  # epochs per compiled chunk; validation scoring and early stopping between chunks
    patience: int | None = 300  # epochs without a validation improvement; None never stops early
    batch_size: int | None = 64  # trajectories per step (Table 3); None: the step sees no data batch
    restarts: int = 1  # independent initialisations per seed; the best-scored one is kept
    select_best: bool = True  # return each member's best-scored parameters (False: the final ones)
    checkpoint_every: int | None = None  # epochs between checkpoints (default: every chunk)

    def __post_init__(self):
        checks = {"max_epochs": self.max_epochs >= 1, "eval_every": self.eval_every >= 1,
                  "patience": self.patience is None or self.patience >= 1,
                  "batch_size": self.batch_size is None or self.batch_size >= 1, "restarts": self.restarts >= 1,
                  "checkpoint_every": self.checkpoint_every is None or self.checkpoint_every >= 1}
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"LoopConfig: invalid {', '.join(f'{b}={getattr(self, b)!r}' for b in bad)}")

    @classmethod
    def of(cls, cfg, **overrides) -> "LoopConfig":
        """The loop fields of a method's Config (those it has), then `overrides`."""
        names = {f.name for f in dataclasses.fields(cls)}
        values = {n: getattr(cfg, n) for n in names if hasattr(cfg, n)}
        return cls(**{**values, **overrides})


class LoopResult(NamedTuple):
    """What a run returns. Arrays over members have shape [S * R] in seed-major order
    (member m is seed m // R, restart m % R); `params` etc. are per seed, the chosen restart."""

    seeds: tuple[int, ...]
    params: Any  # [S, ...] the chosen restart's best (or final) parameters
    best_score: np.ndarray  # [S] the chosen restart's best selection score
    best_epoch: np.ndarray  # [S]
    chosen_restart: np.ndarray  # [S]
    restart_scores: np.ndarray  # [S, R] best selection score of every restart
    history: dict  # name -> float [epochs, S * R]; selection_score is NaN between chunk ends
    epochs_run: int
    resumed_from: int
    wall_time_s: float
    compile_time_s: float  # the first chunk's wall time beyond a later chunk's (0 on a resume)
    devices: int  # devices the member axis was sharded over


def check_seeds(seeds: Sequence[int]) -> tuple[int, ...]:
    """The seeds as ints; ValueError unless there is at least one and they are distinct (each
    seed is one member's PRNG key: a repeated seed would train the same member twice)."""
    seeds = tuple(int(s) for s in seeds)
    if not seeds or len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct and at least one, got {seeds}")
    return seeds


def member_keys(seeds: Sequence[int], restarts: int) -> jax.Array:
    """[S * R] keys: restart 0 of seed s is PRNGKey(s) (a run without restarts is unchanged by
    them), restart r > 0 is fold_in(PRNGKey(s), r)."""
    keys = []
    for s in seeds:
        base = jax.random.PRNGKey(s)
        keys += [base if r == 0 else jax.random.fold_in(base, r) for r in range(restarts)]
    return jnp.stack(keys)


def member_mesh(num_members: int, devices: Sequence[Any] | None = None) -> Mesh | None:
    """A 1-D mesh ('member',) over `devices` (default all), or None where sharding does not apply.

    With the default devices and a member count that does not divide over them, the run stays
    on one device and says so (a warning): it is correct, only slower than it could be.
    """
    chosen = list(jax.devices() if devices is None else devices)
    if len(chosen) < 2:
        return None
    if num_members % len(chosen):
        if devices is not None:
            raise ValueError(f"{num_members} members (seeds x restarts) cannot be split evenly over "
                             f"{len(chosen)} devices")
        warnings.warn(f"{num_members} members (seeds x restarts) do not divide over {len(chosen)} devices: "
                      "running on one device", stacklevel=3)
        return None
    return Mesh(np.array(chosen), ("member",))


def shard_members(tree, mesh: Mesh):
    """Every array with a leading member axis split along it over `mesh`; scalars replicated."""
    def put(x):
        spec = PartitionSpec("member") if getattr(x, "ndim", 0) >= 1 else PartitionSpec()
        return jax.device_put(x, NamedSharding(mesh, spec))

    return jax.tree.map(put, tree)


def make_chunk(learner: Learner, num_trajectories: int | None, batch_size: int | None, num_epochs: int):
    """`chunk(carry, data) -> (carry, metrics[num_epochs])` for one member, carry = (state, rng):
    epochs of shuffled batches under scan. Un-jitted and un-vmapped (`run` does both)."""
    if num_trajectories is None or batch_size is None:
        num_batches, size = 1, None
    else:
        size = min(batch_size, num_trajectories)
        num_batches = num_trajectories // size

    def epoch(carry, data):
        state, rng = carry
        rng, perm_key, step_key = jax.random.split(rng, 3)
        step_keys = jax.random.split(step_key, num_batches)
        if size is None:
            state, metrics = learner.step(state, None, step_keys[0])
            return (state, rng), metrics
        perm = jax.random.permutation(perm_key, num_trajectories)[: num_batches * size]
        batches = jax.tree.map(lambda x: x[perm].reshape((num_batches, size) + x.shape[1:]), data)
        state, metrics = jax.lax.scan(lambda s, bk: learner.step(s, *bk), state, (batches, step_keys))
        return (state, rng), jax.tree.map(lambda m: jnp.mean(m, axis=0), metrics)

    def chunk(carry, data):
        return jax.lax.scan(lambda c, _: epoch(c, data), carry, None, length=num_epochs)

    return chunk


def _where_members(mask, new, old):
    return jax.tree.map(lambda n, o: jnp.where(mask.reshape((-1,) + (1,) * (n.ndim - 1)), n, o), new, old)


def _num_trajectories(data) -> int | None:
    leaves = jax.tree.leaves(data)
    return None if not leaves else int(leaves[0].shape[0])


def run(learner: Learner, data, cfg: LoopConfig, seeds: Sequence[int], *, out_dir: str | os.PathLike | None = None,
        resume: bool = False, progress: bool = True, desc: str = "fit",
        evaluate: Callable[[int, Any], dict] | None = None, evaluate_every: int | None = None,
        callback: Callable[[int, dict], None] | None = None, devices: Sequence[Any] | None = None,
        log: Callable[[str], None] | None = None, init_inputs=None, restart_inputs=None,
        show: Sequence[str] = ("loss",)) -> LoopResult:
    """Train every seed x restart of `learner` on `data` (a pytree whose leaves lead with the
    trajectory axis, or None for an online learner).

    `evaluate(epoch, params [S, ...])` runs every `evaluate_every` epochs (default every chunk)
    and after the last chunk, on each seed's leading restart; it returns floats for the
    progress bar. `callback(epoch, summary)` runs after every chunk, `summary` holding every
    scalar metric of the chunk's last epoch averaged over members, `selection_score` and the last
    evaluation; the bar shows the `show` metrics of it. With `out_dir`: metrics.jsonl and
    checkpoints/; `resume=True` continues from the last checkpoint there. `init_inputs`: a
    pytree with a leading [S] axis, seed s's entry given to init of each of its restarts
    (e.g. a pretrained policy per seed). `restart_inputs`: a pytree with a leading [R] axis,
    restart r's entry given to init of restart r of every seed (e.g. which restart starts from
    a warm start). Given both, init gets the pair (seed's entry, restart's entry).
    """
    seeds = check_seeds(seeds)
    num_seeds, restarts = len(seeds), cfg.restarts
    num_members = num_seeds * restarts
    say = log or (print if progress else (lambda _msg: None))
    keys = member_keys(seeds, restarts)
    init_keys, rngs = jax.vmap(lambda k: tuple(jax.random.split(k)))(keys)
    if init_inputs is None and restart_inputs is None:
        states = jax.jit(jax.vmap(learner.init))(init_keys)
    else:
        per_seed = per_restart = None
        if init_inputs is not None:  # members are seed-major: seed s's restarts are consecutive
            per_seed = jax.tree.map(lambda x: jnp.repeat(jnp.asarray(x), restarts, axis=0), init_inputs)
        if restart_inputs is not None:
            sizes = {np.shape(x)[0] for x in jax.tree.leaves(restart_inputs)}
            if sizes != {restarts}:
                raise ValueError(f"run: restart_inputs need a leading axis of {restarts} (the restarts), got {sizes}")
            per_restart = jax.tree.map(lambda x: jnp.tile(jnp.asarray(x), (num_seeds,) + (1,) * (np.ndim(x) - 1)),
                                       restart_inputs)
        both = per_seed is not None and per_restart is not None
        per_member = (per_seed, per_restart) if both else per_seed if per_restart is None else per_restart
        states = jax.jit(jax.vmap(learner.init))(init_keys, per_member)
    loop = {"state": states, "rng": rngs, "best_params": jax.vmap(learner.params)(states),
            "best_ll": jnp.full((num_members,), -jnp.inf), "best_epoch": jnp.zeros((num_members,), jnp.int32),
            "stale": jnp.zeros((num_members,), jnp.int32), "epoch": jnp.zeros((), jnp.int32)}
    mesh = member_mesh(num_members, devices)
    if mesh is not None:
        loop = shard_members(loop, mesh)
        data = jax.device_put(data, NamedSharding(mesh, PartitionSpec())) if data is not None else None
    ckpt = None
    if out_dir is not None:
        os.makedirs(out_dir, exist_ok=True)
        ckpt = checkpoint.Checkpointer(os.path.join(out_dir, "checkpoints"))
        if ckpt.latest() is not None:
            if not resume:
                raise FileExistsError(f"{out_dir} already holds checkpoints: pass resume=True (--resume) or a new directory")
            loop = ckpt.restore(loop)
    start_epoch = int(loop["epoch"])
    metrics_path = None if out_dir is None else os.path.join(out_dir, "metrics.jsonl")
    history = history_lib.read(metrics_path, start_epoch, seeds, restarts) if metrics_path else {}

    n_traj = _num_trajectories(data)
    chunks: dict[int, Callable] = {}
    score = jax.jit(jax.vmap(learner.score))
    params_of = jax.jit(jax.vmap(learner.params))

    def run_chunk(loop_state, n):
        if n not in chunks:
            chunks[n] = jax.jit(jax.vmap(make_chunk(learner, n_traj, cfg.batch_size, n), in_axes=(0, None)))
        return chunks[n]((loop_state["state"], loop_state["rng"]), data)

    def stopped(lp) -> bool:
        return cfg.patience is not None and bool(jnp.all(lp["stale"] >= cfg.patience))

    checkpoint_every = cfg.checkpoint_every or cfg.eval_every
    bar = _progress(cfg.max_epochs, start_epoch, progress, desc)
    t0, epoch, last_eval, compile_s, chunk_times = time.time(), start_epoch, {}, 0.0, []
    while epoch < cfg.max_epochs and not stopped(loop):
        # Chunks end on multiples of eval_every from epoch 0, wherever the budget ends, so a
        # resume with a larger budget scores where an uninterrupted run of that budget does.
        n = min(cfg.eval_every - epoch % cfg.eval_every, cfg.max_epochs - epoch)
        first = n not in chunks
        if first and progress:
            _status(bar, say, f"{desc}: compiling the train chunk ({n} epochs x {num_members} members)...")
        tc = time.time()
        (state, rng), metrics = run_chunk(loop, n)
        ll = score(state)
        ll.block_until_ready()
        chunk_times.append(time.time() - tc)
        if first and progress:
            _status(bar, say, f"{desc}: compiled and ran the first chunk in {chunk_times[-1]:.1f} s")
        epoch += n
        if epoch % cfg.eval_every == 0:
            loop = _scored(loop, state, rng, ll, epoch, n, params_of)
        else:  # the budget's end off the grid: its score counts for this run's result only (_final)
            loop = {**loop, "state": state, "rng": rng, "epoch": jnp.asarray(epoch, jnp.int32)}
        rows = history_lib.metric_rows(metrics, ll, epoch - n, seeds, restarts)
        history_lib.append(history, rows)
        if metrics_path is not None:
            with open(metrics_path, "a") as f:
                f.writelines(json.dumps(row) + "\n" for row in rows)
        done = epoch >= cfg.max_epochs or stopped(loop)
        if ckpt is not None and (epoch % checkpoint_every == 0 or done):
            ckpt.save(epoch, loop)
        summary = history_lib.summary(rows[-num_members:])
        if evaluate is not None and (done or epoch % (evaluate_every or cfg.eval_every) < n):
            last_eval = evaluate(epoch, leading_params(loop, params_of, num_seeds, restarts))
        summary.update(last_eval)
        if bar is not None:
            bar.update(n)
            bar.set_postfix({k: summary[k] for k in (*show, "selection_score", *last_eval) if k in summary})
        if callback is not None:
            callback(epoch, summary)
    if ckpt is not None:
        ckpt.save(epoch, loop)
        ckpt.close()
    if bar is not None:
        bar.close()
    if len(chunk_times) > 1:
        compile_s = max(chunk_times[0] - float(np.median(chunk_times[1:])), 0.0)
    loop = _final(loop, score, params_of, cfg.eval_every)
    return _result(loop, params_of, seeds, restarts, cfg.select_best, history, epoch, start_epoch,
                   time.time() - t0, compile_s, 1 if mesh is None else len(mesh.devices))


def _scored(loop: dict, state, rng, ll, epoch: int, n: int, params_of) -> dict:
    """The loop state after a chunk of `n` epochs that ended at `epoch` with scores `ll`: each
    member's best parameters, score and epoch kept, its stale epochs counted."""
    improved = ll > loop["best_ll"]
    return {"state": state, "rng": rng, "best_params": _where_members(improved, params_of(state), loop["best_params"]),
            "best_ll": jnp.where(improved, ll, loop["best_ll"]), "best_epoch": jnp.where(improved, epoch, loop["best_epoch"]),
            "stale": jnp.where(improved, 0, loop["stale"] + n), "epoch": jnp.asarray(epoch, jnp.int32)}


def _final(loop: dict, score, params_of, eval_every: int) -> dict:
    """What the run returns: the loop state, with a last epoch off the eval_every grid (a budget
    that is not a multiple of it) scored too. The checkpoint holds the state without that score,
    so a resume with a larger budget keeps the best of the grid epochs only, as an uninterrupted
    run of that budget does; a resume of the same budget scores that epoch again, the same."""
    epoch = int(loop["epoch"])
    if epoch == 0 or epoch % eval_every == 0:
        return loop
    return _scored(loop, loop["state"], loop["rng"], score(loop["state"]), epoch, epoch % eval_every, params_of)


def leading_params(loop: dict, params_of, num_seeds: int, restarts: int):
    """[S, ...] current parameters of each seed's restart with the best selection score so far."""
    current = params_of(loop["state"])
    lead = np.argmax(np.asarray(loop["best_ll"]).reshape(num_seeds, restarts), axis=1)
    idx = np.arange(num_seeds) * restarts + lead
    return jax.tree.map(lambda x: x[idx], current)


def _result(loop, params_of, seeds, restarts, select_best, history, epoch, start_epoch, wall, compile_s, devices):
    num_seeds = len(seeds)
    if select_best:
        params, best_ll, best_epoch = loop["best_params"], np.asarray(loop["best_ll"]), np.asarray(loop["best_epoch"])
    else:  # the final parameters, scored once more
        params = params_of(loop["state"])
        members = num_seeds * restarts
        best_ll = (np.asarray(history["selection_score"][-members:], float) if "selection_score" in history
                   else np.full(members, np.nan))
        best_epoch = np.full(num_seeds * restarts, epoch)
    by_seed = best_ll.reshape(num_seeds, restarts)
    chosen = np.argmax(np.where(np.isnan(by_seed), -np.inf, by_seed), axis=1)
    idx = np.arange(num_seeds) * restarts + chosen
    hist = {k: np.asarray(v, dtype=float).reshape(-1, num_seeds * restarts) for k, v in history.items()}
    return LoopResult(seeds=seeds, params=jax.tree.map(lambda x: x[idx], params), best_score=best_ll[idx],
                      best_epoch=best_epoch[idx], chosen_restart=chosen, restart_scores=by_seed, history=hist,
                      epochs_run=epoch, resumed_from=start_epoch, wall_time_s=wall, compile_time_s=compile_s,
                      devices=devices)


def _progress(total: int, initial: int, enabled: bool, desc: str):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="epoch", dynamic_ncols=True)


def _status(bar, say, message: str) -> None:
    if bar is not None:
        bar.write(message)
    else:
        say(message)
