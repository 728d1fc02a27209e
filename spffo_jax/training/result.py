"""The one result type every learner's fit returns, built by keyword.

A fit of S seeds keeps, per seed, the parameters of its chosen restart (the best held-out
one) with a leading seed axis, and everything needed to use them without the training
code: the config, the observation normaliser the model was fitted with, the sizes, and
which trajectories of the dataset were held out.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import numpy as np

from spffo_jax.spffo.models import Normalizer
from spffo_jax.training import loop


class FitResult(NamedTuple):
    """What a fit returns (and `spffo.load_model` reads back): each seed's chosen parameters
    with a leading seed axis, and what using them needs (config, normaliser, sizes, split)."""

    method: str  # the method's registry key ("spffo", "bc", ...)
    cfg: Any  # the method's Config
    seeds: tuple[int, ...]
    params: Any  # [S, ...] each seed's best held-out (or, for online learners, final) parameters
    normalizer: Normalizer  # what the policies see observations through (fitted on the training split)
    obs_dim: int
    act_dim: int
    test_indices: np.ndarray  # trajectories of the dataset held out from training
    best_heldout: np.ndarray  # [S] held-out log-likelihood per valid step at best_epoch
    best_epoch: np.ndarray  # [S]
    epochs_run: int = 0
    resumed_from: int = 0  # the checkpoint epoch a resumed fit started at (0 for a fresh fit)
    wall_time_s: float = 0.0
    compile_time_s: float = 0.0
    history: dict = {}  # name -> float [epochs, S * R] per member (seed-major, R restarts)
    chosen_restart: np.ndarray | None = None  # [S]
    restart_heldout: np.ndarray | None = None  # [S, R]
    devices: int = 1  # devices the seed x restart axis was sharded over
    extra: dict = {}  # method-specific results (e.g. Option-GAIL's per-iteration training history)

    def member(self, index: int):
        """The parameters of one seed."""
        return jax.tree.map(lambda x: x[index], self.params)

    @property
    def num_restarts(self) -> int:
        return 1 if self.restart_heldout is None else int(np.shape(self.restart_heldout)[1])


def from_loop(out: loop.LoopResult, *, method: str, cfg, normalizer: Normalizer, obs_dim: int, act_dim: int,
              test_indices, **extra_fields) -> FitResult:
    """A FitResult from what `loop.run` returned and what the method knows."""
    return FitResult(method=method, cfg=cfg, seeds=out.seeds, params=out.params, normalizer=normalizer,
                     obs_dim=int(obs_dim), act_dim=int(act_dim), test_indices=np.asarray(test_indices),
                     best_heldout=np.asarray(out.best_heldout), best_epoch=np.asarray(out.best_epoch),
                     epochs_run=out.epochs_run, resumed_from=out.resumed_from, wall_time_s=out.wall_time_s,
                     compile_time_s=out.compile_time_s, history=out.history,
                     chosen_restart=np.asarray(out.chosen_restart), restart_heldout=np.asarray(out.restart_heldout),
                     devices=out.devices, **extra_fields)
