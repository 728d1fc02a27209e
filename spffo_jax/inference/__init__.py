"""Exact inference over the option chain (chain.py): forward-backward in scaled probability
space, in log space and as a parallel (associative) scan, and Viterbi.

The chain passes' public names are importable from here (``inference.forward_backward``),
loaded on first use; code that reaches a private name imports ``spffo_jax.inference.chain``.
"""

import importlib

_EXPORTS = frozenset({
    "PARALLEL_MAX_OPTIONS",
    "Posterior",
    "choose_smoother",
    "forward_backward",
    "forward_backward_log",
    "forward_backward_parallel",
    "forward_filter",
    "log_likelihood",
    "viterbi",
})
__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.chain"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | _EXPORTS)
