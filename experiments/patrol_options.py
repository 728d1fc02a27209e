"""Which options SPFFO's model needs on patrol, and which EM finds: one fit, three policies.

    .venv/bin/python experiments/patrol_options.py                               # EM, K = 3
    .venv/bin/python experiments/patrol_options.py --labels next --warm-steps all  # options given
    .venv/bin/python experiments/patrol_options.py --labels next --warm-steps 8000 # given, then EM
    .venv/bin/python experiments/patrol_options.py --options 9 --hidden 256 256    # more room
    .venv/bin/python experiments/patrol_options.py --task patrol_signal --init linear_hmm  # the default start
    .venv/bin/python experiments/patrol_options.py --labels next --warm-steps 8000 --min-std 0.3 --nll-beta 0.5
    .venv/bin/python experiments/patrol_options.py --labels next --warm-steps 3000 --min-std 0.3 --nll-beta 0.5 \
        --label-noise 0.3                                                          # a start 0.72 of the way

Fits SPFFO (one seed, one initialisation) on data/demos/patrol.npz in 50-step pieces, optionally
warm-started from option labels (`spffo.fit(init_labels=...)`, `Config.label_warmup_steps`):
``stage``, the demos' mode (the leg, which advances back at the hub), or ``next``, the env's
next target (advancing at the visit: `envs.patrol.next_target_labels`). Then it reports the
held-out log-likelihood per step, the Viterbi options' match with the leg, and the success of
the deterministic, stochastic and marginal policies in MJX episodes (`experiments/stages.py`'s
rollout and scoring), and how the deterministic policy's option switches meet the env's
visits (``switch_events``), as one JSON line with the commit and device. ``--task
patrol_signal`` runs the same on patrol with the signalled next target; ``--task cue`` on the
cued maze (labels ``stage``: the cue; no visits to meet, so no switch events).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

import envs  # noqa: E402
from envs import patrol  # noqa: E402
from experiments import stages  # noqa: E402
from spffo_jax import data as D, spffo  # noqa: E402
from spffo_jax.evaluation import summary  # noqa: E402
from spffo_jax.pipeline import methods  # noqa: E402
from spffo_jax.spffo import warm_start  # noqa: E402

LABELS = {"stage": stages.mode_labels, "next": patrol.next_target_labels}


def switch_events(policy: stages.Policy, out, window: int = 10) -> dict:
    """How the deterministic policy's option meets the env's visits, over every episode of ``out``.

    The option the policy acted with at each step is replayed from the recorded observations
    (without sampling, the carry is a function of them). A visit is *followed* when the option
    changes within ``window`` steps after it; a switch is *unvisited* when no visit happened in
    the ``window`` steps before it: the two ways an option can lose the cycle (it stays after
    the visit, or it moves on from a target the mass never entered)."""

    def replay(obs):
        def body(carry, o):
            _, carry = policy.policy_fn(policy.params, carry, o, jax.random.PRNGKey(0))
            return carry, carry.option
        return jax.lax.scan(body, policy.init_carry(), obs)[1]

    options = np.asarray(jax.jit(jax.vmap(replay))(out.obs))
    mask, visit = np.asarray(out.mask, bool), np.asarray(out.info["visit"])
    # visit[t] is seen in obs[t + 1]: the option the policy takes after a visit is options[t + 1].
    visit = np.concatenate([np.full_like(visit[:, :1], -1), visit[:, :-1]], 1)
    counts = dict(visits=0, followed=0, switches=0, unvisited=0)
    for e in range(len(options)):
        o, v, n = options[e], visit[e], int(mask[e].sum())
        change = np.flatnonzero(o[1:n] != o[: n - 1]) + 1
        hits = np.flatnonzero(v[:n] >= 0)
        counts["visits"] += len(hits)
        counts["followed"] += sum(bool(((change >= t) & (change < t + window)).any()) for t in hits)
        counts["switches"] += len(change)
        counts["unvisited"] += sum(not ((hits <= t) & (hits > t - window)).any() for t in change)
    return counts


def corrupt_segments(labels: np.ndarray, mask: np.ndarray, share: float, seed: int = 123) -> np.ndarray:
    """int [N, T]: `labels` with each run of one label (between two switches) moved, with
    probability `share`, to another label drawn uniformly: a start at a known distance from
    the labels (``--label-noise``), wrong in whole trips as a start that misses the memory is."""
    out, rng = np.array(labels, copy=True), np.random.default_rng(seed)
    k = int(labels.max()) + 1
    for n in range(out.shape[0]):
        length = int(np.asarray(mask[n]).sum())
        cuts = np.flatnonzero(np.diff(out[n, :length]) != 0) + 1
        for a, b in zip(np.r_[0, cuts], np.r_[cuts, length]):
            if rng.random() < share:
                out[n, a:b] = (labels[n, a] + rng.integers(1, k)) % k
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--labels", choices=("none", *LABELS), default="none")
    p.add_argument("--warm-steps", default="0", help="Adam steps of the warm start from --labels, or 'all' (the whole fit)")
    p.add_argument("--init", choices=warm_start.INITS, default="random",
                   help="without --labels, where EM starts (Config.init; the library's default is linear_hmm)")
    p.add_argument("--options", type=int, default=3)
    p.add_argument("--hidden", type=int, nargs="+", default=[64, 64])
    p.add_argument("--epochs", type=int, default=1500)
    p.add_argument("--window", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=32)
    p.add_argument("--task", choices=("patrol", "patrol_signal", "cue"), default="patrol")
    p.add_argument("--nll-beta", type=float, default=0.0, help="Config.nll_beta (experiments/stages.py uses 0.5)")
    p.add_argument("--min-dwell", type=float, default=None, help="Config.min_dwell (steps); default none")
    p.add_argument("--min-std", type=float, default=None, help="Config.min_std, the floor of pi_L's std; default none")
    p.add_argument("--restarts", type=int, default=1, help="Config.restarts (with --init, restart 0 starts there)")
    p.add_argument("--label-noise", type=float, default=0.0,
                   help="move this share of the label runs (trips) to a wrong label before the warm start")
    a = p.parse_args(argv)
    warm = spffo.LABELS_THROUGHOUT if a.warm_steps == "all" else int(a.warm_steps)
    if a.labels != "none" and warm == 0:
        p.error("--labels need --warm-steps: the Adam steps the labels hold the posterior")
    if a.labels == "none" and warm and a.init == "random":
        p.error("--warm-steps need labels to hold: --labels, or an --init other than random")
    if not 0.0 <= a.label_noise <= 1.0 or (a.label_noise and a.labels == "none"):
        p.error(f"--label-noise {a.label_noise}: a share in [0, 1], and only with --labels")
    ds = D.Demonstrations.load(REPO_ROOT / "data" / "demos" / f"{a.task}.npz")
    # Without labels, Config.init's warm start (if any) holds for --warm-steps, or the default warm-up.
    extra = dict(init=a.init) if a.labels == "none" else {}
    if warm:
        extra["label_warmup_steps"] = warm
    cfg = spffo.Config(num_options=a.options, hidden_sizes=tuple(a.hidden), restarts=a.restarts, max_epochs=a.epochs,
                       train_window=a.window or None, nll_beta=a.nll_beta, min_dwell=a.min_dwell, min_std=a.min_std, **extra)
    labels = None if a.labels == "none" else LABELS[a.labels](ds)
    agreement = None
    if a.label_noise:
        clean, labels = labels, corrupt_segments(labels, ds.mask, a.label_noise)
        agreement = float((labels == clean)[np.asarray(ds.mask, bool)].mean())
    t0 = time.time()
    result = spffo.fit(ds, cfg, seeds=[a.seed], progress=False, init_labels=labels)
    fit_s = time.time() - t0
    method = methods.get("spffo")
    match = summary.option_scores(method, result, ds)[0]["accuracy"]
    success, switches = {}, None
    params = jax.tree.map(lambda x: x[0], result.params)
    for variant, (init_carry, policy_fn) in method.policies(result).items():
        policy = stages.Policy(envs.make(a.task), policy_fn, params, init_carry)
        success[variant], out = stages.evaluate(policy, a.episodes, a.seed, trajectory=True)
        if variant == "deterministic" and "visit" in out.info:  # patrol's visits; cue has none
            switches = switch_events(policy, out)
    prov = summary.provenance()
    print(json.dumps({"labels": a.labels, "warm_steps": a.warm_steps, "init": cfg.init, "options": a.options, "hidden": a.hidden,
                      "window": a.window, "epochs_run": int(result.epochs_run), "seed": a.seed,
                      "heldout_ll": round(float(result.heldout_ll[0]), 3), "leg_match": round(float(match), 3),
                      "success": success, "deterministic_switches": switches, "episodes": a.episodes,
                      "task": a.task, "nll_beta": a.nll_beta, "min_dwell": a.min_dwell, "min_std": a.min_std,
                      "restarts": a.restarts, "label_noise": a.label_noise,
                      "start_agreement": None if agreement is None else round(agreement, 3), "fit_s": round(fit_s),
                      "commit": prov["commit"], "device": prov["device"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
