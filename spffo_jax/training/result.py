"""The one result type every learner's fit returns, built by keyword.

A fit of S seeds keeps, per seed, the parameters of its chosen restart (the one of best
selection score on the validation split) with a leading seed axis, and everything needed to
use them without the training code: the config, the observation normaliser the model was
fitted with, the sizes, and which trajectories of the dataset were the validation and test
splits (training/split.py). Three numbers per seed, each under its own name:

    selection_score  what early stopping and the choice among restarts maximised on the
                     validation split: the log-likelihood per valid step, or with SPFFO's dwell
                     prior that minus its penalty (spffo.heldout_score). A maximum over epochs
                     and restarts, so it flatters the fit.
    heldout_ll       the log-likelihood per valid step of the validation split under the
                     returned parameters: pure, but the same demos selected them.
    test_ll          the same on the test split, which nothing of the fit saw (NaN without one).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import numpy as np

from spffo_jax.spffo.models import Normalizer
from spffo_jax.training import loop
from spffo_jax.training.split import Split


class FitResult(NamedTuple):
    """What a fit returns (and `spffo.load_model` reads back): each seed's chosen parameters
    with a leading seed axis, and what using them needs (config, normaliser, sizes, split)."""

    method: str  # the method's registry key ("spffo", "bc", ...)
    cfg: Any  # the method's Config
    seeds: tuple[int, ...]
    params: Any  # [S, ...] each seed's best (or, for online learners, final) parameters
    normalizer: Normalizer  # what the policies see observations through (fitted on the training split)
    obs_dim: int
    act_dim: int
    validation_indices: np.ndarray  # trajectories early stopping and the restart choice scored
    test_indices: np.ndarray  # trajectories nothing of the fit saw (empty without a test split)
    selection_score: np.ndarray  # [S] the validation score the selection maximised, at best_epoch
    heldout_ll: np.ndarray  # [S] validation log-likelihood per valid step of the returned parameters
    test_ll: np.ndarray  # [S] test log-likelihood per valid step of the returned parameters (NaN: no test split)
    best_epoch: np.ndarray  # [S]
    epochs_run: int = 0
    resumed_from: int = 0  # the checkpoint epoch a resumed fit started at (0 for a fresh fit)
    wall_time_s: float = 0.0
    compile_time_s: float = 0.0
    history: dict = {}  # name -> float [epochs, S * R] per member (seed-major, R restarts)
    chosen_restart: np.ndarray | None = None  # [S]
    restart_scores: np.ndarray | None = None  # [S, R] best selection score of every restart
    devices: int = 1  # devices the seed x restart axis was sharded over
    extra: dict = {}  # method-specific results (e.g. Option-GAIL's per-iteration training history)

    def member(self, index: int):
        """The parameters of one seed."""
        return jax.tree.map(lambda x: x[index], self.params)

    @property
    def num_restarts(self) -> int:
        return 1 if self.restart_scores is None else int(np.shape(self.restart_scores)[1])

    @property
    def report_indices(self) -> np.ndarray:
        """Where reported numbers beyond the likelihood (option recovery) are measured: the test
        split, or without one the validation split."""
        return self.test_indices if len(self.test_indices) else self.validation_indices


def without_params(method: str, cfg, normalizer: Normalizer, obs_dim: int, act_dim: int, split: Split,
                   seeds: tuple[int, ...] = ()) -> FitResult:
    """A FitResult with no fit behind it (a spec, or a model read back from disk): the sizes,
    normaliser and splits a policy needs, NaN for every score."""
    nan = np.full(len(seeds), np.nan)
    return FitResult(method=method, cfg=cfg, seeds=tuple(seeds), params=None, normalizer=normalizer,
                     obs_dim=int(obs_dim), act_dim=int(act_dim), validation_indices=np.asarray(split.validation),
                     test_indices=np.asarray(split.test), selection_score=nan, heldout_ll=nan, test_ll=nan.copy(),
                     best_epoch=np.zeros(len(seeds), int))


def per_step_log_likelihoods(log_likelihood: Callable[[Any, Any], jax.Array], params, batch) -> np.ndarray:
    """[S] log-likelihood per valid step of `batch` under each seed's parameters; NaN without a batch."""
    if batch is None:
        return np.full(jax.tree.leaves(params)[0].shape[0], np.nan)
    return np.asarray(jax.jit(jax.vmap(log_likelihood, in_axes=(0, None)))(params, batch), float)


def from_loop(out: loop.LoopResult, *, method: str, cfg, normalizer: Normalizer, obs_dim: int, act_dim: int,
              split: Split, log_likelihood: Callable[[Any, Any], jax.Array], validation, test,
              **extra_fields) -> FitResult:
    """A FitResult from what `loop.run` returned and what the method knows: `log_likelihood(params,
    batch)`, its log-likelihood per valid step of a batch under one seed's parameters, scores
    the returned parameters on the `validation` and `test` batches (None: no test split)."""
    return FitResult(method=method, cfg=cfg, seeds=out.seeds, params=out.params, normalizer=normalizer,
                     obs_dim=int(obs_dim), act_dim=int(act_dim), validation_indices=np.asarray(split.validation),
                     test_indices=np.asarray(split.test), selection_score=np.asarray(out.best_score),
                     heldout_ll=per_step_log_likelihoods(log_likelihood, out.params, validation),
                     test_ll=per_step_log_likelihoods(log_likelihood, out.params, test),
                     best_epoch=np.asarray(out.best_epoch), epochs_run=out.epochs_run, resumed_from=out.resumed_from,
                     wall_time_s=out.wall_time_s, compile_time_s=out.compile_time_s, history=out.history,
                     chosen_restart=np.asarray(out.chosen_restart), restart_scores=np.asarray(out.restart_scores),
                     devices=out.devices, **extra_fields)
