"""The pieces of `experiments/bench_inference.py` (see experiments/README_bench.md):

    spec        candidate names, labels, sizes, result rows, timing loops
    machine     what the run is measured on: host, devices, versions, commit, load
    candidates  what is timed: inputs, the JAX E-steps, dynamax, one EM train step
    loops       the per-step python loops (NumPy, PyTorch) the JAX E-steps are compared with
    report      the markdown and JSON files

A new candidate: a name and label in `spec`, a loader returning a per-trajectory function with
`spffo_jax.inference.forward_backward`'s signature in `candidates.load_inference` (or a
function of its own, as dynamax has), and, if it should get a ratio column, a pair in
`spec.RATIOS`.
"""
