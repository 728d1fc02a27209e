"""The pieces a fit trains on (`Config.train_window = "auto"`): as long as the demos' memory spans.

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
    reach 90% of the longest demo. `decision`: the runs' (low, high), Config.decision_thresholds.
    On patrol, 50-step pieces let the next target leak at the hub and failed every episode; 150
    did not (results/README.md)."""
    mask = np.asarray(ds.mask, bool)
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
