"""Labels to start EM from (`Config.init`): what the demos' actions leave unexplained, clustered.

EM from a random initialisation can miss a hidden variable whose solution has far more
likelihood: on `synthetic.hidden_stage` (K = 3, 64 demos) it recovered the stage at 0.47 from
every random start, while started from the true stage it kept it at 0.94 with a held-out
log-likelihood of 0.60 per step against 0.11. Every random start begins symmetric (all
heads near the same action), and the stage shows only in a noisy action component, so the
symmetry breaks along whatever the heads happen to fit first.

`residual_clusters` breaks it with the data: a linear least-squares fit of the action on the
observation explains what a Markov policy can, and k-means on what is left, per step, groups
the steps by the action's unexplained offset. Those per-step labels are noisy (one step of a
hidden command says little); the warm start only has to put the heads in the right basin,
and EM then uses the options' persistence to clean them up.

The residuals are not rescaled per action dimension: a dimension that only carries noise
would weigh as much as the one the hidden variable moves, and k-means would split the noise.
Actions with very different units need scaling by their user first.
"""

from __future__ import annotations

import numpy as np

from spffo_jax.data import Demonstrations

#: The values of Config.init: where EM starts.
INITS = ("random", "residual_clusters")


def residual_clusters(ds: Demonstrations, num_options: int, seed: int = 0, iters: int = 100) -> np.ndarray:
    """int [N, T] labels in [0, num_options): k-means (k-means++ seeding, `seed`) of the
    residuals of the least-squares fit of act on (obs, 1) over valid steps; 0 on padding."""
    mask = np.asarray(ds.mask, bool)
    x = np.asarray(ds.obs, np.float64)[mask]
    y = np.asarray(ds.act, np.float64)[mask]
    x = np.concatenate([x, np.ones((len(x), 1))], axis=1)
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    labels = kmeans(y - x @ coef, num_options, np.random.default_rng(seed), iters)
    out = np.zeros(mask.shape, np.int32)
    out[mask] = labels
    return out


def kmeans(points: np.ndarray, k: int, rng: np.random.Generator, iters: int = 100) -> np.ndarray:
    """Lloyd's k-means from k-means++ seeds: int [n] cluster of each point (every cluster
    kept non-empty by reseeding an empty one at the point farthest from its centre)."""
    n = len(points)
    if not 1 <= k <= n:
        raise ValueError(f"kmeans: need 1 <= k <= {n} points, got k = {k}")
    centres = [points[rng.integers(n)]]
    for _ in range(1, k):
        d2 = np.min(((points[:, None] - np.asarray(centres)[None]) ** 2).sum(-1), axis=1)
        centres.append(points[rng.choice(n, p=d2 / d2.sum())] if d2.sum() > 0 else points[rng.integers(n)])
    centres = np.asarray(centres)
    labels = np.full(n, -1)
    for _ in range(iters):
        d2 = ((points[:, None] - centres[None]) ** 2).sum(-1)
        new = d2.argmin(1)
        for j in range(k):
            if not (new == j).any():
                far = d2[np.arange(n), new].argmax()
                new[far] = j
        if (new == labels).all():
            break
        labels = new
        centres = np.stack([points[labels == j].mean(0) for j in range(k)])
    return labels
