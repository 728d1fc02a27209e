"""A staged task's policy as a row of experiments/stages.py evaluates it, and its success rate:
shared by the rows, the GRU reference (experiments/recurrent_bc.py) and the diagnostics."""

from __future__ import annotations

import json
from typing import Any, Callable, NamedTuple

import jax

import envs
from envs import pointmass
from spffo_jax.evaluation import summary


class Policy(NamedTuple):
    """What ``envs.rollout`` needs: the env it acts in (the oracle's shows the stage)."""

    env: Any
    policy_fn: Callable
    params: Any
    init_carry: Callable | None
    option_match: float | None = None  # a fit with options: its Viterbi options against OPTION_LABELS, held out
    # ... and how well the current observation alone predicts those options (options_observability)
    option_observability: dict | None = None
    # what the fit's selection chose: BC-RNN's tuned configuration with its held-out NLL; SPFFO's
    # restart, its score and every restart's
    chosen: dict | None = None


def evaluate(policy: Policy, episodes: int, seed: int, trajectory: bool = False):
    """Success rate of ``episodes`` episodes (and the rollout, if ``trajectory``)."""
    out = envs.rollout(policy.env, policy.policy_fn, policy.params, jax.random.PRNGKey(10_000 + seed), episodes,
                       init_carry=policy.init_carry, return_trajectory=True)
    rate = float(pointmass.episode_success(out.info, out.mask).mean())
    return (rate, out) if trajectory else rate


def emit(record: dict, runs: str | None = None) -> str:
    """One measured line of a staged-task reference or probe: `record` with the commit, device and
    date, printed and, with `runs`, appended to that file (JSON lines)."""
    prov = summary.provenance()
    line = json.dumps({**record, "commit": prov["commit"], "device": prov["device"], "date": prov["date"]})
    print(line, flush=True)
    if runs:
        with open(runs, "a") as fh:
            fh.write(line + "\n")
    return line
