"""What constraints precompute of the training demos, made once and kept beside the checkpoints.

A constraint may linearise a simulator at every demonstration state before training
(`Constraint.precompute`; the biped's contact forces). On a CPU that takes minutes, so a fit
with an output directory keeps the result in `out_dir/features-<digest>.msgpack` and a
resumed fit reads it back instead of computing it again. The digest covers the batch's
arrays and each precompute function's name; features that are not nested dicts of arrays
are computed every time.
"""

from __future__ import annotations

import hashlib
import os
import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from spffo_jax.data import Demonstrations
from spffo_jax.spffo import constraints as cons
from spffo_jax.spffo.objective import Batch, make_batch, with_features


def _is_dict_of_arrays(tree) -> bool:
    if isinstance(tree, dict):
        return all(isinstance(k, str) and _is_dict_of_arrays(v) for k, v in tree.items())
    return isinstance(tree, (np.ndarray, jax.Array))


def digest(batch: Batch, constraints: Sequence[cons.Constraint]) -> str:
    h = hashlib.sha256()
    for x in (batch.obs, batch.act, batch.mask):
        h.update(np.ascontiguousarray(np.asarray(x)).tobytes())
    for c in constraints:
        if c.precompute is not None:
            h.update(f"{c.name}={getattr(c.precompute, '__module__', '')}.{getattr(c.precompute, '__qualname__', '')};"
                     .encode())
    return h.hexdigest()[:16]


def train_batch(pieces: Demonstrations, constraints: Sequence[cons.Constraint], out_dir=None,
                log: Callable[[str], None] | None = None) -> Batch:
    """make_batch of every piece with its constraint features, read from out_dir's cache where
    it holds them. `log` hears how long a precompute took (it can be minutes)."""
    pre = [c for c in constraints if c.precompute is not None]
    batch = make_batch(pieces, np.arange(pieces.num_trajectories))
    if not pre:
        return with_features(batch, constraints)
    path = None if out_dir is None else os.path.join(out_dir, f"features-{digest(batch, constraints)}.msgpack")
    if path is not None and os.path.exists(path):
        with open(path, "rb") as f:
            features = jax.tree.map(jnp.asarray, serialization.msgpack_restore(f.read()))
        if log:
            log(f"constraint features read back from {os.path.basename(path)}")
        return batch._replace(features=features)
    if log:
        log(f"precomputing constraint features ({', '.join(c.name for c in pre)}) on "
            f"{pieces.num_trajectories} x {pieces.horizon} steps...")
    t0 = time.time()
    batch = with_features(batch, constraints)
    if log:
        log(f"precomputed constraint features in {time.time() - t0:.1f} s")
    if path is not None and _is_dict_of_arrays(batch.features):
        os.makedirs(out_dir, exist_ok=True)
        with open(path + ".tmp", "wb") as f:  # then renamed: a kill mid-write leaves no half file
            f.write(serialization.msgpack_serialize(jax.device_get(batch.features)))
        os.replace(path + ".tmp", path)
    return batch
