"""Exact inference over the option chain: forward-backward in scaled probability space and in
log space, and Viterbi (chain.py), and as a parallel (associative) scan with the choice between
them (parallel.py), and as one Pallas kernel over a batch (kernel.py, for the GPU; not the default).

The passes' public names are importable from here (``inference.forward_backward``), loaded on
first use; code that reaches a private name imports ``spffo_jax.inference.chain`` or ``.parallel``.
"""

from spffo_jax._lazy import exports

#: public name -> the module that defines it
_HOMES = {
    "Posterior": "chain",
    "forward_backward": "chain",
    "forward_backward_log": "chain",
    "forward_filter": "chain",
    "log_likelihood": "chain",
    "step_log_likelihoods": "chain",
    "viterbi": "chain",
    "PARALLEL_MAX_OPTIONS": "parallel",
    "choose_smoother": "parallel",
    "forward_backward_parallel": "parallel",
    "KERNEL_MAX_OPTIONS": "kernel",
    "forward_backward_pallas": "kernel",
}
__getattr__, __dir__, __all__ = exports(__name__, _HOMES, globals())
