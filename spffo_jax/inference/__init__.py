"""Exact inference over the option chain: forward-backward in scaled probability space and in
log space, and Viterbi (chain.py), and as a parallel (associative) scan with the choice between
them (parallel.py).

The passes' public names are importable from here (``inference.forward_backward``), loaded on
first use; code that reaches a private name imports ``spffo_jax.inference.chain`` or ``.parallel``.
"""

import importlib

#: public name -> the module that defines it
_HOMES = {
    "Posterior": "chain",
    "forward_backward": "chain",
    "forward_backward_log": "chain",
    "forward_filter": "chain",
    "log_likelihood": "chain",
    "viterbi": "chain",
    "PARALLEL_MAX_OPTIONS": "parallel",
    "choose_smoother": "parallel",
    "forward_backward_parallel": "parallel",
}
_EXPORTS = frozenset(_HOMES)
__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_HOMES[name]}"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | _EXPORTS)
