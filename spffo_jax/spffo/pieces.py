"""What the demos' decisions set in a fit: the pieces it trains on (`Config.train_window = "auto"`),
as long as the demos' memory spans, and the weights of the held-out score's steps
(`Config.decision_weight`).

Why pieces at all: with few long demos one batch is the whole training set and an epoch one Adam
step, so shorter pieces give more steps for the same work; why not short ones: a piece must hold
the decision that sets an option and the stretch the option is carried over, or the posterior
there is the model's own guess. The decisions are `warm_start.decision_points`' (runs of steps
where the demos act differently from the same state).
"""

from __future__ import annotations

import numpy as np

from spffo_jax.data import Demonstrations
from spffo_jax.spffo import warm_start


def memory_window(ds: Demonstrations, quantile: float = 0.98,
                  decision: tuple[float, float] = warm_start.DECISION_THRESHOLDS) -> int | None:
    """Config.train_window = "auto": the pieces' length from the demos' own memory spans, the
    `quantile` of the steps from a demo's start or one decision (warm_start.decision_runs) to
    the next, or to the demo's end; None (whole demos) where no demo has a decision or the spans
    reach 90% of the longest demo, or with fewer than two demos (decision_runs takes neighbours from
    other demos). `decision`: the runs' (low, high), Config.decision_thresholds.
    On patrol, 50-step pieces let the next target leak at the hub and failed every episode; 150
    did not (results/README.md)."""
    mask = np.asarray(ds.mask, bool)
    if (mask.sum(1) > 0).sum() < 2:
        return None
    spans = []
    for n, runs in enumerate(warm_start.decision_runs(ds, low=decision[0], high=decision[1])[2]):
        ends = [0] + [int(r[-1]) for r in runs] + [int(mask[n].sum())]
        spans += list(np.diff(ends)) if runs else []
    if not spans:
        return None
    window = int(np.ceil(np.quantile(spans, quantile)))
    # pieces nearly as long as the longest demo gain nothing over whole demos (and a "decision"
    # that spans a whole demo, where the demos disagree everywhere, is no memory span)
    return None if window >= 0.9 * int(mask.sum(1).max()) else max(window, 2)


def decision_weights(ds: Demonstrations, share: float,
                     decision: tuple[float, float] = warm_start.DECISION_THRESHOLDS) -> np.ndarray:
    """float32 [N, T] weights of the held-out score's steps (Config.decision_weight = `share`):
    the steps in a decision of `ds` (warm_start.decision_runs on these demos, neighbours from the
    other demos) share `share` of the weight equally, the other valid steps 1 - `share`; 0 on
    padding; the weights sum to 1. Where `ds` has no decision step (or only decision steps) every
    valid step weighs the same, the plain per-step score.

    Why: a stage changes the action at a few steps (the junction where patrol's demos turn to
    their next target) and nowhere else, so the per-step likelihood of options that carry it and
    of motion-phase options differ by less than the spread between restarts (patrol, a fresh
    draw: 0.449-0.460 per step, results/README.md); weighed by its decisions, a score counts what
    a closed-loop policy must get right there."""
    mask = np.asarray(ds.mask, bool)
    if not 0.0 < share < 1.0:
        raise ValueError(f"decision_weights: share must be in (0, 1), got {share}")
    if mask.sum() == 0:
        raise ValueError("decision_weights: no valid step")
    inside = np.zeros(mask.shape, bool)
    if (mask.sum(1) > 0).sum() >= 2:  # decision_runs takes neighbours from other demos
        for n, runs in enumerate(warm_start.decision_runs(ds, low=decision[0], high=decision[1])[2]):
            for r in runs:
                inside[n, r] = True
    inside &= mask
    rest = mask & ~inside
    if not inside.any() or not rest.any():
        return (mask / mask.sum()).astype(np.float32)
    return (share * inside / inside.sum() + (1.0 - share) * rest / rest.sum()).astype(np.float32)
