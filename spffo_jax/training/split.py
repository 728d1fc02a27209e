"""The three splits of a fit's demonstrations, from its Config (every method's has the fields).

    train        what the learner's steps see
    validation   what early stopping and the choice among restarts score (`Config.validation_fraction`)
    test         what nothing of the fit sees (`Config.test_fraction`; empty when it is 0): the
                 reported test log-likelihood, and option recovery, are measured there

A score that selected the parameters (over epochs and restarts) is a maximum and flatters the
fit; the test split's is not. Split by `Demonstrations.fit_splits` with `Config.split_seed`, the
same for every training seed, so the seeds are comparable.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from spffo_jax.data import Demonstrations


class Split(NamedTuple):
    train: np.ndarray
    validation: np.ndarray
    test: np.ndarray


def of(ds: Demonstrations, cfg) -> Split:
    """The sorted trajectory indices of each split of `ds` under `cfg`."""
    return Split(*ds.fit_splits(cfg.validation_fraction, cfg.test_fraction, cfg.split_seed))

