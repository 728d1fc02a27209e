"""Evaluation metrics that need the hidden ground truth (docs/design.md section 6).

Option recovery compares the options a model infers (e.g. the argmax of the E-step
posterior gamma_t) with the hidden mode recorded in the dataset. Option indices are
arbitrary, so accuracy is taken after the best one-to-one matching of options to modes;
NMI is invariant to relabelling by construction.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment  # scipy ships with jax


def contingency_table(pred, mode, mask=None):
    """Counts of (option, mode) pairs over valid steps.

    Args:
      pred: int [N, T] (any shape) predicted option per step, >= 0.
      mode: int, same shape, hidden mode per step, >= 0.
      mask: bool, same shape, or None for all steps; False steps are ignored.

    Returns:
      (table, options, modes): ``table[i, j]`` counts steps with option ``options[i]``
      and mode ``modes[j]``; ``options``/``modes`` are the labels present on valid steps.
    """
    pred, mode = np.asarray(pred), np.asarray(mode)
    mask = np.ones(pred.shape, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    if not (pred.shape == mode.shape == mask.shape):
        raise ValueError(f"shapes differ: pred {pred.shape}, mode {mode.shape}, mask {mask.shape}")
    for name, x in (("pred", pred), ("mode", mode)):
        if not np.issubdtype(x.dtype, np.integer):
            raise ValueError(f"{name} must be integer labels, got {x.dtype}")
    p, m = pred[mask], mode[mask]
    if p.size == 0:
        raise ValueError("no valid steps to score (mask is all False)")
    if p.min() < 0 or m.min() < 0:
        raise ValueError("labels must be >= 0 on valid steps")
    options, p_idx = np.unique(p, return_inverse=True)
    modes, m_idx = np.unique(m, return_inverse=True)
    table = np.zeros((options.size, modes.size), dtype=np.int64)
    np.add.at(table, (p_idx, m_idx), 1)
    return table, options, modes


def option_recovery(pred, mode, mask=None) -> dict:
    """How well predicted options recover the hidden mode, over valid steps.

    Args:
      pred: int [N, T] predicted option per step.
      mode: int [N, T] hidden ground-truth mode per step.
      mask: bool [N, T] valid steps, or None for all.

    Returns:
      dict with
        accuracy: fraction of valid steps whose option maps to their mode under the best
          one-to-one matching of options to modes (rectangular Hungarian assignment).
          With more options than modes the unmatched options' steps count as errors;
          merging several options into one mode is not allowed.
        nmi: normalised mutual information I(pred; mode) / ((H(pred) + H(mode)) / 2),
          in [0, 1]; 1.0 when both labelings are a single cluster, as in scikit-learn.
        mapping: {option: mode} for the matched options (python ints), labels present
          on valid steps only.
    """
    table, options, modes = contingency_table(pred, mode, mask)
    total = table.sum()
    rows, cols = linear_sum_assignment(table, maximize=True)
    accuracy = table[rows, cols].sum() / total
    mapping = {int(options[r]): int(modes[c]) for r, c in zip(rows, cols)}
    return {"accuracy": float(accuracy), "nmi": _nmi(table), "mapping": mapping}


def _entropy(counts: np.ndarray) -> float:
    p = counts[counts > 0] / counts.sum()
    return float(-(p * np.log(p)).sum())


def _nmi(table: np.ndarray) -> float:
    """Arithmetic-mean normalised mutual information from a contingency table."""
    h_pred, h_mode = _entropy(table.sum(axis=1)), _entropy(table.sum(axis=0))
    if h_pred == 0.0 and h_mode == 0.0:
        return 1.0  # both trivially a single cluster: identical partitions
    mutual = h_pred + h_mode - _entropy(table.ravel())
    # max(0, .): I >= 0 in exact arithmetic; rounding can give -1e-17.
    return float(min(1.0, max(0.0, mutual / ((h_pred + h_mode) / 2))))
