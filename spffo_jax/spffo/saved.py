"""A saved SPFFO model read back: what `spffo train` and `spffo experiment --method spffo` write.

A run directory holds ``config.json`` (the Config, the seeds, the data) and ``model.msgpack``
(every seed's best parameters and the observation normaliser). `load_model` turns the two
into the FitResult that `fit` returned, less the training history, so that everything that
takes a fit takes a saved one too::

    model = spffo.load_model("runs/mine")                  # or "runs/mine/model.msgpack"
    params, init_carry, act = spffo.make_policy(model, index=0, sample_option=False)
    carry = init_carry()
    action, carry = act(params, carry, obs, jax.random.key(0))   # one step; jit it for rollouts
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from spffo_jax.training.result import FitResult

# The methods whose run directories hold an SPFFO model (spffo_jax.pipeline.methods):
# plain EM is SPFFO's model fitted without the Lagrangian constraints.
SPFFO_METHODS = ("spffo", "spffo_plain")


def load_model(path: str | os.PathLike) -> FitResult:
    """The fitted SPFFO model saved at `path`: a run directory, or the ``model.msgpack`` in one.

    Gives every seed's best parameters, the Config and the normaliser the model was fitted
    with, for `make_policy` (acting), `posterior`, `segment` and `log_likelihood`.
    `test_indices` are the trajectories the run held out when its data file is still where
    the run read it (else empty). History and timings are not saved, so they are not restored.
    Raises FileNotFoundError when a file is missing and ValueError for a run of another method.
    """
    path = Path(path)
    run_dir = path.parent if path.is_file() else path
    if path.is_file() and path.name != "model.msgpack":
        raise ValueError(f"{path}: expected a run directory or its model.msgpack")
    for name in ("config.json", "model.msgpack"):
        if not (run_dir / name).is_file():
            raise FileNotFoundError(f"{run_dir / name}: not found; `spffo train --out {run_dir}` writes it")
    method = json.loads((run_dir / "config.json").read_text()).get("method", "spffo")
    if method not in SPFFO_METHODS:
        raise ValueError(f"{run_dir} holds a {method!r} run; load_model reads SPFFO models ({', '.join(SPFFO_METHODS)})")
    # The reader lives beside the writer (training/train.py: save_model); imported here, not at
    # the top, because the training CLI imports this package.
    from spffo_jax.training import train

    return train.load_model(run_dir)
