"""The validator of demonstration data: each check raises a ``DataError`` naming the field and the
index of the first problem; the value checks look at valid steps only (padding may hold anything). The policy (what
is checked when) is in ``spffo_jax.data.demonstrations``'s docstring; ``spffo_jax.data.datasets`` uses the same
checks on what it reads from Minari and HDF5."""

from __future__ import annotations

import json
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from spffo_jax.data.demonstrations import Demonstrations


class DataError(ValueError):
    """Bad demonstration data; the message names the field and index of the problem."""


def coerce_mask(mask: np.ndarray) -> np.ndarray:
    """Accept a 0/1 integer mask as bool; leave anything else for ``validate`` to reject."""
    if mask.dtype == bool or not np.issubdtype(mask.dtype, np.integer):
        return mask
    bad = np.argwhere((mask != 0) & (mask != 1))
    if bad.size:
        i = tuple(int(v) for v in bad[0])
        raise DataError(f"mask{fmt_index(i)} is {mask[i]}; an integer mask may hold only 0 and 1")
    return mask.astype(bool)


def fmt_index(index) -> str:
    return "[" + ", ".join(str(int(i)) for i in index) + "]"


def first_true(bad: np.ndarray):
    """Index tuple of the first True of ``bad`` in C order, or None."""
    flat = np.flatnonzero(bad)
    return None if flat.size == 0 else np.unravel_index(flat[0], bad.shape)


def _check_array(name: str, x, ndim: int) -> None:
    if not isinstance(x, np.ndarray):
        raise DataError(f"{name} must be a numpy array, got {type(x).__name__}")
    if x.ndim != ndim:
        layout = "[N, T, dim]" if ndim == 3 else "[N, T]"
        raise DataError(f"{name} must be {ndim}-D {layout}, got shape {x.shape}")


def check_finite(name: str, x: np.ndarray, mask: np.ndarray | None = None) -> None:
    """First non-finite value of ``x`` on a valid step ([N, T] mask; None: every entry)."""
    if not np.issubdtype(x.dtype, np.floating):
        return  # integers are always finite
    valid = True if mask is None else mask if x.ndim == 2 else mask[:, :, None]
    i = first_true(~np.isfinite(x) & valid)
    if i is not None:
        raise DataError(f"{name}{fmt_index(i)} is {x[i]} on a valid step; values must be finite")


def validate(d: Demonstrations) -> None:
    """Raise DataError on the first problem of ``d`` (the policy is in ``spffo_jax.data.demonstrations``'s docstring)."""
    # Structure first, so that the value checks below can index safely.
    fields = [("obs", d.obs, 3), ("act", d.act, 3), ("mask", d.mask, 2)]
    fields += [(n, x, 2) for n, x in (("mode", d.mode), ("reward", d.reward)) if x is not None]
    for name, x, ndim in fields:
        _check_array(name, x, ndim)
    n, t = d.obs.shape[:2]
    if n < 1:
        raise DataError(f"obs.shape[0] = {n}: need at least one trajectory")
    if t < 1:
        raise DataError(f"obs.shape[1] = {t}: need at least one time step")
    for name, x, _ in fields[1:]:
        for axis, (want, what) in enumerate(((n, "N"), (t, "T"))):
            if x.shape[axis] != want:
                raise DataError(
                    f"{name}.shape[{axis}] = {x.shape[axis]} but obs.shape[{axis}] = {want} "
                    f"({what} must agree across fields)"
                )
    for name, x in (("obs", d.obs), ("act", d.act)):
        if x.shape[2] < 1:
            raise DataError(f"{name}.shape[2] = 0: need at least one feature")
        if x.dtype == bool or not np.issubdtype(x.dtype, np.number) or np.iscomplexobj(x):
            raise DataError(f"{name} must have a real numeric dtype (float, or integer for tabular), got {x.dtype}")
    if d.mask.dtype != bool:
        raise DataError(f"mask must be bool (create/load accept 0/1 integers), got {d.mask.dtype}")
    if d.mode is not None and not np.issubdtype(d.mode.dtype, np.integer):
        raise DataError(f"mode must have an integer dtype, got {d.mode.dtype}")
    if d.reward is not None and not np.issubdtype(d.reward.dtype, np.floating):
        raise DataError(f"reward must have a float dtype, got {d.reward.dtype}")

    # Mask: a prefix of valid steps, at least one per trajectory.
    empty = ~d.mask.any(axis=1)
    rises = ~d.mask[:, :-1] & d.mask[:, 1:]  # False at t then True at t+1
    bad = np.flatnonzero(empty | rises.any(axis=1))
    if bad.size:  # report the earliest trajectory with either problem
        i = int(bad[0])
        if empty[i]:
            raise DataError(f"mask[{i}] has no valid step; every trajectory needs at least one")
        s = int(np.argmax(rises[i]))
        raise DataError(
            f"mask[{i}]: valid steps must come first (True...True then False...False), "
            f"found False at t={s} then True at t={s + 1}"
        )

    # Values, on valid steps only: padding may hold anything.
    if d.mode is not None:
        i = first_true((d.mode < 0) & d.mask)
        if i is not None:
            raise DataError(f"mode{fmt_index(i)} is {d.mode[i]} on a valid step; modes must be >= 0")
    check_finite("obs", d.obs, d.mask)
    check_finite("act", d.act, d.mask)
    if d.reward is not None:
        check_finite("reward", d.reward, d.mask)

    validate_meta(d.meta)


def validate_meta(meta) -> None:
    if not isinstance(meta, dict):
        raise DataError(f"meta must be a dict, got {type(meta).__name__}")
    for key, value in meta.items():
        if not isinstance(key, str):
            raise DataError(f"meta key {key!r} must be a string (JSON object keys are strings)")
        try:
            # allow_nan=False: NaN/Infinity are not JSON and other tools would choke on them.
            json.dumps(value, allow_nan=False)
        except (TypeError, ValueError) as e:
            raise DataError(f"meta[{key!r}] is not JSON-serialisable ({type(value).__name__}: {e})") from None
