"""What constraints precompute of the training demos, made once and shared by every run.

A constraint may linearise a simulator at every demonstration state before training
(`Constraint.precompute`; the biped's contact forces). On a CPU that takes minutes, and every
timestamped `make train` used to compute it again, so the result is kept under a digest of its
inputs, `features-<digest>.msgpack`, in two places: the run's directory (a resumed fit reads it
back even where the shared cache was cleared) and the shared cache, `$SPFFO_CACHE_DIR/features`
(default `~/.cache/spffo_jax/features`; SPFFO_CACHE_DIR=off keeps none), which a new run on the
same demos reads. The digest covers the batch's arrays, each precompute function's name and the
source of the module that defines it, so an edited precompute is not read from an old cache.
Features that are not nested dicts of arrays are computed every time.
"""

from __future__ import annotations

import hashlib
import inspect
import os
import sys
import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from spffo_jax import atomic
from spffo_jax.data import Demonstrations
from spffo_jax.spffo import constraints as cons
from spffo_jax.spffo.objective import Batch, make_batch, with_features


def _is_dict_of_arrays(tree) -> bool:
    if isinstance(tree, dict):
        return all(isinstance(k, str) and _is_dict_of_arrays(v) for k, v in tree.items())
    return isinstance(tree, (np.ndarray, jax.Array))


def _source(fn) -> bytes:
    """The source of the module that defines fn (b"" where it has none, e.g. a builtin)."""
    try:
        return inspect.getsource(sys.modules[fn.__module__]).encode()
    except (AttributeError, KeyError, OSError, TypeError):
        return b""


def digest(batch: Batch, constraints: Sequence[cons.Constraint]) -> str:
    h = hashlib.sha256()
    for x in (batch.obs, batch.act, batch.mask):
        h.update(np.ascontiguousarray(np.asarray(x)).tobytes())
    for c in constraints:
        if c.precompute is not None:
            h.update(f"{c.name}={getattr(c.precompute, '__module__', '')}.{getattr(c.precompute, '__qualname__', '')};"
                     .encode())
            h.update(hashlib.sha256(_source(c.precompute)).digest())
    return h.hexdigest()[:16]


def shared_dir() -> str | None:
    """The shared feature cache ($SPFFO_CACHE_DIR/features, default ~/.cache/spffo_jax/features;
    None when SPFFO_CACHE_DIR is "off")."""
    root = os.environ.get("SPFFO_CACHE_DIR") or os.path.join(os.path.expanduser("~"), ".cache", "spffo_jax")
    return None if root == "off" else os.path.join(root, "features")


def _save(path: str, features) -> None:
    # a kill mid-write, or two runs writing one cache entry at once, leave no half file
    atomic.write_bytes(path, serialization.msgpack_serialize(jax.device_get(features)))


def train_batch(pieces: Demonstrations, constraints: Sequence[cons.Constraint], out_dir=None,
                log: Callable[[str], None] | None = None) -> Batch:
    """make_batch of every piece with its constraint features, read from out_dir or the shared
    cache where either holds them. `log` hears how long a precompute took (it can be minutes)."""
    pre = [c for c in constraints if c.precompute is not None]
    batch = make_batch(pieces, np.arange(pieces.num_trajectories))
    if not pre:
        return with_features(batch, constraints)
    name = f"features-{digest(batch, constraints)}.msgpack"
    places = [os.path.join(d, name) for d in (out_dir, shared_dir()) if d is not None]
    found = next((p for p in places if os.path.exists(p)), None)
    if found is not None:
        with open(found, "rb") as f:
            features = jax.tree.map(jnp.asarray, serialization.msgpack_restore(f.read()))
        if log:
            log(f"constraint features read back from {found}")
        for p in places:  # the run's own copy, for a resume, and the shared one
            if p != found and not os.path.exists(p):
                _save(p, features)
        return batch._replace(features=features)
    if log:
        log(f"precomputing constraint features ({', '.join(c.name for c in pre)}) on "
            f"{pieces.num_trajectories} x {pieces.horizon} steps...")
    t0 = time.time()
    batch = with_features(batch, constraints)
    if log:
        log(f"precomputed constraint features in {time.time() - t0:.1f} s")
    if _is_dict_of_arrays(batch.features):
        for p in places:
            _save(p, batch.features)
    return batch
