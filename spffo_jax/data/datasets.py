"""Demonstrations in and out of the formats other tools write: Minari datasets and D4RL-style HDF5.

Both are optional extras (``pip install "spffo-jax[minari]"`` brings ``minari`` and ``h5py``);
the imports happen inside the functions, so the rest of the library never needs them.
``Demonstrations.from_minari`` / ``from_hdf5`` / ``to_minari`` / ``to_hdf5`` delegate here.

Conventions shared by the readers
---------------------------------
* Episodes become trajectories in the order the source holds them, padded with zeros to the
  longest (``mask`` True on the valid steps, which come first).
* ``mode_key`` names the per-step field holding the hidden mode (``mode``: never given to
  learners, only used to score option recovery); with ``mode_key=None`` the field our writers
  recorded is used, if any, and otherwise the dataset has no mode.
* Errors are ``DataError``s prefixed by the source (``minari:<id>`` or the file) naming the
  field and the episode or row of the first problem, raised before anything is written.

Round trips: our writers store the metadata, the horizon and whether there were rewards in
one JSON block (``spffo_jax``: a Minari metadata key, an HDF5 file attribute), so reading back
gives the same arrays, dtypes and metadata (padding comes back as zeros).
"""

from __future__ import annotations

import importlib
import json
import os
import shutil

import numpy as np

from spffo_jax.data.demonstrations import Demonstrations, atomic_write
from spffo_jax.data.validation import DataError, check_finite, first_true, fmt_index

_BLOCK = "spffo_jax"
_HINT = 'pip install "spffo-jax[minari]"'
# Minari's flat spaces and the dtype of what they hold; Discrete is one integer feature.
_FLAT_SPACES = ("Box", "MultiDiscrete", "MultiBinary")


def _require(module: str):
    try:
        return importlib.import_module(module)
    except ImportError:
        raise ImportError(f"reading or writing Minari/HDF5 datasets needs the optional package "
                          f"'{module}': {_HINT}") from None


# ------------------------------------------------------------------------- shared
def _assemble(where: str, pieces: dict, block: dict | None, meta: dict) -> Demonstrations:
    """Pad per-episode arrays (``pieces[field]`` a list, one [L, ...] array per episode) into a
    validated dataset; ``block`` is what our writer stored (meta, horizon, rewards or not)."""
    lengths = [len(a) for a in pieces["obs"]]
    horizon = max(lengths)
    if block is not None:
        meta = block.get("meta", meta)
        horizon = max(horizon, int(block.get("horizon", horizon)))
        if not block.get("reward", True):
            pieces.pop("reward", None)

    def pad(episodes):
        dtype = np.result_type(*{e.dtype for e in episodes})  # distinct dtypes: numpy 1.x takes <= 32 args
        out = np.zeros((len(episodes), horizon) + episodes[0].shape[1:], dtype)
        for i, e in enumerate(episodes):
            out[i, : len(e)] = e
        return out

    arrays = {k: pad(v) for k, v in pieces.items()}
    mask = np.arange(horizon)[None, :] < np.array(lengths)[:, None]
    try:
        return Demonstrations.create(mask=mask, meta=meta, **arrays)
    except DataError as e:
        raise DataError(f"{where}: {e}") from None


def _block(ds: Demonstrations, mode_key: str) -> str:
    return json.dumps({"meta": ds.meta, "horizon": ds.horizon, "reward": ds.reward is not None,
                       "mode_key": mode_key if ds.mode is not None else None}, allow_nan=False)


def _mode_values(where: str, name: str, m) -> np.ndarray:
    m = np.asarray(m)
    if m.ndim != 1:
        raise DataError(f"{where}: {name} must be 1-D (one mode per step), got shape {m.shape}")
    if m.dtype == bool:
        return m.astype(np.int64)
    if not np.issubdtype(m.dtype, np.integer):
        raise DataError(f"{where}: {name} must hold integers (the hidden mode), got {m.dtype}")
    i = first_true(m < 0)
    if i is not None:
        raise DataError(f"{where}: {name}{fmt_index(i)} is {m[i]}; modes must be >= 0")
    return m


def _finite(where: str, name: str, x: np.ndarray) -> None:
    try:
        check_finite(name, x)
    except DataError as e:
        raise DataError(f"{where}: {e}") from None


# ------------------------------------------------------------------------- Minari
def _flat(where: str, what: str, space) -> bool:
    """True if ``space`` is Discrete (one integer feature); DataError unless it is flat."""
    kind = type(space).__name__
    if kind == "Discrete":
        return True
    if kind in _FLAT_SPACES and len(space.shape) == 1:
        return False
    hint = " (record through gymnasium.wrappers.FlattenObservation)" if what == "observation" else ""
    raise DataError(f"{where}: the {what} space is {space}; spffo-jax needs a flat 1-D Box "
                    f"(or Discrete, MultiDiscrete, MultiBinary){hint}")


def _info(infos, key: str):
    """``infos[key]``, where ``key`` may be a path ``a/b`` into nested info dicts, or None."""
    node = infos or {}
    for part in key.split("/"):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


def from_minari(dataset, mode_key: str | None = None) -> Demonstrations:
    """A Minari dataset (a local dataset id under ``MINARI_DATASETS_PATH``, or a
    ``minari.MinariDataset``) as Demonstrations: observations (the first N of each episode's
    N+1), actions, rewards, and the hidden mode from the per-step info field ``mode_key``."""
    minari = _require("minari")
    if isinstance(dataset, str):
        where = f"minari:{dataset}"
        try:
            dataset = minari.load_dataset(dataset)
        except FileNotFoundError:
            root = minari.storage.get_dataset_path()
            raise DataError(f"{where}: no such local dataset under {root} (MINARI_DATASETS_PATH); "
                            f"spffo-jax never downloads: run `minari download {dataset}` first") from None
        except Exception as e:  # bad metadata, unsupported version: not a dataset we can read
            raise DataError(f"{where}: cannot read as a Minari dataset ({type(e).__name__}: {e})") from None
    elif isinstance(dataset, minari.MinariDataset):
        where = f"minari:{dataset.id}"
    else:
        raise DataError(f"from_minari: expected a dataset id or a minari.MinariDataset, got {type(dataset).__name__}")
    obs_discrete = _flat(where, "observation", dataset.observation_space)
    act_discrete = _flat(where, "action", dataset.action_space)
    raw = dataset.storage.metadata.get(_BLOCK)
    block = json.loads(raw) if isinstance(raw, str) else None
    key = mode_key if mode_key is not None else (block or {}).get("mode_key")

    pieces = {"obs": [], "act": [], "reward": []} | ({"mode": []} if key else {})
    ids = []
    for ep in dataset.iterate_episodes():
        n, at = len(ep), f"{where}: episode {ep.id}"
        obs, act = np.asarray(ep.observations), np.asarray(ep.actions)
        if n == 0:
            raise DataError(f"{at} has no steps")
        if obs.shape[0] != n + 1 or act.shape[0] != n:
            raise DataError(f"{at} has {obs.shape[0]} observations and {act.shape[0]} actions for "
                            f"{n} rewards (Minari stores N+1 observations for N actions)")
        obs = obs[:n].reshape(n, 1) if obs_discrete else obs[:n]
        act = act.reshape(n, 1) if act_discrete else act
        for name, x in (("observations", obs), ("actions", act), ("rewards", ep.rewards)):
            _finite(at, name, np.asarray(x))
        pieces["obs"].append(obs)
        pieces["act"].append(act)
        reward = np.asarray(ep.rewards)
        pieces["reward"].append(reward if np.issubdtype(reward.dtype, np.floating) else reward.astype(np.float64))
        if key:
            m = _info(ep.infos, key)
            if m is None:
                raise DataError(f"{at} has no info field '{key}' (its infos: {sorted(ep.infos or {})})")
            m = _mode_values(at, f"infos/{key}", m)
            # DataCollector records the reset's info too: N+1 entries aligned with the observations.
            if len(m) not in (n, n + 1):
                raise DataError(f"{at}: infos/{key} has {len(m)} entries for {n} steps (expected {n + 1} or {n})")
            pieces["mode"].append(m[:n])
        ids.append(int(ep.id))
    if not ids:
        raise DataError(f"{where}: the dataset has no episodes")
    env = dataset.env_spec
    meta = {"source": "minari", "dataset_id": dataset.id, "env_id": env.id if env is not None else None,
            "episode_ids": ids, "mode_key": key}
    return _assemble(where, pieces, block, meta)


def _space_of(x: np.ndarray, mask: np.ndarray):
    """A Box covering what ``x`` holds: unbounded for floats, the observed range for integers."""
    from gymnasium.spaces import Box

    if np.issubdtype(x.dtype, np.floating):
        return Box(-np.inf, np.inf, x.shape[2:], x.dtype)
    valid = x[mask]
    return Box(valid.min(axis=0), valid.max(axis=0), x.shape[2:], x.dtype)


def to_minari(ds: Demonstrations, dataset_id: str, mode_key: str = "mode", **create_kwargs):
    """Write ``ds`` as the local Minari dataset ``dataset_id`` through
    ``minari.create_dataset_from_buffers`` and return it (a ``minari.MinariDataset``).

    Each trajectory is an episode: its valid steps, N+1 observations (the last one repeated,
    as spffo-jax keeps no final observation), rewards (zeros if ``ds`` has none), no
    termination and a truncation at the last step, and the mode as the info field ``mode_key``
    (N+1 entries, like a DataCollector's). Spaces default to Boxes fitted to the data; pass
    ``observation_space``/``action_space``/``env`` and Minari's other arguments through.
    """
    minari = _require("minari")
    from minari.data_collector import EpisodeBuffer
    from minari.dataset.minari_dataset import parse_dataset_id

    ds.validate()
    where = f"minari:{dataset_id}"
    try:
        parse_dataset_id(dataset_id)
    except ValueError as e:
        raise DataError(f"{where}: {e}") from None
    path = minari.storage.get_dataset_path(dataset_id)
    if os.path.exists(path):
        raise DataError(f"{where}: a dataset with this id already exists at {path}")
    if "env" not in create_kwargs:
        create_kwargs.setdefault("observation_space", _space_of(ds.obs, ds.mask))
        create_kwargs.setdefault("action_space", _space_of(ds.act, ds.mask))
    buffers = []
    for i, n in enumerate(ds.lengths):
        steps, plus_one = np.s_[i, :n], np.s_[i, np.r_[0:n, n - 1]]  # N+1 entries: the last one twice
        buffers.append(EpisodeBuffer(
            id=i, observations=ds.obs[plus_one], actions=ds.act[steps],
            rewards=ds.reward[steps] if ds.reward is not None else np.zeros(n),
            terminations=np.zeros(n, bool), truncations=np.arange(n) == n - 1,
            infos={mode_key: ds.mode[plus_one]} if ds.mode is not None else None))
    try:
        out = minari.create_dataset_from_buffers(dataset_id, buffers, **create_kwargs)
        out.storage.update_metadata({_BLOCK: _block(ds, mode_key)})
    except BaseException:
        shutil.rmtree(path, ignore_errors=True)  # it did not exist before: leave nothing half-made
        raise
    return out


# --------------------------------------------------------------------------- HDF5
_HDF5_LAYOUT = "observations [M, ds], actions [M, da], terminals [M] and optionally timeouts, rewards, infos/<key>"


def from_hdf5(path: str | os.PathLike, mode_key: str | None = None) -> Demonstrations:
    """A D4RL-style HDF5 file (flat arrays of M steps, ``_HDF5_LAYOUT``) as Demonstrations: an
    episode ends at each step where ``terminals | timeouts``; a trailing unfinished piece is an
    episode too. ``timeouts`` may be absent (older D4RL files); ``mode_key`` reads ``infos/<key>``."""
    h5py = _require("h5py")
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise DataError(f"{path}: no such file")
    try:
        f = h5py.File(path, "r")
    except OSError:
        raise DataError(f"{path}: not an HDF5 file (a D4RL-style dataset holds {_HDF5_LAYOUT})") from None
    with f:
        raw = f.attrs.get(_BLOCK)
        block = json.loads(raw) if isinstance(raw, (str, bytes)) else None
        key = mode_key if mode_key is not None else (block or {}).get("mode_key")
        names = ["observations", "actions", "terminals", "timeouts", "rewards"] + ([f"infos/{key}"] if key else [])
        flat = {}
        for name in names:
            node = f.get(name)
            if node is None and name not in ("timeouts", "rewards"):
                raise DataError(f"{path}: missing field '{name}' (file has {sorted(f.keys())}; "
                                f"the layout is {_HDF5_LAYOUT})")
            if node is not None:
                if not isinstance(node, h5py.Dataset):
                    raise DataError(f"{path}: '{name}' is a group, not an array")
                flat[name] = np.asarray(node[()])
    return _split(path, flat, key, block)


def _split(path: str, flat: dict, key: str | None, block: dict | None) -> Demonstrations:
    obs, act = flat["observations"], flat["actions"]
    act = act[:, None] if act.ndim == 1 else act  # discrete actions are often stored 1-D
    if obs.ndim != 2 or act.ndim != 2:
        bad = "observations" if obs.ndim != 2 else "actions"
        raise DataError(f"{path}: {bad} must be 2-D [M, dim], got shape {flat[bad].shape}")
    m = obs.shape[0]
    if m == 0:
        raise DataError(f"{path}: observations has no rows")
    for name, x in flat.items():
        if x.shape[:1] != (m,):
            raise DataError(f"{path}: {name} has shape {x.shape} but observations has {m} rows (one row per step)")
        if name != "observations" and name != "actions" and x.ndim != 1:
            raise DataError(f"{path}: {name} must be 1-D [M], got shape {x.shape}")
        _finite(path, name, x)
    ends = np.zeros(m, bool)
    for name in ("terminals", "timeouts"):
        if name in flat:
            x = flat[name]
            bad = first_true(~np.isin(x, (0, 1))) if x.dtype != bool else None
            if bad is not None:
                raise DataError(f"{path}: {name}{fmt_index(bad)} is {x[bad]}; it must be bool (or 0/1)")
            ends |= x.astype(bool)
    pieces = {"obs": obs, "act": act}
    if "rewards" in flat:
        r = flat["rewards"]
        pieces["reward"] = r if np.issubdtype(r.dtype, np.floating) else r.astype(np.float64)
    if key:
        pieces["mode"] = _mode_values(path, f"infos/{key}", flat[f"infos/{key}"])
    # Episode e holds rows starts[e] .. stops[e]-1; the last end (or M) closes the final one.
    stops = np.flatnonzero(ends) + 1
    stops = np.append(stops, m) if stops.size == 0 or stops[-1] != m else stops
    starts = np.concatenate([[0], stops[:-1]])
    split = {k: [v[s:e] for s, e in zip(starts, stops)] for k, v in pieces.items()}
    meta = {"source": "hdf5", "file": os.path.basename(path), "mode_key": key}
    return _assemble(path, split, block, meta)


def to_hdf5(ds: Demonstrations, path: str | os.PathLike, mode_key: str = "mode") -> None:
    """Write ``ds`` in the D4RL layout, atomically (like ``Demonstrations.save``): the valid steps
    of every trajectory one after another, ``timeouts`` True at each trajectory's last step and
    ``terminals`` all False (a spffo-jax dataset does not say why an episode ended), ``rewards``
    and ``infos/<mode_key>`` where ``ds`` has them."""
    h5py = _require("h5py")
    ds.validate()
    last = np.zeros_like(ds.mask)
    last[np.arange(ds.num_trajectories), ds.lengths - 1] = True

    def write(tmp):
        with h5py.File(tmp, "w-") as f:
            f.create_dataset("observations", data=ds.obs[ds.mask])
            f.create_dataset("actions", data=ds.act[ds.mask])
            f.create_dataset("terminals", data=np.zeros(int(ds.mask.sum()), bool))
            f.create_dataset("timeouts", data=last[ds.mask])
            if ds.reward is not None:
                f.create_dataset("rewards", data=ds.reward[ds.mask])
            if ds.mode is not None:
                f.create_dataset(f"infos/{mode_key}", data=ds.mode[ds.mask])
            f.attrs[_BLOCK] = _block(ds, mode_key)

    atomic_write(path, write)


# ---------------------------------------------------------------------- dispatch
def load_any(spec: str | os.PathLike, mode_key: str | None = None) -> Demonstrations:
    """One entry point for a ``--data`` argument: ``minari:<id>`` is a local Minari dataset, a
    path ending in ``.hdf5``/``.h5`` a D4RL-style file, anything else a spffo-jax ``.npz``. For
    the first two a ``?mode=<key>`` suffix (or ``mode_key``) names the per-step field holding
    the hidden mode. Bad input is a one-line DataError; a missing optional package, ImportError."""
    spec = os.fspath(spec)
    head, sep, key = spec.rpartition("?mode=")
    if sep:
        if not key:
            raise DataError(f"{spec}: '?mode=' needs a key (the info field holding the hidden mode)")
        spec, mode_key = head, key
    if spec.startswith("minari:"):
        return from_minari(spec[len("minari:"):], mode_key)
    if spec.lower().endswith((".hdf5", ".h5")):
        return from_hdf5(spec, mode_key)
    if mode_key is not None:
        raise DataError(f"{spec}: a .npz carries its own mode field; a mode key is for Minari and HDF5 sources")
    return Demonstrations.load(spec)
