"""Why a fitted SPFFO model acts as it does: its option heads on held-out demonstrations.

    python experiments/option_diagnostics.py --run runs/biped/spffo_plain/<run> [--data FILE]

For each seed of the run (train.load_model), on the trajectories the fit held out:
  filter_agreement      how often the option the policy would act with (the argmax of the
                        option chain filtered forward without action evidence,
                        spffo.choose_option) is the smoothed posterior's argmax
  mse_*                 squared action error per step (summed over action dimensions) of the
                        mean action of: the smoothed posterior's option (it has seen the
                        action: a floor), the filtered argmax option (the "deterministic"
                        policy), the belief-weighted mean ("marginal"), and the zero action
  mse_on_option         a head's error on the steps the posterior gives it, and
  mse_off_option        on the steps it gives to another option: how specialised the heads
                        are, i.e. what one step of acting with the wrong option costs
The last printed line is JSON, one entry per seed.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from spffo_jax import spffo  # noqa: E402
from spffo_jax.data import Demonstrations  # noqa: E402
from spffo_jax.training import train  # noqa: E402


def filtered_beliefs(log_pi_h, num_options: int):
    """P(o_t | s_{0:t}) [T, K] of one trajectory under choose_option's filter. log_pi_h [T, K+1, K]."""
    def body(carry, lt):
        _, carry = spffo.choose_option(lt, carry, jax.random.PRNGKey(0), sample=False)
        return carry, jnp.exp(carry.log_belief[:num_options])

    return jax.lax.scan(body, spffo.initial_carry(num_options), log_pi_h)[1]


def diagnose(model: spffo.FitResult, test: Demonstrations, index: int) -> dict:
    k = model.cfg.num_options
    obs, act = jnp.asarray(test.obs, jnp.float32), np.asarray(test.act, np.float64)
    log_pi_h, mean, _ = spffo.heads(model.cfg, model.act_dim, model.member(index), model.normalizer, obs)
    mean = np.asarray(mean, np.float64)  # [N, T, K, da]
    belief = np.asarray(jax.jit(jax.vmap(lambda lp: filtered_beliefs(lp, k)))(log_pi_h), np.float64)
    smoothed = np.asarray(spffo.posterior(model, test, index)).argmax(-1)
    valid = np.asarray(test.mask, bool)

    def mse(a_hat):
        return float(((a_hat - act) ** 2).sum(-1)[valid].mean())

    def head(option):
        return np.take_along_axis(mean, option[..., None, None], axis=2)[..., 0, :]

    err = ((mean - act[:, :, None, :]) ** 2).sum(-1)  # [N, T, K]
    own = np.eye(k, dtype=bool)[smoothed] & valid[..., None]
    other = ~np.eye(k, dtype=bool)[smoothed] & valid[..., None]
    return {
        "seed": int(model.seeds[index]),
        "filter_agreement": float((belief.argmax(-1) == smoothed)[valid].mean()),
        "mse_smoothed_option": mse(head(smoothed)),
        "mse_filtered_argmax": mse(head(belief.argmax(-1))),
        "mse_marginal": mse((belief[..., None] * mean).sum(2)),
        "mse_zero_action": mse(np.zeros_like(act)),
        "mse_on_option": float(err[own].mean()),
        "mse_off_option": float(err[other].mean()),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True, help="a run directory with config.json and model.msgpack")
    p.add_argument("--data", default=None, help="default: the dataset the run's config.json names")
    args = p.parse_args(argv)
    for name in ("config.json", "model.msgpack"):
        if not os.path.exists(os.path.join(args.run, name)):
            print(f"error: {args.run} has no {name}: not a finished SPFFO run", file=sys.stderr)
            return 2
    model = train.load_model(args.run)
    data = args.data or json.load(open(os.path.join(args.run, "config.json")))["data"]
    ds = Demonstrations.load(data)
    test = ds.subset(model.report_indices)
    rows = [diagnose(model, test, i) for i in range(len(model.seeds))]
    for r in rows:
        print(", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in r.items()))
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
