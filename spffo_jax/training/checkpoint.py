"""Orbax checkpoints of a fit's host-loop state (train states of all seeds, early-stopping record)."""

from __future__ import annotations

import os

import jax
import numpy as np
import orbax.checkpoint as ocp


def _empty(x) -> bool:
    return getattr(x, "size", 1) == 0


def _storable(tree):
    """Orbax refuses zero-size arrays, which a state may hold (an MJX env state's `act` where no
    actuator has an activation): each is stored as one element of its dtype and restored to its
    empty shape from the template. Trees without one are stored exactly as before."""
    return jax.tree.map(lambda x: np.zeros((1,), x.dtype) if _empty(x) else x, tree)


class Checkpointer:
    """Keeps the last `max_to_keep` checkpoints under `directory`, one per saved epoch."""

    def __init__(self, directory: str | os.PathLike, max_to_keep: int = 2):
        self._manager = ocp.CheckpointManager(
            os.path.abspath(directory), options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
        )

    def latest(self) -> int | None:
        return self._manager.latest_step()

    def save(self, epoch: int, tree) -> None:
        if self._manager.latest_step() == epoch:
            return
        self._manager.save(epoch, args=ocp.args.StandardSave(_storable(tree)))
        # Finish writing before the run can be killed at the next chunk: a resume must find it whole.
        self._manager.wait_until_finished()

    def restore(self, like):
        """Restore the latest checkpoint into the structure (and dtypes) of `like`."""
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, _storable(like))
        restored = self._manager.restore(self._manager.latest_step(), args=ocp.args.StandardRestore(abstract))
        return jax.tree.map(lambda r, x: np.zeros(x.shape, x.dtype) if _empty(x) else r, restored, like)

    def close(self) -> None:
        self._manager.close()
