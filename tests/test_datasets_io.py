"""Specification of spffo_jax.data.datasets: Minari and D4RL-style HDF5 in and out, and load_any.

Every Minari dataset here is made by the test itself with Minari's own API, under a
temporary MINARI_DATASETS_PATH; nothing is downloaded.
"""

import os
import sys

import numpy as np
import pytest

from spffo_jax.data import DataError, Demonstrations, datasets, load_or_exit

LENGTHS = (5, 2, 4)


@pytest.fixture(autouse=True)
def minari_root(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def demos(lengths=LENGTHS, horizon=None, mode=True, reward=True, integer=False) -> Demonstrations:
    """A dataset with zero padding (what the readers pad with), so round trips compare exactly."""
    rng = np.random.default_rng(1)
    n, t = len(lengths), horizon or max(lengths)
    mask = np.arange(t)[None, :] < np.array(lengths)[:, None]
    if integer:
        obs, act = rng.integers(0, 5, (n, t, 1)), rng.integers(0, 3, (n, t, 1)).astype(np.int32)
    else:
        obs, act = rng.normal(size=(n, t, 3)), rng.normal(size=(n, t, 2)).astype(np.float32)
    fields = dict(obs=obs, act=act, mode=rng.integers(0, 4, (n, t)).astype(np.int32) if mode else None,
                  reward=rng.normal(size=(n, t)) if reward else None)
    fields = {k: None if v is None else np.where(mask.reshape(mask.shape + (1,) * (v.ndim - 2)), v, 0).astype(v.dtype)
              for k, v in fields.items()}
    return Demonstrations.create(mask=mask, meta={"task": "unit", "seed": 3, "expert_return": [1.5]}, **fields)


def assert_same(a: Demonstrations, b: Demonstrations):
    for name in ("obs", "act", "mask", "mode", "reward"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype and x.shape == y.shape, (name, x.dtype, y.dtype, x.shape, y.shape)
            np.testing.assert_array_equal(x, y, err_msg=name)
    assert a.meta == b.meta


# ------------------------------------------------------------------ Minari: reading
def phase_env():
    """A small env whose info carries a hidden phase; episodes of 3 to 7 steps."""
    gym = pytest.importorskip("gymnasium")

    class Phases(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
        action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

        def reset(self, seed=None, options=None):
            super().reset(seed=seed)
            self.t, self.length = 0, int(self.np_random.integers(3, 8))
            return np.array([0.0, 1.0]), {"phase": 0, "extra": {"phase": 7}}

        def step(self, action):
            self.t += 1
            phase = (self.t // 2) % 3
            obs = np.array([self.t, float(action[0])])
            return obs, float(action[0]) * 2, self.t >= self.length, False, {"phase": phase, "extra": {"phase": 7}}

    return Phases()


def record_phases(dataset_id="test/phases-v0", episodes=3):
    """Record with Minari's DataCollector; returns the dataset and what the env gave, per episode."""
    minari = pytest.importorskip("minari")
    env = minari.DataCollector(phase_env(), record_infos=True)
    seen = []
    for ep in range(episodes):
        obs, info = env.reset(seed=ep)
        steps = {"obs": [], "act": [], "reward": [], "mode": []}
        done = False
        while not done:
            action = np.array([0.1 * (ep + 1) + 0.01 * len(steps["act"])], np.float32)
            steps["obs"].append(obs)
            steps["mode"].append(info["phase"])  # the phase shown with obs[t] is the mode at t
            obs, reward, terminated, truncated, info = env.step(action)
            steps["act"].append(action)
            steps["reward"].append(reward)
            done = terminated or truncated
        seen.append({k: np.array(v) for k, v in steps.items()})
    return env.create_dataset(dataset_id, algorithm_name="scripted", description="phases"), seen


def test_from_minari_reads_a_recorded_dataset_with_its_hidden_mode():
    minari_dataset, seen = record_phases()
    for source in ("test/phases-v0", minari_dataset):
        ds = Demonstrations.from_minari(source, mode_key="phase")
        lengths = [len(s["act"]) for s in seen]
        np.testing.assert_array_equal(ds.lengths, lengths)
        assert ds.horizon == max(lengths)
        for i, s in enumerate(seen):
            n = lengths[i]
            np.testing.assert_array_equal(ds.obs[i, :n], s["obs"])  # the first N of N+1
            np.testing.assert_array_equal(ds.act[i, :n], s["act"])
            np.testing.assert_array_equal(ds.reward[i, :n], s["reward"])
            np.testing.assert_array_equal(ds.mode[i, :n], s["mode"])
            assert not ds.obs[i, n:].any() and not ds.mode[i, n:].any()  # zero padding
        assert ds.obs.dtype == np.float64 and ds.act.dtype == np.float32 and np.issubdtype(ds.mode.dtype, np.integer)
        assert ds.meta == {"source": "minari", "dataset_id": "test/phases-v0", "env_id": None,
                           "episode_ids": [0, 1, 2], "mode_key": "phase"}
    nested = Demonstrations.from_minari("test/phases-v0", mode_key="extra/phase")  # a path into nested infos
    assert (nested.mode[nested.mask] == 7).all()


def test_from_minari_without_a_mode_on_pendulum():
    minari = pytest.importorskip("minari")
    gym = pytest.importorskip("gymnasium")
    env = minari.DataCollector(gym.make("Pendulum-v1", max_episode_steps=6))
    for ep in range(2):
        env.reset(seed=ep)
        for _ in range(6):
            env.step(np.array([0.5 * ep], np.float32))
    recorded = env.create_dataset("pendulum/test-v0", algorithm_name="constant", description="pendulum")
    ds = Demonstrations.from_minari("pendulum/test-v0")
    assert ds.mode is None and ds.obs.shape == (2, 6, 3) and ds.act.shape == (2, 6, 1) and ds.mask.all()
    for i, ep in enumerate(recorded.iterate_episodes()):
        np.testing.assert_array_equal(ds.obs[i], ep.observations[:6])
        np.testing.assert_array_equal(ds.reward[i], ep.rewards)
    assert ds.meta["env_id"] == "Pendulum-v1"


def test_from_minari_discrete_actions_are_one_integer_feature():
    minari = pytest.importorskip("minari")
    gym = pytest.importorskip("gymnasium")
    env = minari.DataCollector(gym.make("CartPole-v1", max_episode_steps=4))
    env.reset(seed=0)
    for a in (0, 1, 1, 0):
        env.step(a)
    env.create_dataset("cartpole/test-v0", algorithm_name="fixed", description="cartpole")
    ds = Demonstrations.from_minari("cartpole/test-v0")
    assert ds.act.shape == (1, 4, 1) and np.issubdtype(ds.act.dtype, np.integer)
    np.testing.assert_array_equal(ds.act[0, :, 0], [0, 1, 1, 0])


def test_from_minari_errors():
    minari = pytest.importorskip("minari")
    gym = pytest.importorskip("gymnasium")
    record_phases()
    with pytest.raises(DataError) as err:
        Demonstrations.from_minari("test/phases-v0", mode_key="option")
    assert str(err.value) == ("minari:test/phases-v0: episode 0 has no info field 'option' "
                              "(its infos: ['extra', 'phase'])")
    with pytest.raises(DataError, match=r"^minari:test/absent-v0: no such local dataset under .*never downloads"):
        Demonstrations.from_minari("test/absent-v0")
    with pytest.raises(DataError, match="expected a dataset id or a minari.MinariDataset, got int"):
        Demonstrations.from_minari(3)
    # A Dict observation space is refused by name, before any episode is read.
    from minari.data_collector import EpisodeBuffer  # Minari's own buffer type

    space = gym.spaces.Dict({"pos": gym.spaces.Box(-1, 1, (2,)), "goal": gym.spaces.Box(-1, 1, (2,))})
    buffer = EpisodeBuffer(observations={"pos": np.zeros((3, 2)), "goal": np.zeros((3, 2))},
                           actions=np.zeros((2, 1)), rewards=np.zeros(2),
                           terminations=np.array([False, True]), truncations=np.zeros(2, bool))
    minari.create_dataset_from_buffers("test/dict-v0", [buffer], observation_space=space,
                                       action_space=gym.spaces.Box(-1, 1, (1,)), algorithm_name="x", description="x")
    with pytest.raises(DataError, match=r"^minari:test/dict-v0: the observation space is Dict\(.*\); spffo-jax needs a "
                                        r"flat 1-D Box .*FlattenObservation"):
        Demonstrations.from_minari("test/dict-v0")


def test_from_minari_bad_episodes_name_the_episode_and_step():
    minari = pytest.importorskip("minari")
    gym = pytest.importorskip("gymnasium")
    from minari.data_collector import EpisodeBuffer

    def make(dataset_id, obs, infos=None, steps=3):
        episodes = [EpisodeBuffer(observations=np.zeros((3, 2)), actions=np.zeros((2, 1)), rewards=np.zeros(2),
                                  terminations=np.array([False, True]), truncations=np.zeros(2, bool),
                                  infos={"phase": np.zeros(3, int)}),
                    EpisodeBuffer(observations=obs, actions=np.zeros((steps, 1)), rewards=np.zeros(steps),
                                  terminations=np.arange(steps) == steps - 1, truncations=np.zeros(steps, bool),
                                  infos=infos)]
        minari.create_dataset_from_buffers(dataset_id, episodes, observation_space=gym.spaces.Box(-9, 9, (2,)),
                                           action_space=gym.spaces.Box(-1, 1, (1,)),
                                           algorithm_name="x", description="x")

    nan = np.zeros((4, 2))
    nan[1, 0] = np.nan
    make("bad/nan-v0", nan)
    with pytest.raises(DataError) as err:
        Demonstrations.from_minari("bad/nan-v0")
    assert str(err.value) == ("minari:bad/nan-v0: episode 1: observations[1, 0] is nan on a valid step; "
                              "values must be finite")
    make("bad/phase-v0", np.zeros((4, 2)), infos={"phase": np.array([0, 1, -2, 0])})
    with pytest.raises(DataError) as err:
        Demonstrations.from_minari("bad/phase-v0", mode_key="phase")
    assert str(err.value) == "minari:bad/phase-v0: episode 1: infos/phase[2] is -2; modes must be >= 0"
    make("bad/short-v0", np.zeros((4, 2)), infos={"phase": np.zeros(2, int)})
    with pytest.raises(DataError, match=r"episode 1: infos/phase has 2 entries for 3 steps \(expected 4 or 3\)"):
        Demonstrations.from_minari("bad/short-v0", mode_key="phase")
    make("bad/count-v0", np.zeros((3, 2)))  # N observations for N actions: not Minari's layout
    with pytest.raises(DataError, match=r"episode 1 has 3 observations and 3 actions for 3 rewards \(Minari stores"):
        Demonstrations.from_minari("bad/count-v0")


# --------------------------------------------------------------- Minari: round trip
@pytest.mark.parametrize("kind", ["full", "no_mode_no_reward", "integer", "long_horizon"])
def test_to_minari_round_trip_gives_back_the_same_arrays(kind):
    minari = pytest.importorskip("minari")
    d = {"full": lambda: demos(), "no_mode_no_reward": lambda: demos(mode=False, reward=False),
         "integer": lambda: demos(integer=True), "long_horizon": lambda: demos(horizon=9)}[kind]()
    written = d.to_minari("spffo/round-v0", algorithm_name="unit", description="round trip")
    assert isinstance(written, minari.MinariDataset) and written.total_episodes == len(LENGTHS)
    assert_same(Demonstrations.from_minari("spffo/round-v0"), d)  # mode key recorded with the data
    # Minari's own view: N+1 observations (the last repeated), the mode as an info field.
    first = next(minari.load_dataset("spffo/round-v0").iterate_episodes())
    assert first.observations.shape[0] == LENGTHS[0] + 1 and first.truncations[-1] and not first.terminations.any()
    if d.mode is not None:
        np.testing.assert_array_equal(first.infos["mode"][: LENGTHS[0]], d.mode[0, : LENGTHS[0]])


def test_to_minari_with_another_mode_key_and_explicit_reading():
    pytest.importorskip("minari")
    d = demos()
    d.to_minari("spffo/phase-v0", mode_key="phase", algorithm_name="unit", description="x")
    assert_same(Demonstrations.from_minari("spffo/phase-v0", mode_key="phase"), d)
    assert_same(datasets.load_any("minari:spffo/phase-v0?mode=phase"), d)


def test_to_minari_errors_come_before_anything_is_written(minari_root):
    pytest.importorskip("minari")
    bad = demos()
    bad.obs[1, 0, 2] = np.nan
    with pytest.raises(DataError, match=r"^obs\[1, 0, 2\] is nan on a valid step"):
        bad.to_minari("spffo/bad-v0")
    assert not (minari_root / "spffo" / "bad-v0").exists()
    with pytest.raises(DataError, match=r"^minari:not an id!: Malformed dataset ID"):
        demos().to_minari("not an id!")
    assert not (minari_root / "not an id!").exists()
    demos().to_minari("spffo/once-v0", algorithm_name="unit", description="x")
    with pytest.raises(DataError, match=r"^minari:spffo/once-v0: a dataset with this id already exists"):
        demos(mode=False).to_minari("spffo/once-v0")
    assert_same(Demonstrations.from_minari("spffo/once-v0"), demos())  # the first one is intact


def test_missing_optional_package_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "minari", None)  # makes `import minari` fail
    monkeypatch.setitem(sys.modules, "h5py", None)
    with pytest.raises(ImportError, match=r"needs the optional package 'minari': pip install \"spffo-jax\[minari\]\""):
        Demonstrations.from_minari("x/y-v0")
    with pytest.raises(ImportError, match=r"'h5py': pip install \"spffo-jax\[minari\]\""):
        Demonstrations.from_hdf5("whatever.hdf5")


# ---------------------------------------------------------------------------- HDF5
def write_flat(path, **arrays):
    h5py = pytest.importorskip("h5py")
    with h5py.File(path, "w") as f:
        for name, value in arrays.items():
            f.create_dataset(name, data=value)


def flat(m=10):
    rng = np.random.default_rng(2)
    terminals, timeouts = np.zeros(m, bool), np.zeros(m, bool)
    terminals[2], timeouts[6] = True, True  # episodes: rows 0-2, 3-6, and the unfinished 7-9
    return {"observations": rng.normal(size=(m, 3)).astype(np.float32), "actions": rng.normal(size=(m, 2)),
            "terminals": terminals, "timeouts": timeouts, "rewards": rng.normal(size=m).astype(np.float32),
            "infos/phase": rng.integers(0, 3, m)}


def test_from_hdf5_splits_at_terminals_and_timeouts_keeping_the_trailing_piece(tmp_path):
    path = tmp_path / "d4rl.hdf5"
    f = flat()
    write_flat(path, **f)
    ds = Demonstrations.from_hdf5(path, mode_key="phase")
    np.testing.assert_array_equal(ds.lengths, [3, 4, 3])
    for i, (start, stop) in enumerate([(0, 3), (3, 7), (7, 10)]):
        n = stop - start
        np.testing.assert_array_equal(ds.obs[i, :n], f["observations"][start:stop])
        np.testing.assert_array_equal(ds.act[i, :n], f["actions"][start:stop])
        np.testing.assert_array_equal(ds.reward[i, :n], f["rewards"][start:stop])
        np.testing.assert_array_equal(ds.mode[i, :n], f["infos/phase"][start:stop])
    assert ds.obs.dtype == np.float32 and ds.reward.dtype == np.float32
    assert ds.meta == {"source": "hdf5", "file": "d4rl.hdf5", "mode_key": "phase"}
    assert Demonstrations.from_hdf5(path).mode is None  # no mode unless asked


def test_from_hdf5_optional_fields_and_a_last_row_that_ends_an_episode(tmp_path):
    f = flat()
    f["terminals"][-1] = True  # no empty episode after it
    del f["timeouts"], f["rewards"], f["infos/phase"]  # older D4RL files have no timeouts
    write_flat(tmp_path / "d.h5", **f)
    ds = Demonstrations.from_hdf5(tmp_path / "d.h5")
    np.testing.assert_array_equal(ds.lengths, [3, 7])
    assert ds.reward is None and ds.mode is None


def test_from_hdf5_many_episodes(tmp_path):
    f = flat(m=301)
    f["terminals"][:], f["timeouts"][:] = False, np.arange(301) % 2 == 1  # 150 episodes of 2, then 1 step
    write_flat(tmp_path / "many.hdf5", **f)
    ds = Demonstrations.from_hdf5(tmp_path / "many.hdf5", mode_key="phase")
    np.testing.assert_array_equal(ds.lengths, [2] * 150 + [1])
    np.testing.assert_array_equal(ds.obs[ds.mask], f["observations"])
    np.testing.assert_array_equal(ds.mode[ds.mask], f["infos/phase"])


@pytest.mark.parametrize("kind", ["full", "no_mode_no_reward", "integer", "long_horizon"])
def test_to_hdf5_round_trip_gives_back_the_same_arrays(tmp_path, kind):
    pytest.importorskip("h5py")
    d = {"full": lambda: demos(), "no_mode_no_reward": lambda: demos(mode=False, reward=False),
         "integer": lambda: demos(integer=True), "long_horizon": lambda: demos(horizon=9)}[kind]()
    path = tmp_path / "sub" / "out.hdf5"
    d.to_hdf5(path)
    assert_same(Demonstrations.from_hdf5(path), d)
    assert sorted(os.listdir(path.parent)) == ["out.hdf5"]  # no temporary file left


def _bad(**changes):
    f = flat()
    for k, v in changes.items():
        if v is None:
            del f[k]
        else:
            f[k] = v
    return f


def _nan_obs():
    obs = flat()["observations"].copy()
    obs[4, 1] = np.nan
    return obs


@pytest.mark.parametrize("arrays, mode_key, message", [
    (_bad(actions=None), None, "missing field 'actions' (file has ['infos', 'observations', 'rewards', 'terminals', "
                               "'timeouts']; the layout is observations [M, ds], actions [M, da], terminals [M] and "
                               "optionally timeouts, rewards, infos/<key>)"),
    (_bad(), "option", "missing field 'infos/option'"),
    (_bad(actions=np.zeros((9, 2))), None, "actions has shape (9, 2) but observations has 10 rows (one row per step)"),
    (_bad(observations=np.zeros(10)), None, "observations must be 2-D [M, dim], got shape (10,)"),
    (_bad(observations=_nan_obs()), None, "observations[4, 1] is nan on a valid step; values must be finite"),
    (_bad(terminals=np.array([0, 0, 2, 0, 0, 0, 0, 0, 0, 0])), None, "terminals[2] is 2; it must be bool (or 0/1)"),
    (_bad(rewards=np.zeros((10, 1))), None, "rewards must be 1-D [M], got shape (10, 1)"),
    (_bad(**{"infos/phase": np.full(10, 0.5)}), "phase",
     "infos/phase must hold integers (the hidden mode), got float64"),
    (_bad(**{"infos/phase": -np.ones(10, int)}), "phase", "infos/phase[0] is -1; modes must be >= 0"),
    (_bad(observations=np.zeros((0, 3)), actions=np.zeros((0, 2)), terminals=np.zeros(0, bool), timeouts=None,
          rewards=None, **{"infos/phase": None}), None, "observations has no rows"),
], ids=["missing", "missing_mode", "rows", "obs_1d", "nan", "terminals_2", "rewards_2d", "float_mode",
        "negative_mode", "empty"])
def test_from_hdf5_bad_files_name_the_field_and_row(tmp_path, arrays, mode_key, message):
    path = tmp_path / "bad.hdf5"
    write_flat(path, **arrays)
    with pytest.raises(DataError) as err:
        Demonstrations.from_hdf5(path, mode_key=mode_key)
    text = str(err.value)
    assert text.startswith(f"{path}: ") and message in text, text
    assert "\n" not in text


def test_from_hdf5_not_an_hdf5_file_and_missing_file(tmp_path):
    pytest.importorskip("h5py")
    path = tmp_path / "x.hdf5"
    path.write_text("observations,actions\n")
    with pytest.raises(DataError, match=r"x\.hdf5: not an HDF5 file \(a D4RL-style dataset holds observations"):
        Demonstrations.from_hdf5(path)
    with pytest.raises(DataError, match=r"nope\.hdf5: no such file"):
        Demonstrations.from_hdf5(tmp_path / "nope.hdf5")


def test_to_hdf5_validates_before_writing(tmp_path):
    pytest.importorskip("h5py")
    bad = demos()
    bad.act[2, 1, 0] = np.inf
    with pytest.raises(DataError, match=r"^act\[2, 1, 0\] is inf"):
        bad.to_hdf5(tmp_path / "out.hdf5")
    assert os.listdir(tmp_path) == []


# ------------------------------------------------------------------------ load_any
def test_load_any_dispatches_on_the_spec(tmp_path):
    pytest.importorskip("minari")
    d = demos()
    d.save(tmp_path / "d.npz")
    d.to_hdf5(tmp_path / "d.hdf5")
    d.to_hdf5(tmp_path / "d.H5")
    d.to_minari("spffo/any-v0", algorithm_name="unit", description="x")
    for spec in (tmp_path / "d.npz", str(tmp_path / "d.hdf5"), f"{tmp_path / 'd.H5'}?mode=mode", "minari:spffo/any-v0"):
        assert_same(datasets.load_any(spec), d)
    assert_same(load_or_exit("minari:spffo/any-v0"), d)


def test_load_any_errors(tmp_path, capsys):
    pytest.importorskip("h5py")
    demos().save(tmp_path / "d.npz")
    with pytest.raises(DataError, match=r"d\.npz: a \.npz carries its own mode field"):
        datasets.load_any(f"{tmp_path / 'd.npz'}?mode=phase")
    with pytest.raises(DataError, match=r"'\?mode=' needs a key"):
        datasets.load_any(f"{tmp_path / 'd.hdf5'}?mode=")
    (tmp_path / "bad.h5").write_bytes(b"\x80\x04pickle?")
    with pytest.raises(SystemExit) as exit_info:
        load_or_exit(tmp_path / "bad.h5")
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "not an HDF5 file" in err and err.count("\n") == 1 and "Traceback" not in err
