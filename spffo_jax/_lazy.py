"""Subpackages that re-export their modules' public names, each module loaded on first use.

A package's ``__init__`` stays light this way (importing ``spffo_jax.spffo.models`` does not
load the fit, the policy and the rest), and eager re-exports would close import cycles
(``training.result`` -> ``spffo.models`` -> ``spffo/__init__`` -> ``api`` -> ``training.result``).
"""

from __future__ import annotations

import importlib
from typing import Callable


def exports(package: str, homes: dict[str, str], namespace: dict) -> tuple[Callable, Callable, list[str]]:
    """(``__getattr__``, ``__dir__``, ``__all__``) for ``package``: ``homes`` maps each public
    name to the submodule that defines it; a name is looked up once, then kept in ``namespace``
    (the package's globals)."""

    def __getattr__(name):
        if name not in homes:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f"{package}.{homes[name]}"), name)
        namespace[name] = value
        return value

    def __dir__():
        return sorted(set(namespace) | set(homes))

    return __getattr__, __dir__, sorted(homes)
