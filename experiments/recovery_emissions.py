"""Where the labelled model loses the hidden stage: pi_H or pi_L? results/recovery_emissions.md.

    .venv/bin/python experiments/recovery_emissions.py --out results

On the recovery benchmark's hidden-stage instances with 16 demos, SPFFO's model fitted on the
true stage throughout (`bench_recovery.labelled_fit`) decodes only 0.73-0.87 of it on held-out
demos, while the generator's own model decodes 0.96: the default fit cannot reach the goal
there whatever its start. This swaps the two halves of the chain between the fitted model and
the generator's, on the held-out demos of each instance, and decodes each mix with Viterbi:

  own                the fitted pi_H and pi_L
  oracle pi_H        the fitted pi_L, the generator's schedule (stay 1 - 1/mean duration)
  oracle pi_L        the fitted pi_H, the generator's action model (synthetic.oracle_log_emit)

and splits the fitted pi_L's log-likelihood ratio between two heads into the part from the
motion (u, which the stage does not change) and the part from the stage's command (z): the
spread over held-out steps of each says which one decides the decoding.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from experiments import bench_recovery  # noqa: E402
from spffo_jax import inference  # noqa: E402
from spffo_jax.data import synthetic  # noqa: E402
from spffo_jax.evaluation import summary  # noqa: E402
from spffo_jax.evaluation.metrics import option_recovery  # noqa: E402
from spffo_jax.spffo import policy  # noqa: E402
from spffo_jax.spffo.models import gaussian_log_prob  # noqa: E402
from spffo_jax.spffo.objective import heads  # noqa: E402

#: (K, N, instance seed) of the hidden stage at T = 100: the cells where the goal fails, and N = 64 beside them.
INSTANCES = ((2, 16, 0), (2, 16, 1), (3, 16, 0), (5, 16, 1), (2, 64, 0), (3, 64, 0))
_viterbi = jax.jit(jax.vmap(inference.viterbi))


def probe(k: int, n: int, seed: int) -> dict:
    ds = bench_recovery.instance("hidden_stage", k, n, 100, seed)
    t0 = time.time()
    result = bench_recovery.labelled_fit(ds, k)
    test = ds.subset(result.report_indices)
    chain, mask = policy._chains(result, test, 0)

    def decode(log_init, log_trans, log_emit) -> float:
        path = np.asarray(_viterbi(log_init, log_trans, log_emit, mask))
        return option_recovery(path, test.mode, test.mask)["accuracy"]

    log_init, log_trans = bench_recovery.oracle_schedule(ds)
    oracle_trans = jnp.broadcast_to(log_trans, (test.num_trajectories, test.horizon, k, k))
    oracle_init = jnp.broadcast_to(log_init, (test.num_trajectories, k))
    oracle_emit = jnp.asarray(synthetic.oracle_log_emit(test), jnp.float32)
    # The heads' log-densities of the motion (u = the first two action entries) and of the command z.
    _, mean, log_std = heads(result.cfg, ds.act_dim, result.member(0), result.normalizer, jnp.asarray(test.obs))
    act = jnp.asarray(test.act)[:, :, None, :]
    log_u = np.asarray(gaussian_log_prob(act[..., :2], mean[..., :2], log_std[..., :2]))
    log_z = np.asarray(gaussian_log_prob(act[..., 2:], mean[..., 2:], log_std[..., 2:]))
    valid = np.asarray(test.mask, bool)
    return {"family": "hidden_stage", "K": k, "N": n, "T": 100, "instance": seed,
            "own": decode(*chain), "oracle_pi_h": decode(oracle_init, oracle_trans, chain.log_emit),
            "oracle_pi_l": decode(chain.log_init, chain.log_trans, oracle_emit),
            "llr_spread_u": float(np.std((log_u[..., 0] - log_u[..., 1])[valid])),
            "llr_spread_z": float(np.std((log_z[..., 0] - log_z[..., 1])[valid])),
            "heldout_ll": float(result.heldout_ll[0]), "wall_s": time.time() - t0,
            "device": summary.provenance()["device"], "commit": summary.commit()}


def write(rows: list[dict], path: Path) -> None:
    md = ["# Where the labelled model loses the hidden stage (`experiments/recovery_emissions.py`)", "",
          f"Hidden-stage instances of `make bench-recovery` (T = 100); SPFFO's model fitted on the true stage "
          f"throughout, decoded on the held-out demos with parts of its chain swapped for the generator's "
          f"(device {', '.join(sorted({r['device'] for r in rows}))}; commit "
          f"{', '.join(sorted({r['commit'] for r in rows}))}). LLR spread: the std over held-out steps of the "
          "log-likelihood ratio of heads 0 and 1, from the motion u (which the stage does not change) and from "
          "the stage's command z.", "",
          "| K | N | instance | own | oracle pi_H | oracle pi_L | LLR spread, u | LLR spread, z |",
          "|---|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (r["N"], r["K"], r["instance"])):
        md.append(f"| {r['K']} | {r['N']} | {r['instance']} | {r['own']:.3f} | {r['oracle_pi_h']:.3f} | "
                  f"{r['oracle_pi_l']:.3f} | {r['llr_spread_u']:.2f} | {r['llr_spread_z']:.2f} |")
    path.write_text("\n".join(md) + "\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(REPO_ROOT / "results"))
    opts = p.parse_args(argv)
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for k, n, seed in INSTANCES:
        rows.append(probe(k, n, seed))
        print(json.dumps(rows[-1]), flush=True)
    (out / "recovery_emissions.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    write(rows, out / "recovery_emissions.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
