"""A reference point for the staged tasks: BC with memory (a GRU), no options, no stage.

    .venv/bin/python experiments/recurrent_bc.py --task patrol --seed 0
    .venv/bin/python experiments/recurrent_bc.py --task cue --seed 0 --steps 1500 --episodes 16

Not a learner of the library nor one of the paper's methods (in `results/stages.md` it is the
reference row `BC with memory (GRU, reference)`, `stages.recurrent_bc_row`): a check of what the
demos allow. It asks whether a policy that may remember, trained on the same demos as BC (the stage
dropped from the observation), succeeds where BC and SPFFO fail; if it does, the stage can be
learnt from the demos and what SPFFO lacks is the search for its options, not information.

The model: a_t = head(h_{t-1}, s_t), h_t = GRU(h_{t-1}, tanh(W s_t)), h_{-1} = 0, observations
normalised by the demos' mean and std, trained by squared error on whole demos (the memory
must span a trip: `envs.patrol.memory_spans`), Adam, batches of 32 demos, on every demo but
each fifth, which is held out. The closed-loop policy is the same model stepped one
observation at a time (`policy`), so it acts as it was trained. Prints one JSON line: the
held-out squared error, the success per evaluation seed (`experiments/stages.py`'s rollout
and scoring), the commit and the device; ``--runs FILE`` appends it there.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

import envs  # noqa: E402
from experiments.stage_policy import Policy, emit, evaluate  # noqa: E402
from spffo_jax import atomic, data as D  # noqa: E402
from spffo_jax.spffo.models import Normalizer  # noqa: E402


# Adam steps: in a prototype of this model on patrol the held-out error still fell from 1500 steps (0.0082) to 3000
# (0.0077); this model at 3000: 0.0081-0.0086 over three seeds (results/recurrent_bc_runs.jsonl).
STEPS = 3000
HIDDEN = 64  # units of the GRU state


class RecurrentBC(nn.Module):
    """a_t = head(h_{t-1}, s_t); `step` is one time step, `__call__` the scan over a demo."""

    hidden: int = HIDDEN
    act_dim: int = 2

    def setup(self):
        self.enc = nn.Dense(self.hidden)
        self.cell = nn.GRUCell(self.hidden)
        self.head = nn.Sequential([nn.Dense(64), nn.tanh, nn.Dense(64), nn.tanh, nn.Dense(self.act_dim)])

    def step(self, h, s):
        action = self.head(jnp.concatenate([h, s], -1))
        h, _ = self.cell(h, jnp.tanh(self.enc(s)))
        return h, action

    def __call__(self, obs):  # [T, ds] -> actions [T, da]
        h0 = jnp.zeros(self.hidden)
        if self.is_initializing():  # create the parameters outside the scan, which may then only read them
            self.step(h0, obs[0])
        return jax.lax.scan(lambda h, s: self.step(h, s), h0, obs)[1]


#: Adam steps between the fit's checkpoints (with checkpoint_dir): on patrol_long's 3000-step demos
#: one seed did not finish in a 535-s device call, and a cut fit lost everything.
SAVE_EVERY = 250


def fit(ds: D.Demonstrations, steps: int, seed: int, hidden: int = HIDDEN, lr: float = 3e-3, batch: int = 32,
        checkpoint_dir=None):
    """(model, params, the observation Normalizer, held-out squared error per step). With
    `checkpoint_dir`, the parameters, Adam's state and the batch generator's state are saved
    every SAVE_EVERY steps (one file, replaced atomically), and a call with the same folder goes
    on from there: the result is the uninterrupted fit's. The folder must be this fit's own
    (the same demos, steps, seed and sizes; stages.py keys it so)."""
    obs, act = np.asarray(ds.obs, np.float32), np.asarray(ds.act, np.float32)
    mask = np.asarray(ds.mask, np.float32)
    norm = Normalizer.fit(obs, ds.mask)
    x = np.asarray(norm(obs))
    held = np.arange(len(x)) % 5 == 0
    model = RecurrentBC(hidden, act.shape[-1])
    params = model.init(jax.random.PRNGKey(seed), x[0])
    opt = optax.adam(lr)

    def loss(p, xb, ab, mb):
        err = ((jax.vmap(lambda o: model.apply(p, o))(xb) - ab) ** 2).sum(-1)
        return (err * mb).sum() / mb.sum()

    @jax.jit
    def update(p, state, xb, ab, mb):
        value, grad = jax.value_and_grad(loss)(p, xb, ab, mb)
        change, state = opt.update(grad, state, p)
        return optax.apply_updates(p, change), state, value

    state, rng = opt.init(params), np.random.default_rng(seed)
    done, path = 0, None if checkpoint_dir is None else Path(checkpoint_dir) / "gru_fit.msgpack"
    if path is not None and path.exists():
        saved = serialization.msgpack_restore(path.read_bytes())
        params = serialization.from_state_dict(params, saved["params"])
        state = serialization.from_state_dict(state, saved["opt_state"])
        rng.bit_generator.state = json.loads(saved["rng"])
        done = int(saved["done"])
    train = np.flatnonzero(~held)
    for i in range(done, steps):
        b = rng.choice(train, min(batch, len(train)), replace=False)
        params, state, _ = update(params, state, x[b], act[b], mask[b])
        if path is not None and ((i + 1) % SAVE_EVERY == 0 or i + 1 == steps):
            atomic.write_bytes(path, serialization.msgpack_serialize({
                "params": serialization.to_state_dict(params), "opt_state": serialization.to_state_dict(state),
                "rng": json.dumps(rng.bit_generator.state), "done": i + 1}))
    heldout = float(loss(params, x[held], act[held], mask[held]))
    return model, params, norm, heldout


def policy(model: RecurrentBC, norm: Normalizer):
    """(init_carry, policy_fn) for `envs.rollout`: the trained model stepped once per observation."""

    def policy_fn(params, h, obs, key):
        h, action = model.apply(params, h, norm(obs), method=RecurrentBC.step)
        return jnp.clip(action, -1.0, 1.0), h

    return (lambda: jnp.zeros(model.hidden)), policy_fn


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", choices=("patrol", "cue", "patrol_signal"), default="patrol")
    p.add_argument("--seed", type=int, default=0, help="training seed (initialisation and batches)")
    p.add_argument("--steps", type=int, default=STEPS, help="Adam steps")
    p.add_argument("--hidden", type=int, default=HIDDEN)
    p.add_argument("--episodes", type=int, default=32)
    p.add_argument("--eval-seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--runs", default=None, help="append the JSON line to this file")
    a = p.parse_args(argv)
    if a.steps < 1 or a.hidden < 1 or a.episodes < 1:
        p.error("--steps, --hidden and --episodes must be >= 1")
    ds = D.Demonstrations.load(REPO_ROOT / "data" / "demos" / f"{a.task}.npz")
    t0 = time.time()
    model, params, norm, heldout = fit(ds, a.steps, a.seed, a.hidden)
    fit_s = time.time() - t0
    init_carry, policy_fn = policy(model, norm)
    pol = Policy(envs.make(a.task), policy_fn, params, init_carry)
    success = {str(s): evaluate(pol, a.episodes, s) for s in a.eval_seeds}
    emit({"method": "recurrent BC (GRU)", "task": a.task, "seed": a.seed, "steps": a.steps, "hidden": a.hidden,
          "heldout_sq_error": round(heldout, 5), "success": success, "episodes": a.episodes, "fit_s": round(fit_s)},
         a.runs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
