"""SPFFO: EM over options without terminations, with a Lagrangian M-step (DESIGN.md section 2).

One train step (`make_train_step`) on a batch of trajectories:
  E-step   the network heads give the option chain of each trajectory; forward-backward
           under stop_gradient gives gamma_t(o) = p(o_t | tau) and xi_t(o', o).
  M-step   one Adam step (gradient clipping 1.0) on the Lagrangian
               L(theta, lambda) = -Q(theta) / n + sum_j lambda_j c_j(theta),
               Q = sum_t sum_o gamma_t(o) log pi_L(a_t | s_t, o)
                 + sum_{t>=1} sum_{o',o} xi_t(o', o) log pi_H(o | s_t, o')
                 + sum_o gamma_0(o) log pi_H(o | s_0, start),
           n the number of valid steps in the batch.
  dual     lambda_j <- max(0, lambda_j + eta_j c_j)   (constraints.py).
An epoch is one pass over the training set in shuffled batches, a chunk is `eval_every`
epochs, all under `lax.scan`; seeds are a leading vmap axis of the whole train state, so
fitting many seeds is one compiled program. The host loop (`fit`) only evaluates held-out
likelihood, tracks early stopping, reports progress and writes checkpoints and metrics.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from jaxtyping import Array, Float, Int

from spffo_jax import checkpoint, constraints as cons, inference
from spffo_jax.data import Demonstrations
from spffo_jax.models import ChainPotentials, Normalizer, OptionPolicy, chain_potentials


@dataclasses.dataclass(frozen=True)
class Config:
    """SPFFO settings; the defaults follow the paper's Table 3 where it gives a value."""

    num_options: int = 4
    hidden_sizes: tuple[int, ...] = (64, 64)
    learning_rate: float = 3e-4  # Table 3
    batch_size: int = 64  # Table 3
    max_epochs: int = 3000  # Table 3
    grad_clip: float = 1.0  # Table 3
    patience: int | None = 300  # epochs without a held-out improvement; None never stops early
    seed: int = 0
    eval_every: int = 10  # epochs per compiled chunk; held-out evaluation and early stopping between chunks
    test_fraction: float = 0.2  # held-out trajectories for early stopping and reporting
    split_seed: int = 0  # the split is shared by all training seeds, so they are comparable
    min_usage: float | None = 0.05  # option-usage constraint epsilon; None switches it off
    usage_step_size: float = 5.0  # dual step size of the usage constraint
    stay_bias: float = 2.0  # prior logit of o_t = o_{t-1} in pi_H (models.OptionPolicy)
    # Weight eps / K of every valid step on every pi_L head in the M-step, (1 - eps) gamma on top
    # (expected_log_likelihood). 0 is plain EM. With eps > 0 each head also learns a passable
    # action away from its own option's states, where a closed-loop policy that switches a
    # step early or late asks it to act.
    head_smoothing: float = 0.0
    # Train on the training trajectories cut into pieces of this many steps (Demonstrations.windows),
    # each starting its chain afresh; None trains on whole trajectories. With few long demos (the
    # biped's 20 x 1000 steps) one batch of 64 is the whole training set and an epoch is one Adam
    # step; 100-step pieces make it three steps for the same work. Held-out scores use whole ones.
    train_window: int | None = None
    # E-step by associative scan (True) or sequential scan (False); None picks by backend:
    # parallel on accelerators, where it is ~8x faster (results/bench_inference_gpu.md), and
    # sequential on CPU, where the parallel one's O(K^3) work makes it slower.
    parallel_inference: bool | None = None
    task_constraints: tuple[cons.Constraint, ...] = ()  # e.g. the biped's Table 1 limits

    def __post_init__(self):
        checks = {
            "num_options": self.num_options >= 1,
            "learning_rate": self.learning_rate > 0,
            "batch_size": self.batch_size >= 1,
            "max_epochs": self.max_epochs >= 1,
            "grad_clip": self.grad_clip > 0,
            "eval_every": self.eval_every >= 1,
            "test_fraction": 0.0 < self.test_fraction < 1.0,
            "hidden_sizes": all(h >= 1 for h in self.hidden_sizes),
            "patience": self.patience is None or self.patience >= 1,
            "min_usage": self.min_usage is None or 0.0 <= self.min_usage * self.num_options <= 1.0,
            "head_smoothing": 0.0 <= self.head_smoothing <= 1.0,
            "train_window": self.train_window is None or self.train_window >= 1,
        }
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"Config: invalid {', '.join(f'{b}={getattr(self, b)!r}' for b in bad)}")

    def to_json(self) -> dict:
        out = dataclasses.asdict(self)
        out["task_constraints"] = [c.name for c in self.task_constraints]
        return out


class Batch(NamedTuple):
    """Trajectories as the learner sees them (never the hidden mode), and what constraints precomputed of them."""

    obs: Float[Array, "B T ds"]
    act: Float[Array, "B T da"]
    mask: Array  # [B, T] bool
    features: dict | None = None  # constraint name -> pytree of [B, T, ...] (Constraint.precompute)


class TrainState(NamedTuple):
    params: Any
    opt_state: Any
    duals: cons.DualState
    normalizer: Normalizer
    rng: Array
    step: Int[Array, ""]


# --------------------------------------------------------------------------- model pieces


def make_model(cfg: Config, act_dim: int) -> OptionPolicy:
    return OptionPolicy(cfg.num_options, act_dim, tuple(cfg.hidden_sizes), cfg.stay_bias)


def _optimizer(cfg: Config) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(cfg.grad_clip), optax.adam(cfg.learning_rate))


def constraint_set(cfg: Config) -> tuple[cons.Constraint, ...]:
    usage = () if cfg.min_usage is None else (cons.min_option_usage(cfg.min_usage, cfg.usage_step_size),)
    return usage + tuple(cfg.task_constraints)


def heads(cfg: Config, act_dim: int, params, normalizer: Normalizer, obs: Array):
    """Network heads on raw observations: (log_pi_h[..., K+1, K], mean and log_std [..., K, da])."""
    return make_model(cfg, act_dim).apply(params, normalizer(obs))


def potentials(cfg: Config, params, normalizer: Normalizer, batch: Batch) -> ChainPotentials:
    """The option chain of every trajectory of the batch: fields with a leading batch axis."""
    log_pi_h, mean, log_std = heads(cfg, batch.act.shape[-1], params, normalizer, batch.obs)
    return jax.vmap(chain_potentials)(log_pi_h, mean, log_std, batch.act)


def _smoother(cfg: Config):
    parallel = cfg.parallel_inference if cfg.parallel_inference is not None else jax.default_backend() != "cpu"
    return inference.forward_backward_parallel if parallel else inference.forward_backward


def e_step(cfg: Config, chain: ChainPotentials, mask: Array) -> inference.Posterior:
    """Posteriors over options of a batch, with no gradient to the parameters."""
    chain = jax.tree.map(jax.lax.stop_gradient, chain)
    return jax.vmap(_smoother(cfg))(chain.log_init, chain.log_trans, chain.log_emit, mask)


def expected_log_likelihood(chain: ChainPotentials, post: inference.Posterior,
                            head_smoothing: float = 0.0) -> Float[Array, ""]:
    """Q(theta) summed over the batch, the posteriors held fixed (padding has zero mass).

    head_smoothing eps weighs the pi_L term with (1 - eps) gamma_t(o) + eps / K on valid steps
    (Config.head_smoothing); eps = 0 is EM's Q.
    """
    gamma, xi = jnp.exp(post.log_gamma), jnp.exp(post.log_xi)
    if head_smoothing:
        valid = jnp.sum(gamma, axis=-1, keepdims=True)  # 1 on valid steps, 0 on padding
        gamma_l = (1.0 - head_smoothing) * gamma + head_smoothing * valid / gamma.shape[-1]
    else:
        gamma_l = gamma
    return (
        jnp.sum(gamma_l * chain.log_emit)
        + jnp.sum(xi * chain.log_trans)
        + jnp.sum(gamma[:, 0] * chain.log_init)
    )


def marginal_log_likelihood(cfg: Config, params, normalizer: Normalizer, batch: Batch) -> Float[Array, "B"]:
    """log p(a_{0:L-1} | s) of each trajectory: the quantity EM ascends."""
    chain = potentials(cfg, params, normalizer, batch)
    return jax.vmap(inference.log_likelihood)(chain.log_init, chain.log_trans, chain.log_emit, batch.mask)


def _e_and_constraint_inputs(cfg, params, normalizer, batch):
    """The network heads once, the chain, its posterior, and what the constraints see.

    The posterior that weights Q is held fixed (EM). A constraint on the posterior itself
    (option usage) needs its gradient through forward-backward; then one differentiable pass
    serves both, Q getting its stop-gradient copy, rather than running the E-step twice.
    Returns (chain, fixed posterior, constraint inputs).
    """
    log_pi_h, mean, log_std = heads(cfg, batch.act.shape[-1], params, normalizer, batch.obs)
    chain = jax.vmap(chain_potentials)(log_pi_h, mean, log_std, batch.act)
    if any(c.needs_posterior_grad for c in constraint_set(cfg)):
        live = jax.vmap(_smoother(cfg))(chain.log_init, chain.log_trans, chain.log_emit, batch.mask)
        post = jax.tree.map(jax.lax.stop_gradient, live)
    else:
        post = live = e_step(cfg, chain, batch.mask)
    inputs = cons.ConstraintInputs(batch.obs, batch.act, batch.mask, jnp.exp(live.log_gamma), log_pi_h, mean, log_std,
                                   batch.features)
    return chain, post, inputs


# --------------------------------------------------------------------------- the train step


def init_state(cfg: Config, ds: Demonstrations, key: Array, shape_batch: Batch | None = None) -> TrainState:
    """A fresh train state; `ds` supplies the observation normaliser and the shapes.

    `shape_batch`: a small batch of `ds` with its constraint features, to size the multipliers
    (default: one step of two trajectories, with features precomputed for it).
    """
    normalizer = Normalizer.fit(ds.obs, ds.mask)
    model = make_model(cfg, ds.act_dim)
    init_key, rng = jax.random.split(key)
    params = model.init(init_key, jnp.zeros((1, ds.obs_dim), jnp.float32))
    batch = shape_batch
    if batch is None:
        batch = jax.tree.map(lambda x: x[:, :1], make_batch(ds, np.arange(min(ds.num_trajectories, 2))))
        batch = with_features(batch, constraint_set(cfg))
    inputs = jax.eval_shape(lambda p: _e_and_constraint_inputs(cfg, p, normalizer, batch)[2], params)
    duals = cons.init_duals(constraint_set(cfg), inputs)
    opt_state = _optimizer(cfg).init(params)
    return TrainState(params, opt_state, duals, normalizer, rng, jnp.zeros((), jnp.int32))


def make_batch(ds: Demonstrations, indices, constraints: Sequence[cons.Constraint] = ()) -> Batch:
    """Trajectories `indices` of `ds` as float32 JAX arrays, with the features `constraints` precompute."""
    idx = np.asarray(indices)
    obs, act, mask = (jnp.asarray(x[idx], dtype) for x, dtype in ((ds.obs, jnp.float32), (ds.act, jnp.float32), (ds.mask, bool)))
    return with_features(Batch(obs, act, mask), constraints)


def with_features(batch: Batch, constraints: Sequence[cons.Constraint]) -> Batch:
    """`batch` with `features` set to what `constraints` precompute of it (an empty dict if none does)."""
    features = {c.name: c.precompute(batch.obs, batch.act, batch.mask) for c in constraints if c.precompute is not None}
    return batch._replace(features=features)


def make_train_step(cfg: Config) -> Callable[[TrainState, Batch], tuple[TrainState, dict]]:
    """`train_step(state, batch) -> (state, metrics)`: E-step, M-step update, dual ascent; jitted."""
    return jax.jit(_train_step_fn(cfg))


def _train_step_fn(cfg: Config):
    optimizer = _optimizer(cfg)
    constraint_fns = constraint_set(cfg)

    def loss_fn(params, state: TrainState, batch: Batch):
        missing = [c.name for c in constraint_fns if c.precompute is not None and c.name not in (batch.features or {})]
        if missing:
            raise ValueError(f"constraints {missing} precompute features the batch lacks: build it with "
                             "spffo.make_batch(ds, indices, spffo.constraint_set(cfg))")
        chain, post, inputs = _e_and_constraint_inputs(cfg, params, state.normalizer, batch)
        num_valid = jnp.maximum(jnp.sum(batch.mask), 1)
        q = expected_log_likelihood(chain, post, cfg.head_smoothing) / num_valid
        values = cons.evaluate(constraint_fns, inputs)
        loss = -q + cons.penalty(values, state.duals)
        usage = jnp.sum(jnp.exp(post.log_gamma), axis=(0, 1)) / num_valid
        aux = {"q": q, "log_likelihood": jnp.sum(post.log_likelihood) / num_valid, "usage": usage}
        return loss, (values, aux)

    def train_step(state: TrainState, batch: Batch):
        (loss, (values, aux)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, state, batch)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        duals = cons.dual_ascent(constraint_fns, values, state.duals)
        metrics = dict(aux, loss=loss, grad_norm=optax.tree_utils.tree_norm(grads))
        for c, value, lam, bad in zip(constraint_fns, values, duals.multipliers, cons.violation(constraint_fns, values)):
            metrics[f"constraint/{c.name}"] = value
            metrics[f"multiplier/{c.name}"] = lam
            metrics[f"violation/{c.name}"] = bad
        return state._replace(params=params, opt_state=opt_state, duals=duals, step=state.step + 1), metrics

    return train_step


def _batches_per_epoch(cfg: Config, num_train: int) -> tuple[int, int]:
    batch_size = min(cfg.batch_size, num_train)
    return num_train // batch_size, batch_size


def make_train_chunk(cfg: Config, num_train: int, num_epochs: int):
    """`chunk(state, data) -> (state, metrics[num_epochs])`: epochs of shuffled batches under scan.

    Un-jitted and un-vmapped: `fit` wraps it as jit(vmap(chunk, (0, None))) over seeds.
    Each epoch drops the remainder of a random permutation, so every step has a full batch.
    """
    step = _train_step_fn(cfg)
    num_batches, batch_size = _batches_per_epoch(cfg, num_train)

    def epoch(state: TrainState, data: Batch):
        rng, perm_key = jax.random.split(state.rng)
        perm = jax.random.permutation(perm_key, num_train)[: num_batches * batch_size]
        batches = jax.tree.map(lambda x: x[perm].reshape((num_batches, batch_size) + x.shape[1:]), data)
        state, metrics = jax.lax.scan(step, state._replace(rng=rng), batches)
        return state, jax.tree.map(lambda m: jnp.mean(m, axis=0), metrics)

    def chunk(state: TrainState, data: Batch):
        return jax.lax.scan(lambda s, _: epoch(s, data), state, None, length=num_epochs)

    return chunk


# --------------------------------------------------------------------------- fitting


class FitResult(NamedTuple):
    """A fitted model per seed. Array leaves of `params` carry a leading seed axis [S]."""

    cfg: Config
    seeds: tuple[int, ...]
    params: Any  # the best held-out parameters of each seed
    normalizer: Normalizer
    obs_dim: int
    act_dim: int
    history: dict  # name -> float array [epochs, S] (train metrics per epoch; held-out every eval_every)
    best_epoch: np.ndarray  # [S]
    best_heldout: np.ndarray  # [S] held-out log-likelihood per valid step at best_epoch
    epochs_run: int
    resumed_from: int  # the checkpoint epoch a resumed fit started at (0 for a fresh fit)
    wall_time_s: float
    test_indices: np.ndarray  # trajectories of the dataset held out from training

    def member(self, index: int):
        """The parameters of one seed."""
        return jax.tree.map(lambda x: x[index], self.params)


def _stack(trees):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def seed_mesh(num_seeds: int, devices: Sequence[Any] | None = None) -> Mesh | None:
    """A 1-D mesh ('seed',) over `devices` (default all), or None where sharding does not apply."""
    chosen = list(jax.devices() if devices is None else devices)
    if len(chosen) < 2:
        return None
    if num_seeds % len(chosen):
        if devices is not None:
            raise ValueError(f"{num_seeds} seeds cannot be split evenly over {len(chosen)} devices")
        return None  # the default: fall back to one device rather than fail
    return Mesh(np.array(chosen), ("seed",))


def shard_seeds(tree, mesh: Mesh):
    """Put every array with a leading seed axis on `mesh`, split along that axis; scalars replicated."""
    def put(x):
        spec = PartitionSpec("seed") if getattr(x, "ndim", 0) >= 1 else PartitionSpec()
        return jax.device_put(x, NamedSharding(mesh, spec))

    return jax.tree.map(put, tree)


def _heldout_fn(cfg: Config, test: Batch):
    def per_step(params, normalizer):
        ll = marginal_log_likelihood(cfg, params, normalizer, test)
        return jnp.sum(ll) / jnp.maximum(jnp.sum(test.mask), 1)

    return jax.jit(jax.vmap(per_step, in_axes=(0, None)))


def _is_dict_of_arrays(tree) -> bool:
    if isinstance(tree, dict):
        return all(isinstance(k, str) and _is_dict_of_arrays(v) for k, v in tree.items())
    return isinstance(tree, (np.ndarray, jax.Array))


def _train_batch(pieces: Demonstrations, constraints: Sequence[cons.Constraint], out_dir) -> Batch:
    """make_batch of every piece. With `out_dir`, what the constraints precompute is kept in
    out_dir/features-<digest>.msgpack and read back for the same trajectories and constraints
    (a resume), not computed again: the biped's contact solves take minutes on a CPU. The
    digest covers the batch's arrays and each precompute function's name; features that are
    not nested dicts of arrays are computed every time."""
    pre = [c for c in constraints if c.precompute is not None]
    batch = make_batch(pieces, np.arange(pieces.num_trajectories))
    if not pre or out_dir is None:
        return with_features(batch, constraints)
    digest = hashlib.sha256()
    for x in (batch.obs, batch.act, batch.mask):
        digest.update(np.ascontiguousarray(np.asarray(x)).tobytes())
    for c in pre:
        digest.update(f"{c.name}={getattr(c.precompute, '__module__', '')}.{getattr(c.precompute, '__qualname__', '')};".encode())
    path = os.path.join(out_dir, f"features-{digest.hexdigest()[:16]}.msgpack")
    if os.path.exists(path):
        with open(path, "rb") as f:
            return batch._replace(features=jax.tree.map(jnp.asarray, serialization.msgpack_restore(f.read())))
    batch = with_features(batch, constraints)
    if _is_dict_of_arrays(batch.features):
        os.makedirs(out_dir, exist_ok=True)
        with open(path + ".tmp", "wb") as f:  # then renamed: a kill mid-write leaves no half file
            f.write(serialization.msgpack_serialize(jax.device_get(batch.features)))
        os.replace(path + ".tmp", path)
    return batch


def fit(
    ds: Demonstrations,
    cfg: Config,
    seeds: Sequence[int] | None = None,
    out_dir: str | os.PathLike | None = None,
    resume: bool = False,
    checkpoint_every: int | None = None,
    progress: bool = True,
    callback: Callable[[int, dict], None] | None = None,
    evaluate: Callable[[int, Any], dict] | None = None,
    evaluate_every: int | None = None,
    devices: Sequence[Any] | None = None,
) -> FitResult:
    """Fit SPFFO on `ds` for every seed at once (one compiled program; seeds are a vmap axis).

    With `out_dir`, writes `metrics.jsonl` (one line per seed and epoch), orbax checkpoints
    every `checkpoint_every` epochs (default: every chunk) and what the constraints precompute
    (`features-<digest>.msgpack`, read back on a resume); `resume=True`
    continues from the last checkpoint and reaches the same final parameters as an
    uninterrupted run. `callback(epoch, metrics)` is called on the host after each chunk.
    `evaluate(epoch, params)` (params with the leading seed axis) runs every `evaluate_every`
    epochs (a multiple of eval_every; default every chunk) and after the last chunk; it returns
    a dict of floats shown on the progress bar (e.g. the mean return of a jitted rollout).

    `devices`: the seed axis is sharded over these (default: all of `jax.devices()` when
    there are several and they divide the number of seeds); the data is replicated. The
    result is the same as on one device, up to floating-point reduction order.
    """
    seeds = tuple(int(s) for s in (seeds if seeds is not None else (cfg.seed,)))
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds must be distinct, got {seeds}")
    train_idx, test_idx = ds.split_indices(cfg.test_fraction, cfg.split_seed)
    train_ds = ds.subset(train_idx)
    pieces = train_ds if cfg.train_window is None else train_ds.windows(cfg.train_window)
    train = _train_batch(pieces, constraint_set(cfg), out_dir)
    test = make_batch(ds, test_idx)
    num_seeds = len(seeds)
    shape_batch = jax.tree.map(lambda x: x[:2, :1], train)
    states = _stack([init_state(cfg, train_ds, jax.random.PRNGKey(s), shape_batch) for s in seeds])
    normalizer = jax.tree.map(lambda x: x[0], states.normalizer)
    heldout = _heldout_fn(cfg, test)

    loop = {
        "state": states,
        "best_params": states.params,
        "best_ll": jnp.full((num_seeds,), -jnp.inf),
        "best_epoch": jnp.zeros((num_seeds,), jnp.int32),
        "stale": jnp.zeros((num_seeds,), jnp.int32),
        "epoch": jnp.zeros((), jnp.int32),
    }
    mesh = seed_mesh(num_seeds, devices)
    if mesh is not None:
        loop = shard_seeds(loop, mesh)
        train, test = (jax.device_put(b, NamedSharding(mesh, PartitionSpec())) for b in (train, test))
        heldout = _heldout_fn(cfg, test)
    history: dict[str, list] = {}
    ckpt = None
    if out_dir is not None:
        os.makedirs(out_dir, exist_ok=True)
        ckpt = checkpoint.Checkpointer(os.path.join(out_dir, "checkpoints"))
        if resume and ckpt.latest() is not None:
            loop = ckpt.restore(loop)
        elif not resume and ckpt.latest() is not None:
            raise FileExistsError(f"{out_dir} already holds checkpoints: pass resume=True (--resume) or a new directory")
    start_epoch = int(loop["epoch"])
    metrics_path = None if out_dir is None else os.path.join(out_dir, "metrics.jsonl")
    if metrics_path is not None:
        history = _read_history(metrics_path, start_epoch, seeds)

    chunks = {}

    def run_chunk(state, num_epochs):
        if num_epochs not in chunks:
            chunks[num_epochs] = jax.jit(jax.vmap(make_train_chunk(cfg, pieces.num_trajectories, num_epochs),
                                                  in_axes=(0, None)))
        return chunks[num_epochs](state, train)

    checkpoint_every = checkpoint_every or cfg.eval_every
    last_eval: dict = {}
    bar = _progress(cfg.max_epochs, start_epoch, progress)
    t0 = time.time()
    epoch = start_epoch
    while epoch < cfg.max_epochs:
        if cfg.patience is not None and bool(jnp.all(loop["stale"] >= cfg.patience)):
            break
        n = min(cfg.eval_every, cfg.max_epochs - epoch)
        state, metrics = run_chunk(loop["state"], n)
        ll = heldout(state.params, normalizer)
        improved = ll > loop["best_ll"]
        epoch += n
        loop = {
            "state": state,
            "best_params": jax.tree.map(
                lambda new, old: jnp.where(improved.reshape((-1,) + (1,) * (new.ndim - 1)), new, old),
                state.params,
                loop["best_params"],
            ),
            "best_ll": jnp.where(improved, ll, loop["best_ll"]),
            "best_epoch": jnp.where(improved, epoch, loop["best_epoch"]),
            "stale": jnp.where(improved, 0, loop["stale"] + n),
            "epoch": jnp.asarray(epoch, jnp.int32),
        }
        rows = _metric_rows(metrics, ll, epoch - n, seeds)
        _append_history(history, rows)
        if metrics_path is not None:
            with open(metrics_path, "a") as f:
                for row in rows:
                    f.write(json.dumps(row) + "\n")
        if ckpt is not None and (epoch % checkpoint_every == 0 or epoch >= cfg.max_epochs):
            ckpt.save(epoch, loop)
        last = rows[-num_seeds:]
        summary = {
            "loss": float(np.mean([r["loss"] for r in last])),
            "heldout_ll": float(np.mean([r["heldout_ll"] for r in last])),
        }
        done = epoch >= cfg.max_epochs or (cfg.patience is not None and bool(jnp.all(loop["stale"] >= cfg.patience)))
        if evaluate is not None and (done or epoch % (evaluate_every or cfg.eval_every) < n):
            last_eval = evaluate(epoch, state.params)
        if evaluate is not None and last_eval:
            summary.update(last_eval)
        if bar is not None:
            bar.update(n)
            bar.set_postfix(summary)
        if callback is not None:
            callback(epoch, summary)
    if ckpt is not None:
        ckpt.save(epoch, loop)
        ckpt.close()
    if bar is not None:
        bar.close()
    return FitResult(
        cfg=cfg,
        seeds=seeds,
        params=loop["best_params"],
        normalizer=normalizer,
        obs_dim=ds.obs_dim,
        act_dim=ds.act_dim,
        history={k: np.asarray(v) for k, v in history.items()},
        best_epoch=np.asarray(loop["best_epoch"]),
        best_heldout=np.asarray(loop["best_ll"]),
        epochs_run=epoch,
        resumed_from=start_epoch,
        wall_time_s=time.time() - t0,
        test_indices=test_idx,
    )


def _progress(total: int, initial: int, enabled: bool):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc="SPFFO EM", unit="epoch", dynamic_ncols=True)


def _metric_rows(metrics: dict, heldout_ll: Array, first_epoch: int, seeds: tuple[int, ...]) -> list[dict]:
    """One JSON row per (epoch, seed). Vector metrics (usage, multipliers) become lists."""
    metrics = jax.device_get(metrics)
    heldout_ll = np.asarray(heldout_ll)
    num_epochs = next(iter(metrics.values())).shape[1]
    rows = []
    for e in range(num_epochs):
        for s, seed in enumerate(seeds):
            row = {"epoch": first_epoch + e + 1, "seed": seed}
            for name, value in metrics.items():
                v = np.asarray(value[s, e])
                row[name] = v.tolist() if v.ndim else float(v)
            # Held-out likelihood is measured at the end of each chunk only.
            row["heldout_ll"] = float(heldout_ll[s]) if e == num_epochs - 1 else None
            rows.append(row)
    return rows


def _append_history(history: dict, rows: list[dict]) -> None:
    for row in rows:
        for name in ("loss", "q", "log_likelihood", "heldout_ll"):
            history.setdefault(name, []).append(np.nan if row.get(name) is None else row[name])


def _read_history(path: str, upto_epoch: int, seeds: tuple[int, ...]) -> dict:
    """Keep the rows of epochs a checkpoint covers; drop those a killed run wrote after it."""
    history: dict[str, list] = {}
    if not os.path.exists(path):
        return history
    with open(path) as f:
        rows = [json.loads(line) for line in f if line.strip()]
    rows = [r for r in rows if r["epoch"] <= upto_epoch and r["seed"] in seeds]
    with open(path, "w") as f:
        for r in rows:
            f.write(json.dumps(r) + "\n")
    _append_history(history, rows)
    return history


# --------------------------------------------------------------------------- using a fit


def _chains(result: FitResult, ds: Demonstrations, index: int) -> tuple[ChainPotentials, Array]:
    if ds.obs_dim != result.obs_dim or ds.act_dim != result.act_dim:
        raise ValueError(
            f"dataset has obs_dim={ds.obs_dim}, act_dim={ds.act_dim}; the model was fitted with "
            f"obs_dim={result.obs_dim}, act_dim={result.act_dim}"
        )
    batch = make_batch(ds, np.arange(ds.num_trajectories))
    return _potentials_jit(result.cfg, result.member(index), result.normalizer, batch), batch.mask


# Jitted once at import, so repeated calls on the same shapes reuse the compiled program.
_potentials_jit = jax.jit(potentials, static_argnums=0)
_posterior_batch = jax.jit(jax.vmap(inference.forward_backward))
_log_likelihood_batch = jax.jit(jax.vmap(inference.log_likelihood))
_viterbi_batch = jax.jit(jax.vmap(inference.viterbi))


def posterior(result: FitResult, ds: Demonstrations, index: int = 0) -> Float[Array, "N T K"]:
    """log p(o_t | tau) for every trajectory of `ds` under seed `index`'s model (-inf on padding)."""
    chain, mask = _chains(result, ds, index)
    return _posterior_batch(*chain, mask).log_gamma


def log_likelihood(result: FitResult, ds: Demonstrations, index: int = 0) -> Float[Array, "N"]:
    """log p(a_{0:L-1} | s) of every trajectory of `ds`."""
    chain, mask = _chains(result, ds, index)
    return _log_likelihood_batch(*chain, mask)


def segment(result: FitResult, ds: Demonstrations, index: int = 0) -> Int[Array, "N T"]:
    """The most probable option path of every trajectory (Viterbi); -1 on padding."""
    chain, mask = _chains(result, ds, index)
    return _viterbi_batch(*chain, mask)


class PolicyCarry(NamedTuple):
    option: Int[Array, ""]  # o_{t-1}; K (the start symbol) before the first step
    log_belief: Float[Array, "K1"]  # log P(o_{t-1} | s_{0:t-1}) under pi_H; one-hot on K at the start


def initial_carry(num_options: int) -> PolicyCarry:
    """The carry before the first step: o_{-1} = K, the start symbol, with certainty."""
    return PolicyCarry(jnp.asarray(num_options, jnp.int32),
                       jnp.full(num_options + 1, -jnp.inf).at[num_options].set(0.0))


def choose_option(log_trans: Float[Array, "K1 K"], carry: PolicyCarry, key: Array, sample: bool):
    """o_t for acting, and the next carry, from the option chain's transitions at s_t.

    log_trans[o', o] = log P(o_t = o | s_t, o_{t-1} = o'), row K the start symbol.
    sample=True draws o_t from the row of the option actually taken. sample=False takes the
    most likely option, argmax_o P(o_t = o | s_{0:t}): the option chain filtered forward
    (b_t = b_{t-1} P_t, no action evidence: the policy's own actions carry none). Greedy
    chaining, argmax of the row of the previous argmax, is not that: with stay-biased
    transitions it never leaves its first option unless one state alone makes a switch more
    likely than staying (on the biped it fell within 60 steps, the filter walked; see
    results/biped.md).
    """
    log_b = jax.nn.logsumexp(carry.log_belief[:, None] + log_trans, axis=0)
    log_b = log_b - jax.nn.logsumexp(log_b)
    option = jax.random.categorical(key, log_trans[carry.option]) if sample else jnp.argmax(log_b)
    return option.astype(jnp.int32), PolicyCarry(option.astype(jnp.int32), jnp.append(log_b, -jnp.inf))


def make_policy(result: FitResult, index: int = 0, sample_option: bool = True, sample_action: bool = False,
                marginal: bool = False):
    """A hierarchical policy for jitted, vmapped rollouts.

    Returns (params, init_carry(), policy_fn) with
        policy_fn(params, carry, obs[ds], key) -> (action[da], carry):
    o_t ~ pi_H(. | s_t, o_{t-1}) (with sample_option=False, the most likely option under the
    filtered option chain: choose_option), then the mean of pi_L(. | s_t, o_t) (a sample when
    sample_action=True).

    marginal=True (with sample_option=False) acts with the mean of the option-marginal action
    distribution, sum_o P(o_t = o | s_{0:t}) mean_o(s_t), the belief of choose_option: the
    same model, read without committing to one option. Each pi_L head is fitted only where
    the posterior gives it weight, so near a switch, where the belief is split, the argmax
    head acts on states it has little data for; the marginal blends the two there (on the
    biped it walked where the argmax fell: results/biped.md).
    """
    if marginal and sample_option:
        raise ValueError("marginal=True averages over the option belief; it needs sample_option=False")
    cfg, params, normalizer = result.cfg, result.member(index), result.normalizer

    def init_carry() -> PolicyCarry:
        return initial_carry(cfg.num_options)

    def policy_fn(params, carry: PolicyCarry, obs, key):
        option_key, action_key = jax.random.split(key)
        log_pi_h, mean, log_std = heads(cfg, result.act_dim, params, normalizer, obs)
        option, carry = choose_option(log_pi_h, carry, option_key, sample_option)
        if marginal:
            belief = jnp.exp(carry.log_belief[: cfg.num_options])
            action = belief @ mean
        else:
            action = mean[option]
        if sample_action:
            action = action + jnp.exp(log_std[option]) * jax.random.normal(action_key, action.shape)
        return action, carry

    return params, init_carry, policy_fn
