"""Silence two start-up messages a user cannot act on, and nothing else.

* mujoco-mjx prints "Failed to import warp: ..." and "Failed to import mujoco_warp: ..." when
  the optional NVIDIA Warp backend is absent (we use the JAX backend);
* Brax warns, on every MJCF load, that its own pipelines are not actively maintained (we use
  its env classes on MJX, the maintained engine it points to).

Both are matched by their exact text; any other output of the import passes through.
"""

from __future__ import annotations

import contextlib
import io
import sys
import warnings

_WARP_LINES = ("Failed to import warp:", "Failed to import mujoco_warp:")
BRAX_MAINTENANCE = r"Brax System, piplines and environments are not actively being maintained"


def install() -> None:
    warnings.filterwarnings("ignore", message=BRAX_MAINTENANCE, category=UserWarning)
    if "mujoco.mjx" in sys.modules:
        return
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        import mujoco.mjx  # noqa: F401
    for line in buffer.getvalue().splitlines(keepends=True):
        if not line.startswith(_WARP_LINES):
            sys.stdout.write(line)
