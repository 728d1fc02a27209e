"""A second reference for the staged tasks: BC-RNN as robomimic builds it (an LSTM, a GMM head).

    .venv/bin/python experiments/bc_rnn.py --task patrol --seed 0
    .venv/bin/python experiments/bc_rnn.py --task cue --rnn-horizon episode --lr 1e-3 --steps 5000
    .venv/bin/python experiments/bc_rnn.py --task patrol --tune --tune-steps 1000 --runs /tmp/bc_rnn.jsonl
    .venv/bin/python experiments/bc_rnn.py --task patrol --tune --checkpoints runs/bc_rnn  # resumable

What: BC-RNN of robomimic (Mandlekar et al., CoRL 2021; its `BC_RNN_GMM` with the
`RNNGMMActorNetwork`), written here from the paper's description, not copied: observations
normalised by the training demos' mean and std, an LSTM of `layers` x `units` (2 x 400), and
from its top layer at each step a mixture of `modes` (5) diagonal Gaussians over the action:
means tanh-squashed, stds softplus + MIN_STD (1e-4), free mixture logits (no MLP between the
LSTM and the head, as robomimic's BC-RNN configs have it). Trained by the negative
log-likelihood of the demo action on subsequences of `rnn_horizon` steps (robomimic's
seq_length) that start at any valid step of a training demo (the steps past a demo's end are
padded and masked out), each from a zero LSTM state, Adam (robomimic's lr 1e-4 by default),
batches of `batch` (100) sequences. `rnn_horizon=None` ("episode"): whole demos, never reset.
The batches are drawn on the device and CHUNK Adam steps are one compiled scan, and tuning
trains the candidates that differ in lr alone side by side (vmapped): on a GPU a whole-episode
step is latency-bound (the LSTM's steps are sequential), so a Python loop of jitted steps or one
candidate at a time left the device idle (one seed's tuning and fit did not end in 555 s).

Acting as robomimic's rollout does: the LSTM state is reset to zero every `rnn_horizon` steps
(a step counter in the carry; at steps 0, H, 2H, ...), never with None; the action is the mean of
the most likely mode, clipped to [-1, 1] (deterministic; robomimic's low-noise eval instead
samples the mode). The held-out NLL per step is measured the same way: whole held-out demos,
the state reset every `rnn_horizon` steps, so configurations of any horizon compare on what
their policies would see.

Why: `experiments/recurrent_bc.py` (a GRU trained on whole demos by squared error) asks whether
a policy that may remember learns the staged tasks from the demos; this row asks the same of the
best-known recurrent BC of the robot-learning literature, as its authors build it, so that the
answer does not hang on our own GRU's design. Not a learner of the library: in
`experiments/stages.py` it is the reference row `stages.BC_RNN`.

Resumable: with a checkpoint folder (``--checkpoints DIR``; `experiments/stages.py` passes one per
task, row, seed and demos), a fit saves its training state after every chunk and a later call goes
on from it, so that a process cut by a device call's time limit loses at most a chunk and ends as
an uninterrupted fit would, bit for bit. The state is one file per fit: parameters and Adam's two
moments in float32, 23 MB per configuration of 2 x 400 (47 MB for a tuning group of two lrs); a
finished fit keeps its parameters alone (8 MB), a finished tuning group its held-out NLLs alone.

Validation: a seeded split of the demos (`split`: a fifth held out). `tune` chooses among up to 8
configurations (`CONFIGS`) by the held-out NLL alone, never by evaluation episodes. Prints one
JSON line (the held-out NLL, the success per evaluation seed, the fit's seconds, the commit and
device); ``--runs FILE`` appends it there.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import sys
import time
from pathlib import Path
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from spffo_jax import atomic, data as D  # noqa: E402
from spffo_jax.spffo.models import Normalizer  # noqa: E402

MIN_STD = 1e-4  # robomimic's GMM min_std
UNROLL = 1  # time steps per iteration of `unroll`'s loop: 4 and 8 were slower on the CPU (compute-bound there)
STEPS = 10_000  # Adam steps of a fit (robomimic trains far longer: 2000 epochs x 100 steps)
TUNE_STEPS = 2_000  # Adam steps of each candidate in `tune`


@dataclasses.dataclass(frozen=True)
class Config:
    """One BC-RNN; the defaults are robomimic's BC-RNN (low-dim) ones."""

    rnn_horizon: int | None = 10  # training sequence length and rollout reset period; None: whole episode
    units: int = 400
    lr: float = 1e-4
    layers: int = 2
    modes: int = 5
    batch: int = 100  # sequences per Adam step (whole demos with rnn_horizon None: at most the training demos)


#: The candidates of `tune` (at most 8): robomimic's horizons 10 to the whole episode, at its lr and
#: at 10x it (a short budget may need the faster one); its 400 units throughout, as the row's name says.
CONFIGS = tuple(Config(rnn_horizon=h, lr=lr) for h in (10, 50, 200, None) for lr in (1e-4, 1e-3))


class BCRNN(nn.Module):
    """`step(state, s) -> (state, (means [M, da], stds [M, da], logits [M]))`: one time step."""

    units: int = 400
    layers: int = 2
    act_dim: int = 2
    modes: int = 5

    def setup(self):
        self.cells = [nn.OptimizedLSTMCell(self.units) for _ in range(self.layers)]
        self.mean = nn.Dense(self.modes * self.act_dim)
        self.scale = nn.Dense(self.modes * self.act_dim)
        self.logits = nn.Dense(self.modes)

    def step(self, state, s):
        state, x = self.recur(state, s)
        return state, self.head(x)

    def recur(self, state, s):
        """The LSTM's step alone: (state, the top layer's output)."""
        x, new = s, []
        for cell, c in zip(self.cells, state):
            c, x = cell(c, x)
            new.append(c)
        return tuple(new), x

    def head(self, x):
        """The mixture from the top layer's output x [..., units]: means, stds [..., M, da], logits [..., M]."""
        shape = x.shape[:-1] + (self.modes, self.act_dim)
        means = jnp.tanh(self.mean(x).reshape(shape))
        stds = nn.softplus(self.scale(x).reshape(shape)) + MIN_STD
        return means, stds, self.logits(x)


def zero_state(units: int, layers: int):
    """The LSTM state robomimic starts (and resets) from: zero cell and hidden state per layer."""
    return tuple((jnp.zeros(units), jnp.zeros(units)) for _ in range(layers))


def gmm_log_prob(means, stds, logits, action):
    """log p(action) under the mixture: logsumexp over modes of log w_k + sum_d log N(a_d; mu_kd, s_kd).
    means, stds [..., M, da], logits [..., M], action [..., da] -> [...]."""
    z = (action[..., None, :] - means) / stds
    per_mode = (-0.5 * z ** 2 - jnp.log(stds) - 0.5 * math.log(2 * math.pi)).sum(-1)
    return jax.nn.logsumexp(jax.nn.log_softmax(logits, -1) + per_mode, -1)


def gmm_action(means, logits):
    """The deterministic action: the mean of the most likely mode, clipped to [-1, 1]."""
    return jnp.clip(means[jnp.argmax(logits)], -1.0, 1.0)


def model_of(cfg: Config, act_dim: int) -> BCRNN:
    return BCRNN(cfg.units, cfg.layers, act_dim, cfg.modes)


def init_carry_of(cfg: Config):
    """The rollout carry: (steps taken, LSTM state)."""
    return lambda: (jnp.zeros((), jnp.int32), zero_state(cfg.units, cfg.layers))


def step(model: BCRNN, params, horizon: int | None, carry, s):
    """One step of the policy on a normalised observation: the LSTM state is zeroed first whenever
    the steps taken are a multiple of `horizon` (robomimic's rollout); never when None."""
    count, state = carry
    if horizon is not None:
        fresh = count % horizon == 0
        state = jax.tree.map(lambda z: jnp.where(fresh, jnp.zeros_like(z), z), state)
    state, out = model.apply(params, state, s, method=BCRNN.step)
    return (count + 1, state), out


def unroll(model: BCRNN, params, horizon: int | None, x):
    """The policy's outputs over a sequence x [T, ds] from a fresh carry, resets as in a rollout:
    `step`'s, with the head applied to the whole sequence after the time loop, not in it. The
    loop's steps are sequential, so on a GPU each costs its kernels' latency, and the head is 3 of
    a step's 7 matrix products. (Taking the first layer's input projection out of the loop too
    was slower on the CPU: the [T, B, 4 x units] it makes costs more than it saves there.)"""
    t = jnp.arange(x.shape[0])
    fresh = t % horizon == 0 if horizon is not None else jnp.zeros(x.shape[0], bool)

    def body(state, inputs):
        s, reset = inputs
        state = jax.tree.map(lambda z: jnp.where(reset, jnp.zeros_like(z), z), state)
        return model.apply(params, state, s, method=BCRNN.recur)

    top = jax.lax.scan(body, zero_state(model.units, model.layers), (x, fresh), unroll=UNROLL)[1]
    return model.apply(params, top, method=BCRNN.head)


def sequence_nll(model: BCRNN, params, horizon: int | None, x, act, mask):
    """Mean negative log-likelihood per valid step of a batch x [B, T, ds], act [B, T, da], mask [B, T]."""
    means, stds, logits = jax.vmap(lambda o: unroll(model, params, horizon, o))(x)
    nll = -gmm_log_prob(means, stds, logits, act)
    valid = mask > 0
    return jnp.where(valid, nll, 0.0).sum() / jnp.maximum(valid.sum(), 1)


def split(n: int, seed: int, fraction: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """(training, held-out) demo indices: a seeded fifth held out (at least one; one demo: none)."""
    held = np.sort(np.random.default_rng(seed).permutation(n)[:max(1, round(fraction * n)) if n > 1 else 0])
    return np.setdiff1d(np.arange(n), held), held


def windows(x, act, mask, horizon: int | None, batch: int):
    """`sample(key) -> (x, act, mask)` batches of training sequences, drawn on the device so that a
    whole chunk of Adam steps is one program: `horizon`-step windows starting at a uniform valid
    step of a training demo (robomimic's sampling of seq_length; steps past a demo's end padded,
    mask 0), or with None `min(batch, demos)` whole demos drawn without replacement."""
    x, act, mask = (jnp.asarray(a) for a in (x, act, mask))
    if horizon is None:
        batch = min(batch, x.shape[0])

        def whole(key):
            b = jax.random.permutation(key, x.shape[0])[:batch]
            return x[b], act[b], mask[b]

        return whole
    pad = [(0, 0), (0, horizon)]
    xp, ap = (jnp.pad(a, pad + [(0, 0)]) for a in (x, act))
    mp = jnp.pad(mask, pad)
    starts = jnp.asarray(np.argwhere(np.asarray(mask) > 0), jnp.int32)  # (demo, step) of every valid step

    def window(d, t):
        return (jax.lax.dynamic_slice_in_dim(xp[d], t, horizon), jax.lax.dynamic_slice_in_dim(ap[d], t, horizon),
                jax.lax.dynamic_slice_in_dim(mp[d], t, horizon))

    def sample(key):
        d, t = starts[jax.random.randint(key, (batch,), 0, starts.shape[0])].T
        return jax.vmap(window)(d, t)

    return sample


class Fit(NamedTuple):
    model: BCRNN
    params: object
    norm: Normalizer
    heldout_nll: float  # per valid step of the held-out demos, the state reset as in a rollout
    config: Config
    seconds: float = math.nan  # the fit's time, summed over the calls that trained it (a resumed fit's too)


CHUNK = 500  # Adam steps per compiled program: a fit is a few calls of one scan, not a Python loop of steps


def checkpoint_folder(root, ds: D.Demonstrations, configs, steps: int, seed: int) -> Path:
    """Where `fit_group` keeps its checkpoint under `root`: a folder named by a hash of all that
    its result depends on (configurations, steps, seed, CHUNK, the demos' bytes), so that a fit
    never resumes from the state of a fit of other settings or other demos."""
    arrays = [np.ascontiguousarray(a) for a in (ds.obs, ds.act, ds.mask)]
    h = hashlib.sha256(repr((tuple(configs), steps, seed, CHUNK, [(a.dtype.str, a.shape) for a in arrays])).encode())
    for a in arrays:
        h.update(a.tobytes())
    return Path(root) / h.hexdigest()[:16]


def fit_group(ds: D.Demonstrations, configs, steps: int, seed: int, log=None, checkpoint_dir=None) -> list[Fit]:
    """BC-RNNs of `configs` that differ in the learning rate alone, trained side by side (vmapped:
    one program, the same initialisation and batches) on the training part of
    `split(len(ds), seed)`; each one's held-out NLL on the rest. Adam is scale_by_adam times -lr,
    which is optax.adam(lr) exactly. With `checkpoint_dir`, the training state (parameters, Adam
    state, PRNG key, steps done) is saved after every chunk in `checkpoint_folder`, one file
    overwritten (its parameters alone once done), and a call of the same fit goes on from it, bit
    for bit as if never cut."""
    configs = tuple(configs)
    shape = {dataclasses.replace(c, lr=0.0) for c in configs}
    if len(shape) != 1:
        raise ValueError(f"fit_group trains configurations that differ in lr only, not {configs}")
    cfg = configs[0]
    obs, act = np.asarray(ds.obs, np.float32), np.asarray(ds.act, np.float32)
    mask = np.asarray(ds.mask, np.float32)
    train, held = split(len(obs), seed)
    norm = Normalizer.fit(obs[train], mask[train])
    x = np.asarray(norm(obs))
    model = model_of(cfg, act.shape[-1])
    one = model.init(jax.random.PRNGKey(seed), zero_state(cfg.units, cfg.layers), x[0, 0], method=BCRNN.step)
    params = jax.tree.map(lambda p: jnp.stack([p] * len(configs)), one)
    lrs = jnp.asarray([c.lr for c in configs], jnp.float32)
    opt = optax.scale_by_adam()
    nll = lambda p, xb, ab, mb: sequence_nll(model, p, cfg.rnn_horizon, xb, ab, mb)  # noqa: E731
    sample = windows(x[train], act[train], mask[train], cfg.rnn_horizon, cfg.batch)

    def adam_step(carry, _):
        p, state, key = carry
        key, sub = jax.random.split(key)
        xb, ab, mb = sample(sub)
        grads = jax.vmap(jax.grad(nll), in_axes=(0, None, None, None))(p, xb, ab, mb)
        updates, state = jax.vmap(opt.update)(grads, state, p)
        p = jax.tree.map(lambda q, u: q - lrs.reshape((-1,) + (1,) * (u.ndim - 1)) * u, p, updates)
        return (p, state, key), None

    run = jax.jit(lambda carry, n: jax.lax.scan(adam_step, carry, None, length=n)[0], static_argnums=1)
    carry = (params, jax.vmap(opt.init)(params), jax.random.PRNGKey(seed + 1))
    done, before, t0 = 0, 0.0, time.perf_counter()
    path = None if checkpoint_dir is None else checkpoint_folder(checkpoint_dir, ds, configs, steps, seed) / "carry.msgpack"
    if path is not None and path.exists():
        saved = serialization.msgpack_restore(path.read_bytes())
        done, before = int(saved["done"]), float(saved["seconds"])
        carry = serialization.from_state_dict(carry, saved["carry"]) if done < steps else \
            (serialization.from_state_dict(params, saved["params"]),)
    while done < steps:
        n = min(CHUNK, steps - done)
        carry = jax.block_until_ready(run(carry, n))
        done += n
        if path is not None:  # saved before the log line, so that whatever stops the process then loses nothing
            state = {"carry": carry} if done < steps else {"params": carry[0]}  # a finished fit needs no Adam state
            atomic.write_bytes(path, serialization.to_bytes({**state, "done": done, "seconds": before + time.perf_counter() - t0}))
        if log is not None:
            log(f"bc_rnn: horizon {cfg.rnn_horizon}, lr {[c.lr for c in configs]}: {done}/{steps} steps, "
                f"{time.perf_counter() - t0:.0f} s")
    params = carry[0]
    if len(held):
        held_nll = np.asarray(jax.jit(jax.vmap(nll, in_axes=(0, None, None, None)))(
            params, x[held], act[held], mask[held]))
    else:
        held_nll = np.full(len(configs), np.nan)
    seconds = before + time.perf_counter() - t0
    return [Fit(model, jax.tree.map(lambda p, i=i: p[i], params), norm, float(held_nll[i]), c, seconds)
            for i, c in enumerate(configs)]


def fit(ds: D.Demonstrations, cfg: Config, steps: int, seed: int, log=None, checkpoint_dir=None) -> Fit:
    """BC-RNN on the training part of `split(len(ds), seed)`; the held-out NLL on the rest."""
    return fit_group(ds, (cfg,), steps, seed, log, checkpoint_dir=checkpoint_dir)[0]


def policy(f: Fit):
    """(init_carry, policy_fn) for `envs.rollout`: the fitted model stepped once per observation."""

    def policy_fn(params, carry, obs, key):
        carry, (means, _, logits) = step(f.model, params, f.config.rnn_horizon, carry, f.norm(obs))
        return gmm_action(means, logits), carry

    return init_carry_of(f.config), policy_fn


def tune(ds: D.Demonstrations, configs=CONFIGS, seed: int = 0, steps: int = TUNE_STEPS, log=None,
         checkpoint_dir=None, horizons=None):
    """(the configuration of least held-out NLL, one row per configuration: its fields, held-out
    NLL, seconds), each fitted for `steps` Adam steps on the same split. No evaluation episodes.
    Configurations that differ in lr alone train side by side (`fit_group`); a row's seconds are
    its group's. With `checkpoint_dir`, each group's fit checkpoints there and, once it ends, its rows
    (tuned.json) replace its training state, which nothing needs then: a resumed tune trains no
    finished group again and goes on with a cut one from its last chunk.

    `horizons` (a set of rnn_horizon values; needs `checkpoint_dir`): only those groups, and
    (None, their rows). Why: the groups are independent and the whole-episode one alone takes
    about half a seed's tuning (sequential LSTM steps), so a second process that trains it beside
    the process tuning the rest in CONFIGS' order (whole episode last) leaves that one its
    tuned.json to read: by the groups' times measured beside 13 processes on one H200
    (results/timing.md), a seed's path goes from about 900 s to about 510 s. Not yet measured so."""
    if not 1 <= len(configs) <= 8:
        raise ValueError(f"tune takes 1 to 8 configurations, not {len(configs)}")
    if horizons is not None:
        unknown = set(horizons) - {c.rnn_horizon for c in configs}
        if checkpoint_dir is None or unknown or not horizons:
            raise ValueError(f"tune(horizons={sorted(horizons, key=str)}) trains groups for a later tune to read: "
                             "it needs a checkpoint_dir and horizons of the configurations"
                             + (f" ({sorted(unknown, key=str)} are none of them)" if unknown else ""))
    groups: dict = {}
    for i, cfg in enumerate(configs):
        groups.setdefault(dataclasses.replace(cfg, lr=0.0), []).append(i)
    rows: dict = {}
    for members in groups.values():
        group = [configs[i] for i in members]
        if horizons is not None and group[0].rnn_horizon not in horizons:
            continue
        folder = None if checkpoint_dir is None else checkpoint_folder(checkpoint_dir, ds, group, steps, seed)
        if folder is not None and (folder / "tuned.json").exists():
            results = json.loads((folder / "tuned.json").read_text())
        else:
            fits = fit_group(ds, group, steps, seed, log, checkpoint_dir=checkpoint_dir)
            results = [{"heldout_nll": f.heldout_nll, "fit_s": round(f.seconds, 1)} for f in fits]
            if folder is not None:
                atomic.write_bytes(folder / "tuned.json", json.dumps(results).encode())
                (folder / "carry.msgpack").unlink(missing_ok=True)
        for i, r in zip(members, results):
            rows[i] = {**dataclasses.asdict(configs[i]), **r}
    if horizons is not None:
        return None, [rows[i] for i in sorted(rows)]
    table = [rows[i] for i in range(len(configs))]
    scores = [r["heldout_nll"] if np.isfinite(r["heldout_nll"]) else np.inf for r in table]
    return configs[int(np.argmin(scores))], table


def horizon_arg(text: str) -> int | None:
    """An rnn_horizon from the command line (this file's --rnn-horizon, stages.py's --bc-rnn-pretune):
    an integer >= 1, or 'episode' for None."""
    if text == "episode":
        return None
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is neither an integer nor 'episode'") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1 (or 'episode'), not {value}")
    return value


def main(argv=None) -> int:
    default = Config()
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", choices=("patrol", "cue", "patrol_signal"), default="patrol")
    p.add_argument("--seed", type=int, default=0, help="training seed (split, initialisation and batches)")
    p.add_argument("--steps", type=int, default=STEPS, help="Adam steps of the fit")
    p.add_argument("--rnn-horizon", type=horizon_arg, default=default.rnn_horizon,
                   help="training sequence length and rollout reset period, or 'episode' (whole demos, no reset)")
    p.add_argument("--units", type=int, default=default.units, help="LSTM units per layer")
    p.add_argument("--lr", type=float, default=default.lr, help="Adam learning rate")
    p.add_argument("--batch", type=int, default=default.batch, help="sequences per Adam step")
    p.add_argument("--episodes", type=int, default=32)
    p.add_argument("--eval-seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--tune", action="store_true",
                   help="choose among CONFIGS by held-out NLL (ignores --rnn-horizon, --units, --lr, --batch)")
    p.add_argument("--tune-steps", type=int, default=TUNE_STEPS, help="Adam steps of each candidate with --tune")
    p.add_argument("--runs", default=None, help="append the JSON line to this file")
    p.add_argument("--checkpoints", default=None, metavar="DIR",
                   help="checkpoint the tuning and the fit under DIR after every chunk, and resume from there")
    a = p.parse_args(argv)
    if min(a.steps, a.units, a.batch, a.episodes, a.tune_steps) < 1:
        p.error("--steps, --units, --batch, --episodes and --tune-steps must be >= 1")
    if not a.lr > 0:
        p.error("--lr must be > 0")

    import envs
    from experiments.stage_policy import Policy, emit, evaluate

    ds = D.Demonstrations.load(REPO_ROOT / "data" / "demos" / f"{a.task}.npz")
    progress = lambda line: print(line, file=sys.stderr, flush=True)  # noqa: E731  (stdout: the JSON line)
    t0 = time.time()
    tuning = None
    cfg = Config(rnn_horizon=a.rnn_horizon, units=a.units, lr=a.lr, batch=a.batch)
    if a.tune:
        cfg, tuning = tune(ds, CONFIGS, a.seed, a.tune_steps, log=progress, checkpoint_dir=a.checkpoints)
    tune_s = time.time() - t0
    f = fit(ds, cfg, a.steps, a.seed, log=progress, checkpoint_dir=a.checkpoints)
    fit_s = time.time() - t0 - tune_s
    init_carry, policy_fn = policy(f)
    pol = Policy(envs.make(a.task), policy_fn, f.params, init_carry)
    success = {str(s): evaluate(pol, a.episodes, s) for s in a.eval_seeds}
    emit({"method": "BC-RNN (LSTM, GMM)", "task": a.task, "seed": a.seed, "steps": a.steps, **dataclasses.asdict(cfg),
          "heldout_nll": round(f.heldout_nll, 4), "success": success, "episodes": a.episodes, "fit_s": round(fit_s),
          **({"tune_steps": a.tune_steps, "tune_s": round(tune_s), "tuning": tuning} if a.tune else {})}, a.runs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
