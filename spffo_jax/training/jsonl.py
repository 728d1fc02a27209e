"""The JSON-lines logs a run appends to (metrics.jsonl, eval.jsonl), as a resume reads them.

A kill can cut the last line mid-write: that line is dropped, with a warning. A bad line
anywhere else is damage, not a kill, and an error. The rows a resume keeps are written to a
new file that then replaces the old one (spffo_jax.atomic), so a second kill during the
rewrite leaves the old log whole.
"""

from __future__ import annotations

import json
import os
import warnings
from typing import Callable

from spffo_jax import atomic


def read(path: str | os.PathLike) -> list[dict]:
    """The rows of the log at `path` ([] if it does not exist), a cut last line dropped."""
    if not os.path.exists(path):
        return []
    with open(path) as f:
        lines = f.read().splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    rows = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            if number < len(lines):
                raise ValueError(f"{path}: line {number} is not JSON (only a last line cut by a kill is dropped)") \
                    from None
            warnings.warn(f"{path}: dropped its last line, cut by a kill: {line[:60]!r}", stacklevel=2)
    return rows


def write(path: str | os.PathLike, rows: list[dict]) -> None:
    """`rows` as the log at `path`, through a temporary file that replaces it."""
    atomic.write_text(path, "".join(json.dumps(row) + "\n" for row in rows))


def keep(path: str | os.PathLike, wanted: Callable[[dict], bool]) -> list[dict]:
    """The rows of the log at `path` that `wanted` accepts; the log rewritten to hold only them."""
    rows = [row for row in read(path) if wanted(row)]
    if os.path.exists(path):
        write(path, rows)
    return rows
