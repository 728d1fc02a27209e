"""Demonstrations: the container and its file format (demonstrations.py), the validator
(validation.py), Minari and HDF5 readers and writers (datasets.py, an optional extra), the
generated problems (synthetic.py) and the `spffo demos` command (demos.py).

The container's names are importable from here (``from spffo_jax.data import Demonstrations``),
loaded on first use so that importing a submodule stays as cheap as the submodule itself.
"""

import importlib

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
__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
