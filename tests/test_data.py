"""Specification of spffo_jax.data: file round trip, validation messages, atomic save, splits."""

import json
import os
import pickle

import numpy as np
import pytest

from spffo_jax.data import DataError, Demonstrations, demonstrations as data_mod, load_or_exit

N, T, DS, DA = 3, 5, 2, 1
LENGTHS = (5, 3, 1)


def raw(**overrides):
    """Valid keyword arguments for Demonstrations, with ``overrides`` replacing fields."""
    rng = np.random.default_rng(0)
    mask = np.arange(T)[None, :] < np.array(LENGTHS)[:, None]
    fields = dict(
        obs=rng.normal(size=(N, T, DS)),
        act=rng.normal(size=(N, T, DA)).astype(np.float32),
        mask=mask,
        mode=rng.integers(0, 3, size=(N, T)).astype(np.int32),
        reward=rng.normal(size=(N, T)),
        meta={"task": "unit", "seed": 0, "expert_return": [1.0, 0.5]},
    )
    fields.update(overrides)
    return fields


def make(**overrides) -> Demonstrations:
    return Demonstrations(**raw(**overrides))


def assert_same(a: Demonstrations, b: Demonstrations):
    for name in ("obs", "act", "mask", "mode", "reward"):
        x, y = getattr(a, name), getattr(b, name)
        if x is None or y is None:
            assert x is None and y is None, name
            continue
        assert x.dtype == y.dtype, name
        np.testing.assert_array_equal(x, y, err_msg=name)
    assert a.meta == b.meta


# ---------------------------------------------------------------------- round trip
def test_save_load_round_trip_is_exact(tmp_path):
    d = Demonstrations.create(**raw())
    path = tmp_path / "nested" / "dir" / "demos.npz"  # parents are created
    d.save(path)
    assert_same(Demonstrations.load(path), d)
    assert sorted(os.listdir(path.parent)) == ["demos.npz"]  # no temp file left behind


def test_round_trip_without_optional_fields(tmp_path):
    d = Demonstrations.create(**raw(mode=None, reward=None, meta={}))
    d.save(tmp_path / "d.npz")
    back = Demonstrations.load(tmp_path / "d.npz")
    assert back.mode is None and back.reward is None and back.meta == {}
    assert_same(back, d)


def test_integer_tabular_obs_and_act_round_trip(tmp_path):
    d = Demonstrations.create(**raw(obs=np.zeros((N, T, 1), np.int64), act=np.ones((N, T, 1), np.int32)))
    d.save(tmp_path / "tab.npz")
    assert_same(Demonstrations.load(tmp_path / "tab.npz"), d)


def test_padded_steps_may_hold_anything(tmp_path):
    obs = raw()["obs"].copy()
    obs[2, 1:] = np.nan  # trajectory 2 has length 1: steps 1.. are padding
    mode = raw()["mode"].copy()
    mode[1, 3:] = -1
    d = Demonstrations.create(**raw(obs=obs, mode=mode))
    d.save(tmp_path / "pad.npz")
    back = Demonstrations.load(tmp_path / "pad.npz")
    np.testing.assert_array_equal(back.obs, obs)  # nan compares equal here


def test_properties():
    d = make()
    assert (d.num_trajectories, d.horizon, d.obs_dim, d.act_dim) == (N, T, DS, DA)
    np.testing.assert_array_equal(d.lengths, LENGTHS)
    assert d.lengths.dtype.kind == "i"


def test_create_defaults_mask_to_all_valid():
    d = Demonstrations.create(obs=np.zeros((2, 4, 1)), act=np.zeros((2, 4, 1)))
    assert d.mask.dtype == bool and d.mask.all()
    assert d.mode is None and d.meta == {}


def test_plain_constructor_does_not_validate_but_create_does():
    bad = raw(obs=np.zeros((N, T)))
    Demonstrations(**bad)  # documented: no validation here
    with pytest.raises(DataError):
        Demonstrations(**bad).validate()
    with pytest.raises(DataError):
        Demonstrations.create(**bad)


def test_to_jax_exposes_learner_view_only():
    batch = make().to_jax()
    assert set(batch._fields) == {"obs", "act", "mask"}  # the hidden mode must not leak
    assert batch.obs.dtype == np.float32 and batch.act.dtype == np.float32
    assert batch.mask.dtype == bool
    np.testing.assert_allclose(np.asarray(batch.obs), make().obs.astype(np.float32))


# ---------------------------------------------------------------------- validation
def _prefix_violation():
    mask = np.zeros((4, 8), bool)
    mask[:, :3] = True
    mask[3, 6] = True  # False at t=5 (and 3, 4) then True at t=6
    return mask


def _bad_value(field, index, value):
    arr = raw()[field].copy()
    arr[index] = value
    return {field: arr}


BAD = {
    # name: (overrides, substrings the message must contain)
    "obs_not_3d": (dict(obs=np.zeros((N, T))), ["obs must be 3-D", "(3, 5)"]),
    "act_not_3d": (dict(act=np.zeros((N, T, 1, 1))), ["act must be 3-D"]),
    "mask_not_2d": (dict(mask=np.ones((N, T, 1), bool)), ["mask must be 2-D"]),
    "mode_not_2d": (dict(mode=np.zeros(N, np.int32)), ["mode must be 2-D"]),
    "reward_not_2d": (dict(reward=np.zeros((N, T, 1))), ["reward must be 2-D"]),
    "not_an_array": (dict(act=[[[0.0]]]), ["act must be a numpy array"]),
    "no_trajectories": (
        dict(obs=np.zeros((0, T, DS)), act=np.zeros((0, T, DA)), mask=np.zeros((0, T), bool), mode=None, reward=None),
        ["obs.shape[0] = 0"],
    ),
    "no_steps": (
        dict(obs=np.zeros((N, 0, DS)), act=np.zeros((N, 0, DA)), mask=np.zeros((N, 0), bool), mode=None, reward=None),
        ["obs.shape[1] = 0"],
    ),
    "act_N_differs": (dict(act=np.zeros((2, T, DA))), ["act.shape[0] = 2 but obs.shape[0] = 3"]),
    "mask_T_differs": (dict(mask=np.ones((N, 4), bool)), ["mask.shape[1] = 4 but obs.shape[1] = 5"]),
    "mode_N_differs": (dict(mode=np.zeros((4, T), np.int32)), ["mode.shape[0] = 4 but obs.shape[0] = 3"]),
    "reward_T_differs": (dict(reward=np.zeros((N, 6))), ["reward.shape[1] = 6 but obs.shape[1] = 5"]),
    "obs_no_features": (dict(obs=np.zeros((N, T, 0))), ["obs.shape[2] = 0"]),
    "obs_bool": (dict(obs=np.zeros((N, T, DS), bool)), ["obs must have a real numeric dtype", "bool"]),
    "obs_strings": (dict(obs=np.full((N, T, DS), "x")), ["obs must have a real numeric dtype"]),
    "act_complex": (dict(act=np.zeros((N, T, DA), complex)), ["act must have a real numeric dtype"]),
    "mask_float": (dict(mask=np.ones((N, T))), ["mask must be bool", "float64"]),
    "mode_float": (dict(mode=np.zeros((N, T))), ["mode must have an integer dtype"]),
    "reward_int": (dict(reward=np.zeros((N, T), int)), ["reward must have a float dtype"]),
    "mode_negative": (_bad_value("mode", (0, 3), -1), ["mode[0, 3] is -1", ">= 0"]),
    "obs_nan": (_bad_value("obs", (2, 0, 1), np.nan), ["obs[2, 0, 1] is nan"]),
    "act_inf": (_bad_value("act", (0, 4, 0), np.inf), ["act[0, 4, 0] is inf"]),
    "reward_neg_inf": (_bad_value("reward", (1, 2), -np.inf), ["reward[1, 2] is -inf"]),
    "mask_not_prefix": (
        dict(obs=np.zeros((4, 8, 1)), act=np.zeros((4, 8, 1)), mask=_prefix_violation(), mode=None, reward=None),
        ["mask[3]: valid steps must come first (True...True then False...False), found False at t=5 then True at t=6"],
    ),
    "empty_trajectory": (
        dict(mask=np.array([[1, 1, 1, 1, 1], [1, 0, 0, 0, 0], [0, 0, 0, 0, 0]], bool)),
        ["mask[2] has no valid step"],
    ),
    "meta_not_dict": (dict(meta=[("task", "x")]), ["meta must be a dict", "list"]),
    "meta_value_array": (dict(meta={"task": "x", "goals": np.zeros(2)}), ["meta['goals'] is not JSON-serialisable"]),
    "meta_value_numpy_scalar": (dict(meta={"seed": np.int64(3)}), ["meta['seed'] is not JSON-serialisable"]),
    "meta_value_nan": (dict(meta={"expert_return": float("nan")}), ["meta['expert_return'] is not JSON-serialisable"]),
    "meta_key_not_str": (dict(meta={1: "a"}), ["meta key 1 must be a string"]),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_validation_rejects_with_field_and_index(case):
    overrides, expected = BAD[case]
    with pytest.raises(DataError) as err:
        make(**overrides).validate()
    for s in expected:
        assert s in str(err.value), f"{s!r} not in {str(err.value)!r}"


def test_data_error_is_a_value_error():
    assert issubclass(DataError, ValueError)


def test_reports_first_problem_found():
    obs = raw()["obs"].copy()
    obs[1, 2, 0] = np.nan
    obs[0, 4, 1] = np.inf  # earlier in C order: this one is reported
    with pytest.raises(DataError, match=r"^obs\[0, 4, 1\] is inf"):
        make(obs=obs).validate()
    # Structure before values: the shape problem wins over the nan.
    with pytest.raises(DataError, match=r"^act\.shape\[1\]"):
        make(obs=obs, act=np.zeros((N, 2, DA))).validate()
    # The earliest bad trajectory wins, whichever the mask problem.
    mask = np.array([[1, 0, 1, 0, 0], [0, 0, 0, 0, 0], [1, 0, 0, 0, 0]], bool)
    with pytest.raises(DataError, match=r"^mask\[0\]: .* found False at t=1 then True at t=2"):
        make(mask=mask).validate()


def test_mode_negative_only_on_padding_is_fine():
    mode = raw()["mode"].copy()
    mode[2, 1:] = -1  # trajectory 2 has length 1
    make(mode=mode).validate()


def test_integer_mask_of_zeros_and_ones_is_converted():
    d = Demonstrations.create(**raw(mask=raw()["mask"].astype(np.int8)))
    assert d.mask.dtype == bool
    np.testing.assert_array_equal(d.lengths, LENGTHS)


def test_integer_mask_with_other_values_is_rejected():
    mask = raw()["mask"].astype(int)
    mask[1, 2] = 2
    with pytest.raises(DataError, match=r"mask\[1, 2\] is 2"):
        Demonstrations.create(**raw(mask=mask))


# ---------------------------------------------------------------------------- load
def _write_npz(path, **arrays):
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def _file_arrays(**overrides):
    f = {k: v for k, v in raw().items() if k != "meta"}
    f["meta_json"] = np.array(json.dumps({"task": "unit"}))
    f.update(overrides)
    return {k: v for k, v in f.items() if v is not None}


def test_load_missing_file(tmp_path):
    with pytest.raises(DataError, match="no such file"):
        Demonstrations.load(tmp_path / "nope.npz")


@pytest.mark.parametrize("field", ["obs", "act", "mask", "meta_json"])
def test_load_missing_field(tmp_path, field):
    path = tmp_path / "d.npz"
    _write_npz(path, **_file_arrays(**{field: None}))
    with pytest.raises(DataError, match=f"missing field '{field}'"):
        Demonstrations.load(path)


def test_load_bad_json(tmp_path):
    path = tmp_path / "d.npz"
    _write_npz(path, **_file_arrays(meta_json=np.array("{'task': 1")))
    with pytest.raises(DataError, match="meta_json is not valid JSON"):
        Demonstrations.load(path)


def test_load_json_that_is_not_an_object(tmp_path):
    path = tmp_path / "d.npz"
    _write_npz(path, **_file_arrays(meta_json=np.array("[1, 2]")))
    with pytest.raises(DataError, match="meta must be a dict"):
        Demonstrations.load(path)


NOT_OURS = ("not a spffo-jax dataset (a .npz with obs, act, mask and meta_json; "
            "load_any also reads 'minari:<id>' and D4RL-style .hdf5/.h5)")


@pytest.mark.parametrize("kind", ["csv", "pickle", "npy", "empty"])
def test_load_a_file_that_is_not_an_npz_names_the_formats_and_never_pickles(tmp_path, kind):
    """numpy would answer a non-zip file by trying it as a pickle and advise loading it
    unsafely; the user should hear only that this is not our format, and which are."""
    path = tmp_path / "d.npz"
    if kind == "csv":
        path.write_text("obs,act\n1,2\n")
    elif kind == "pickle":
        path.write_bytes(pickle.dumps({"obs": [1.0]}))
    elif kind == "npy":
        with open(path, "wb") as f:
            np.save(f, np.zeros(3))
    else:
        path.write_bytes(b"")
    with pytest.raises(DataError) as err:
        Demonstrations.load(path)
    assert str(err.value) == f"{path}: {NOT_OURS}"
    assert "pickle" not in str(err.value)


def test_load_a_system_text_file(tmp_path):
    path = "/etc/passwd" if os.path.isfile("/etc/passwd") else tmp_path / "passwd"
    if not os.path.isfile(path):
        path.write_text("root:x:0:0:root:/root:/bin/bash\n")
    with pytest.raises(DataError) as err:
        Demonstrations.load(path)
    assert str(err.value) == f"{path}: {NOT_OURS}"


def test_load_an_npz_with_an_object_array_says_so_without_pickle_advice(tmp_path):
    path = tmp_path / "d.npz"
    arrays = _file_arrays()
    arrays["obs"] = np.array([{"a": 1}], dtype=object)
    np.savez(path, **arrays)  # savez itself pickles object arrays
    with pytest.raises(DataError) as err:
        Demonstrations.load(path)
    assert str(err.value) == f"{path}: holds an object array; {NOT_OURS}"


def test_load_a_damaged_npz(tmp_path):
    path = tmp_path / "d.npz"
    path.write_bytes(b"PK\x03\x04 truncated archive")
    with pytest.raises(DataError, match=r"d\.npz: is damaged \(BadZipFile: .*\); not a spffo-jax dataset") as err:
        Demonstrations.load(path)
    assert "pickle" not in str(err.value)


def test_load_validates_and_prefixes_the_path(tmp_path):
    obs = raw()["obs"].copy()
    obs[1, 0, 0] = np.nan
    path = tmp_path / "d.npz"
    _write_npz(path, **_file_arrays(obs=obs))
    with pytest.raises(DataError) as err:
        Demonstrations.load(path)
    assert str(err.value) == f"{path}: obs[1, 0, 0] is nan on a valid step; values must be finite"


def test_load_accepts_integer_mask(tmp_path):
    path = tmp_path / "d.npz"
    _write_npz(path, **_file_arrays(mask=raw()["mask"].astype(np.uint8)))
    d = Demonstrations.load(path)
    assert d.mask.dtype == bool
    np.testing.assert_array_equal(d.lengths, LENGTHS)


def test_load_or_exit(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        load_or_exit(tmp_path / "missing.npz")
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "no such file" in err and "Traceback" not in err
    make().save(tmp_path / "ok.npz")
    assert load_or_exit(tmp_path / "ok.npz").num_trajectories == N


# ----------------------------------------------------------------------- atomic save
def test_failed_write_leaves_no_partial_file(tmp_path, monkeypatch):
    path = tmp_path / "d.npz"
    path.write_bytes(b"previous contents")

    def broken_savez(f, **arrays):
        f.write(b"PK\x03\x04 half a zip")
        raise OSError("disk full")

    monkeypatch.setattr(data_mod.np, "savez", broken_savez)
    with pytest.raises(OSError, match="disk full"):
        make().save(path)
    assert path.read_bytes() == b"previous contents"  # not clobbered
    assert os.listdir(tmp_path) == ["d.npz"]  # temp file removed


def test_every_atomic_writer_keeps_the_old_file_when_the_write_fails(tmp_path, monkeypatch):
    """spffo_jax.atomic is the one writer of checkpoints, caches, cards and logs: a failure between
    the first byte and the rename leaves the previous file whole and no temporary beside it."""
    import builtins

    from spffo_jax import atomic
    from spffo_jax.training import jsonl

    path = tmp_path / "log.jsonl"
    path.write_text('{"old": 1}\n')
    real_open = builtins.open

    class Cut:
        def __init__(self, f):
            self.f = f

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

        def write(self, data):
            self.f.write(data[:3])
            raise OSError("killed mid-write")

    monkeypatch.setattr(builtins, "open", lambda f, mode="r", *a, **k: Cut(real_open(f, mode, *a, **k))
                        if "w" in mode else real_open(f, mode, *a, **k))
    with pytest.raises(OSError, match="killed mid-write"):
        jsonl.write(path, [{"new": 2}])
    with pytest.raises(OSError, match="killed mid-write"):
        atomic.write_bytes(tmp_path / "sub" / "blob", b"0123456789")
    monkeypatch.undo()
    assert path.read_text() == '{"old": 1}\n' and sorted(os.listdir(tmp_path)) == ["log.jsonl", "sub"]
    assert os.listdir(tmp_path / "sub") == []  # the parent is made; the cut file is not left
    jsonl.write(path, [{"new": 2}])
    atomic.write_text(tmp_path / "sub" / "blob", "whole")
    assert path.read_text() == '{"new": 2}\n' and (tmp_path / "sub" / "blob").read_text() == "whole"


def test_save_validates_first(tmp_path):
    path = tmp_path / "sub" / "d.npz"
    with pytest.raises(DataError, match="meta"):
        make(meta={"x": object()}).save(path)
    with pytest.raises(DataError, match=r"obs\[0, 0, 0\] is nan"):
        make(obs=np.full((N, T, DS), np.nan)).save(path)
    assert not path.exists()


# --------------------------------------------------------------- subset and split
def ided(n: int) -> Demonstrations:
    """n one-step-dim trajectories whose obs[:, 0, 0] is the trajectory's index."""
    obs = np.broadcast_to(np.arange(n, dtype=float)[:, None, None], (n, 4, 1)).copy()
    return Demonstrations.create(obs=obs, act=obs.copy(), mode=np.zeros((n, 4), np.int32), meta={"task": "ids"})


def ids(d: Demonstrations) -> list[int]:
    return d.obs[:, 0, 0].astype(int).tolist()


def test_subset_order_and_bool_mask():
    d = ided(6)
    assert ids(d.subset([4, 1])) == [4, 1]
    assert ids(d.subset(np.array([1, 0, 0, 1, 0, 1], bool))) == [0, 3, 5]
    sub = d.subset([2])
    assert sub.mode.shape == (1, 4) and sub.reward is None and sub.meta == {"task": "ids"}
    sub.validate()


@pytest.mark.parametrize(
    "indices, msg",
    [([], "no trajectories selected"), ([0, 6], r"indices\[1\] = 6 is out of range"), (np.ones(3, bool), "shape")],
)
def test_subset_rejects(indices, msg):
    with pytest.raises(DataError, match=msg):
        ided(6).subset(indices)


def test_split_is_deterministic_disjoint_and_complete():
    d = ided(20)
    train, test = d.split(0.25, seed=7)
    train2, test2 = d.split(0.25, seed=7)
    assert ids(train) == ids(train2) and ids(test) == ids(test2)
    assert len(ids(test)) == 5 and len(ids(train)) == 15
    assert set(ids(train)).isdisjoint(ids(test))
    assert sorted(ids(train) + ids(test)) == list(range(20))
    assert ids(train) == sorted(ids(train))  # original order kept
    assert train.meta["split"]["part"] == "train" and test.meta["split"]["seed"] == 7
    assert "split" not in d.meta  # parent untouched
    others = {tuple(ids(d.split(0.25, seed=s)[1])) for s in range(5)}
    assert len(others) > 1  # the seed matters


def test_split_keeps_both_parts_non_empty():
    d = ided(3)
    for fraction in (0.01, 0.99):
        train, test = d.split(fraction, seed=0)
        assert train.num_trajectories >= 1 and test.num_trajectories >= 1


@pytest.mark.parametrize("n, fraction, msg", [(1, 0.5, "at least 2"), (5, 0.0, r"\(0, 1\)"), (5, 1.0, r"\(0, 1\)")])
def test_split_impossible(n, fraction, msg):
    with pytest.raises(DataError, match=msg):
        ided(n).split(fraction, seed=0)


# ---------------------------------------------------------------------- windows


def test_windows_cut_each_trajectory_into_consecutive_pieces_and_drop_empty_ones():
    d = make()  # lengths 5, 3, 1 of horizon 5
    w = d.windows(2)
    # pieces: traj 0 -> [0:2], [2:4], [4:5]+pad; traj 1 -> [0:2], [2:3]+pad; traj 2 -> [0:1]+pad (its
    # other two pieces hold no valid step and are dropped)
    assert w.num_trajectories == 6 and w.horizon == 2
    np.testing.assert_array_equal(w.lengths, [2, 2, 1, 2, 1, 1])
    starts = [(0, 0), (0, 2), (0, 4), (1, 0), (1, 2), (2, 0)]
    for i, (n, t) in enumerate(starts):
        k = w.lengths[i]
        for name in ("obs", "act", "mode", "reward"):
            np.testing.assert_array_equal(getattr(w, name)[i, :k], getattr(d, name)[n, t:t + k], err_msg=name)
    assert w.validate() is not None and w.meta["windows"] == {"length": 2, "parent_num_trajectories": 3}
    assert int(w.mask.sum()) == int(d.mask.sum())  # every valid step once
    assert_same(d.windows(5), Demonstrations(**{**raw(), "meta": {**d.meta, "windows": {"length": 5, "parent_num_trajectories": 3}}}))


@pytest.mark.parametrize("length", [0, -1, 2.5, True])
def test_windows_rejects_a_bad_length(length):
    with pytest.raises(DataError, match="windows: length"):
        make().windows(length)
