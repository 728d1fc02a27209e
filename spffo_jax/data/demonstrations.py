"""Demonstration datasets: one container and one file format, checked by one validator
(``spffo_jax.data.validation``).

A dataset holds N padded trajectories of horizon T:

    obs     [N, T, obs_dim]  float (or integer, for tabular problems)
    act     [N, T, act_dim]  float (or integer, for tabular problems)
    mask    [N, T]           bool, True on valid steps; valid steps come first
    mode    [N, T]           int >= 0 or None: the hidden ground-truth mode, used only to
                             score option recovery and never given to learners
    reward  [N, T]           float or None
    meta    dict             JSON-serialisable (task, expert return, generator, seed, ...)

Validation policy
-----------------
* ``Demonstrations(...)`` stores what it is given and does not validate, so that code
  building datasets step by step is not fighting the checks. ``Demonstrations.create``
  converts its inputs to numpy and validates; ``load`` and ``save`` always validate.
* Padded steps (mask False) may hold anything, including nan: every value check
  (finite floats, mode >= 0) looks at valid steps only. Our generators pad with zeros.
* ``validate`` requires ``mask`` to be a bool array. ``create`` and ``load`` also accept
  an integer mask holding only 0 and 1 and convert it to bool, because many tools
  write masks as 0/1 integers; any other value, and float masks, are rejected.
* Errors are ``DataError`` with one message naming the field and the index of the first
  problem found, e.g. ``obs[2, 17, 0] is nan``.

File format: a single ``.npz`` (``numpy.savez``, no pickles) with one array per field
that is not None, plus ``meta_json``, the metadata as a JSON string. Minari datasets and
D4RL-style HDF5 files are read and written by ``spffo_jax.data.datasets`` (an optional extra);
``datasets.load_any`` takes any of the three from one ``--data`` string.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from typing import Any, NamedTuple

import numpy as np

from spffo_jax.atomic import atomic_write
from spffo_jax.data.validation import DataError, coerce_mask, validate

__all__ = ["DataError", "DemoBatch", "Demonstrations", "atomic_write", "load_or_exit"]

_FILE_FIELDS = ("obs", "act", "mask", "mode", "reward")
_REQUIRED_FILE_KEYS = ("obs", "act", "mask", "meta_json")


class DemoBatch(NamedTuple):
    """What a learner may see of a dataset, as JAX arrays (a pytree, so jit/vmap-able).

    ``mode`` is deliberately absent: it is the hidden variable learners must infer.
    """

    obs: Any  # [N, T, obs_dim]
    act: Any  # [N, T, act_dim]
    mask: Any  # [N, T] bool


@dataclasses.dataclass(frozen=True, eq=False)
class Demonstrations:
    """A padded batch of demonstrations; see the module docstring for fields and rules.

    Construct with ``Demonstrations.create(...)`` to validate; the plain constructor
    does not.
    """

    obs: np.ndarray
    act: np.ndarray
    mask: np.ndarray
    mode: np.ndarray | None = None
    reward: np.ndarray | None = None
    meta: dict = dataclasses.field(default_factory=dict)

    # ----------------------------------------------------------------- construction
    @classmethod
    def create(cls, obs, act, mask=None, mode=None, reward=None, meta=None) -> "Demonstrations":
        """Convert inputs to numpy arrays and validate. ``mask=None`` means all steps valid."""
        obs = np.asarray(obs)
        act = np.asarray(act)
        if mask is None:
            mask = np.ones(obs.shape[:2], dtype=bool)
        demos = cls(
            obs=obs,
            act=act,
            mask=coerce_mask(np.asarray(mask)),
            mode=None if mode is None else np.asarray(mode),
            reward=None if reward is None else np.asarray(reward),
            meta={} if meta is None else meta,
        )
        demos.validate()
        return demos

    # ------------------------------------------------------------------- properties
    @property
    def num_trajectories(self) -> int:
        """N: the number of trajectories."""
        return int(self.obs.shape[0])

    @property
    def horizon(self) -> int:
        """T: the padded length of every trajectory."""
        return int(self.obs.shape[1])

    @property
    def obs_dim(self) -> int:
        """The size of one observation."""
        return int(self.obs.shape[2])

    @property
    def act_dim(self) -> int:
        """The size of one action."""
        return int(self.act.shape[2])

    @property
    def lengths(self) -> np.ndarray:
        """int [N]: number of valid steps per trajectory."""
        return self.mask.sum(axis=1).astype(np.int64)

    def __repr__(self) -> str:
        # The dataclass default would print every array.
        return (
            f"Demonstrations(N={self.num_trajectories}, T={self.horizon}, "
            f"obs_dim={self.obs_dim}, act_dim={self.act_dim}, "
            f"mode={'yes' if self.mode is not None else 'no'}, "
            f"reward={'yes' if self.reward is not None else 'no'}, "
            f"task={self.meta.get('task')!r})"
        )

    # ------------------------------------------------------------------- validation
    def validate(self) -> "Demonstrations":
        """Raise DataError on the first problem found; return self if all is well."""
        validate(self)
        return self

    # ------------------------------------------------------------------------ views
    def arrays(self) -> dict[str, np.ndarray]:
        """The fields that are not None, as a name -> numpy array dict."""
        return {k: getattr(self, k) for k in _FILE_FIELDS if getattr(self, k) is not None}

    def to_jax(self) -> DemoBatch:
        """Learner-visible arrays as JAX arrays: floats as float32, integers as int32."""
        import jax.numpy as jnp  # lazy: numpy-only users (the dataset CLI) skip the jax import

        def convert(x):
            dtype = jnp.float32 if np.issubdtype(x.dtype, np.floating) else jnp.int32
            return jnp.asarray(x, dtype=dtype)

        return DemoBatch(obs=convert(self.obs), act=convert(self.act), mask=jnp.asarray(self.mask))

    def subset(self, indices) -> "Demonstrations":
        """Trajectories ``indices`` (int array, in the given order, or a bool [N] mask)."""
        n = self.num_trajectories
        idx = np.asarray(indices)
        if idx.dtype == bool:
            if idx.shape != (n,):
                raise DataError(f"subset: bool indices must have shape ({n},), got {idx.shape}")
            idx = np.flatnonzero(idx)
        if idx.ndim != 1 or not (idx.size == 0 or np.issubdtype(idx.dtype, np.integer)):
            raise DataError(f"subset: indices must be a 1-D integer array, got {idx.dtype} {idx.shape}")
        if idx.size == 0:
            raise DataError("subset: no trajectories selected")
        bad = np.flatnonzero((idx < -n) | (idx >= n))
        if bad.size:
            raise DataError(f"subset: indices[{bad[0]}] = {idx[bad[0]]} is out of range for {n} trajectories")
        fields = {k: getattr(self, k) for k in _FILE_FIELDS}
        return Demonstrations(**{k: None if x is None else x[idx] for k, x in fields.items()}, meta=dict(self.meta))

    def windows(self, length: int) -> "Demonstrations":
        """Every trajectory cut into consecutive pieces of ``length`` steps, each a trajectory of
        its own (the last piece of each padded with mask False); pieces without a valid step are
        dropped. More, shorter trajectories give more batches of Table 3's size per epoch; each
        piece starts its option chain afresh. Shapes [N', length, ...], N' <= N * ceil(T / length).
        """
        if isinstance(length, bool) or not isinstance(length, (int, np.integer)) or length < 1:
            raise DataError(f"windows: length must be a positive integer, got {length!r}")
        n, t = self.num_trajectories, self.horizon
        pieces = -(-t // length)
        pad = pieces * length - t

        def cut(x, fill):
            if x is None:
                return None
            widths = [(0, 0), (0, pad)] + [(0, 0)] * (x.ndim - 2)
            x = np.pad(x, widths, constant_values=fill)
            return x.reshape((n * pieces, length) + x.shape[2:])

        mask = cut(self.mask, False)
        keep = mask.any(axis=1)
        out = {k: cut(getattr(self, k), False if k == "mask" else 0) for k in _FILE_FIELDS}
        return Demonstrations(**{k: None if v is None else v[keep] for k, v in out.items()},
                              meta={**self.meta, "windows": {"length": int(length), "parent_num_trajectories": n}})

    def split_indices(self, test_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """Sorted (train, test) trajectory indices of a random disjoint split, deterministic given seed.

        The test set has round(test_fraction * N) trajectories, clipped to [1, N - 1]
        so both parts are non-empty; needs N >= 2 and 0 < test_fraction < 1. It is
        `fit_splits` without a test split: (train, validation) of fit_splits(test_fraction, 0, seed).
        """
        if not 0.0 < float(test_fraction) < 1.0:
            raise DataError(f"split: test_fraction must be in (0, 1), got {test_fraction}")
        train, held_out, _ = self.fit_splits(test_fraction, 0.0, seed)
        return train, held_out

    def fit_splits(self, validation_fraction: float, test_fraction: float,
                   seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sorted (train, validation, test) trajectory indices of a random disjoint split,
        deterministic given seed: what a fit trains on, what early stopping and the choice
        among restarts score, and what no selection sees (its reported test log-likelihood).

        Of one permutation, the first round(test_fraction * N) trajectories are the test split
        (none when test_fraction = 0, else clipped to [1, N - 2]), the next
        round(validation_fraction * N) the validation split (clipped to leave one for
        training), the rest the training split: the test split does not move with the
        validation fraction, and without one the validation split is the two-way split's.
        """
        n = self.num_trajectories
        vf, tf = float(validation_fraction), float(test_fraction)
        if not (0.0 < vf < 1.0 and 0.0 <= tf < 1.0 and vf + tf < 1.0):
            raise DataError(f"split: need 0 < validation_fraction, 0 <= test_fraction and their sum < 1, "
                            f"got {validation_fraction} and {test_fraction}")
        need = 3 if tf > 0 else 2
        if n < need:
            parts = "train/validation/test splits (test_fraction 0 holds no test split out)" if tf > 0 else \
                "a train/validation split"
            raise DataError(f"split: need at least {need} trajectories for {parts}, have {n}")
        n_test = int(np.clip(round(tf * n), 1, n - 2)) if tf > 0 else 0
        n_val = int(np.clip(round(vf * n), 1, n - n_test - 1))
        perm = np.random.default_rng(seed).permutation(n)
        return np.sort(perm[n_test + n_val:]), np.sort(perm[n_test:n_test + n_val]), np.sort(perm[:n_test])

    def split(self, test_fraction: float, seed: int) -> tuple["Demonstrations", "Demonstrations"]:
        """(train, test) datasets of `split_indices`; each keeps the original trajectory order
        and records the split in ``meta['split']``."""
        n = self.num_trajectories
        train_idx, test_idx = self.split_indices(test_fraction, seed)
        parts = []
        for part, idx in (("train", train_idx), ("test", test_idx)):
            sub = self.subset(idx)
            sub.meta["split"] = {"part": part, "test_fraction": float(test_fraction), "seed": int(seed),
                                 "parent_num_trajectories": n}
            parts.append(sub)
        return parts[0], parts[1]

    # --------------------------------------------------------------------------- io
    def save(self, path: str | os.PathLike, compress: bool = False) -> None:
        """Validate, then write one .npz at exactly ``path`` (zip-deflated if ``compress``), with
        ``atomic_write``: an error never leaves a half-written file nor clobbers an old one."""
        self.validate()
        meta_json = json.dumps(self.meta, allow_nan=False, sort_keys=True)

        def write(tmp):
            with open(tmp, "xb") as f:
                (np.savez_compressed if compress else np.savez)(f, meta_json=np.array(meta_json), **self.arrays())

        atomic_write(path, write)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Demonstrations":
        """Read a file written by ``save`` and validate it; DataError (prefixed by path) if bad."""
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise DataError(f"{path}: no such file")
        with open(path, "rb") as f:
            magic = f.read(4)
        if magic != b"PK\x03\x04":  # every .npz is a zip; np.load would try anything else as a pickle
            raise DataError(f"{path}: not a spffo-jax dataset ({_FORMATS})")
        try:
            with np.load(path, allow_pickle=False) as npz:
                contents = {k: npz[k] for k in npz.files}
        except Exception as e:  # a damaged archive, or an object array (numpy's advice: unpickle it)
            what = "holds an object array" if "pickle" in str(e) else f"is damaged ({type(e).__name__}: {e})"
            raise DataError(f"{path}: {what}; not a spffo-jax dataset ({_FORMATS})") from None
        for key in _REQUIRED_FILE_KEYS:
            if key not in contents:
                raise DataError(f"{path}: missing field '{key}' (file has {sorted(contents)})")
        raw = contents["meta_json"]
        if raw.shape != () or raw.dtype.kind != "U":
            raise DataError(f"{path}: meta_json must be a single JSON string, got {raw.dtype} {raw.shape}")
        try:
            meta = json.loads(str(raw))
        except json.JSONDecodeError as e:
            raise DataError(f"{path}: meta_json is not valid JSON ({e})") from None
        try:
            return cls.create(obs=contents["obs"], act=contents["act"], mask=contents["mask"],
                              mode=contents.get("mode"), reward=contents.get("reward"), meta=meta)
        except DataError as e:
            raise DataError(f"{path}: {e}") from None

    # Other formats (optional extras) live in spffo_jax.data.datasets, documented there.
    @classmethod
    def from_minari(cls, dataset, mode_key: str | None = None) -> "Demonstrations":
        """A Minari dataset (an id under MINARI_DATASETS_PATH, or a loaded one) read as demonstrations;
        `mode_key` names the per-step info holding a hidden mode (datasets.from_minari)."""
        return _datasets().from_minari(dataset, mode_key)

    @classmethod
    def from_hdf5(cls, path: str | os.PathLike, mode_key: str | None = None) -> "Demonstrations":
        """A D4RL-style HDF5 file (flat observations, actions, terminals, optional timeouts,
        rewards and infos/<mode_key>) cut into episodes (datasets.from_hdf5)."""
        return _datasets().from_hdf5(path, mode_key)

    def to_minari(self, dataset_id: str, mode_key: str = "mode", **create_kwargs):  # -> minari.MinariDataset
        """Write these demonstrations as the local Minari dataset `dataset_id`, the mode as
        infos/<mode_key>; returns the MinariDataset (datasets.to_minari)."""
        return _datasets().to_minari(self, dataset_id, mode_key, **create_kwargs)

    def to_hdf5(self, path: str | os.PathLike, mode_key: str = "mode") -> None:
        """Write a D4RL-style HDF5 file that `from_hdf5` reads back (datasets.to_hdf5)."""
        _datasets().to_hdf5(self, path, mode_key)


_FORMATS = "a .npz with obs, act, mask and meta_json; load_any also reads 'minari:<id>' and D4RL-style .hdf5/.h5"


def _datasets():
    from spffo_jax.data import datasets  # lazy: it imports this module, and needs the optional extras

    return datasets


def load_or_exit(spec: str | os.PathLike) -> Demonstrations:
    """``datasets.load_any`` (a .npz, ``minari:<id>`` or .hdf5) for CLIs: on DataError, or a
    missing optional package, print the message and exit with code 2."""
    try:
        return _datasets().load_any(spec)
    except (DataError, ImportError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None


def checksums(*paths: str | os.PathLike) -> dict[str, str | None]:
    """{file name: sha256 hex} of the dataset files a result was made from (None for one that is
    not there): what the run store keys a result's data by (spffo_jax/reporting/store.py)."""
    import hashlib

    out = {}
    for path in paths:
        h = None
        if os.path.exists(path):
            digest = hashlib.sha256()
            with open(path, "rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    digest.update(block)
            h = digest.hexdigest()
        out[os.path.basename(path)] = h
    return out
