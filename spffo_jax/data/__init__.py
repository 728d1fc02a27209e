"""Demonstrations: the container and its file format (demonstrations.py), the validator
(validation.py), Minari and HDF5 readers and writers (datasets.py, an optional extra), the
generated problems (synthetic.py) and the `spffo demos` command (demos.py).

The container's names are importable from here (``from spffo_jax.data import Demonstrations``),
loaded on first use so that importing a submodule stays as cheap as the submodule itself.
"""

from spffo_jax._lazy import exports

_EXPORTS = {
    "DemoBatch": "demonstrations",
    "Demonstrations": "demonstrations",
    "atomic_write": "demonstrations",
    "checksums": "demonstrations",
    "load_or_exit": "demonstrations",
    "DataError": "validation",
    "coerce_mask": "validation",
    "validate": "validation",
}
__getattr__, __dir__, __all__ = exports(__name__, _EXPORTS, globals())
