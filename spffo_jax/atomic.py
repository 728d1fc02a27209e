"""Files written whole or not at all: the one writer of every checkpoint, card, cache and log
that a kill, an error or a second process writing the same path must never leave half-written."""

from __future__ import annotations

import os
import secrets


def atomic_write(path: str | os.PathLike, write) -> None:
    """``write(tmp)`` to a new file beside ``path``, synced, then renamed over ``path``: an error
    never leaves a half-written file (nor clobbers an existing one). Parents are created."""
    path = os.fspath(path)
    parent = os.path.dirname(os.path.abspath(path))
    os.makedirs(parent, exist_ok=True)
    # Same directory so the rename is atomic; a fresh name per writer (not `path + ".tmp"`) so two
    # processes writing one path at once (a shared feature cache) never write into each other's
    # file; not mkstemp, so the file gets the usual umask permissions rather than mkstemp's 0600.
    tmp = os.path.join(parent, f".{os.path.basename(path)}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        write(tmp)
        with open(tmp, "rb+") as f:  # the data on disk before the rename makes it visible
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """``data`` as the file at ``path``, atomically (``atomic_write``)."""
    def write(tmp):
        with open(tmp, "wb") as f:
            f.write(data)

    atomic_write(path, write)


def write_text(path: str | os.PathLike, text: str) -> None:
    """``text`` as the file at ``path``, atomically (``atomic_write``)."""
    write_bytes(path, text.encode())
