"""Specification of spffo_jax.spffo.warm_start: k-means, residual and window clusters, the switching
linear regression whose options start EM by default, and the piece mixture of the dwell prior."""

from pathlib import Path

import jax
import numpy as np
import pytest

from spffo_jax import spffo
from spffo_jax.data import Demonstrations, synthetic
from spffo_jax.evaluation.metrics import option_recovery
from spffo_jax.spffo import pieces, warm_start
from spffo_jax.training import split as splits


def test_kmeans_finds_separated_clusters_up_to_their_names():
    rng = np.random.default_rng(0)
    centres = np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0]])
    truth = rng.integers(0, 3, 300)
    points = centres[truth] + 0.3 * rng.normal(size=(300, 2))
    labels = warm_start.kmeans(points, 3, np.random.default_rng(1))
    assert set(np.unique(labels)) == {0, 1, 2}
    for j in range(3):  # each found cluster is one true cluster
        assert len(np.unique(truth[labels == j])) == 1
    with pytest.raises(ValueError, match="need 1 <= k <= 300"):
        warm_start.kmeans(points, 301, np.random.default_rng(0))


@pytest.mark.parametrize("seed", range(8))
def test_kmeans_keeps_every_cluster_when_points_repeat(seed):
    """Repeated points, as many distinct ones as clusters: every cluster keeps a point. (Two
    clusters emptied at once were both reseeded at the same farthest point, and one stayed
    empty: counts [1, 8, 0, 1] for k = 4.)"""
    points = np.zeros((10, 1))
    points[-3:] = [[1.0], [2.0], [3.0]]
    labels = warm_start.kmeans(points, 4, np.random.default_rng(seed))
    assert np.bincount(labels, minlength=4).min() >= 1, np.bincount(labels, minlength=4)
    assert len(np.unique(labels[:7])) == 1  # the repeated point is one cluster


class _SameDraws:
    """A generator whose every draw is point 0: all k-means++ seeds coincide, so k - 1 clusters
    are empty at once in the first assignment."""

    def integers(self, n):
        return 0

    def choice(self, n, p=None):
        return 0


def test_kmeans_gives_each_of_several_empty_clusters_its_own_point():
    points = np.zeros((10, 1))
    points[-3:] = [[1.0], [2.0], [3.0]]
    labels = warm_start.kmeans(points, 4, _SameDraws())
    assert sorted(np.bincount(labels, minlength=4)) == [1, 1, 1, 7]


def test_kmeans_refuses_fewer_distinct_points_than_clusters():
    """Two distinct points cannot make four clusters: a clear error, not an empty cluster
    (whose centre is NaN, which decision_points' argmin then picked for every decision)."""
    points = np.zeros((10, 1))
    points[-1] = 1.0
    with pytest.raises(ValueError, match="2 distinct points, fewer than k = 4"):
        warm_start.kmeans(points, 4, np.random.default_rng(0))


@pytest.mark.parametrize("family", ["hidden_stage", "switching_linear"])
def test_residual_clusters_follow_the_hidden_mode_per_step(family):
    """What a linear policy of the observation leaves unexplained is the hidden mode's offset:
    the per-step clusters match it far above chance (1/3), before any EM; 0 on padding."""
    ds = synthetic.GENERATORS[family](num_trajectories=32, horizon=100, num_modes=3, seed=2, min_length=60)
    labels = warm_start.residual_clusters(ds, 3, seed=0)
    assert labels.shape == ds.mask.shape and labels.dtype == np.int32
    assert (labels[~ds.mask] == 0).all()
    acc = option_recovery(np.where(ds.mask, labels, -1), ds.mode, ds.mask)["accuracy"]
    assert acc > 0.6, acc


def test_config_names_the_bad_init():
    with pytest.raises(ValueError, match="init='kmeans'"):
        spffo.Config(init="kmeans")


def test_fit_with_residual_clusters_warm_starts_from_the_training_trajectories_clusters():
    """Config.init="residual_clusters" is the same fit as handing fit the clusters of the
    training split (labels of the held-out trajectories unused), and differs from init="random"."""
    ds = synthetic.hidden_stage(num_trajectories=12, horizon=30, num_modes=3, seed=1, min_length=10)
    cfg = spffo.Config(restarts=1, num_options=3, hidden_sizes=(16, 16), batch_size=4, max_epochs=4, eval_every=2,
                       patience=None, init="residual_clusters", label_warmup_steps=6)
    auto = spffo.fit(ds, cfg, progress=False)
    train_idx = splits.of(ds, cfg).train
    labels = np.zeros(ds.mask.shape, np.int32)
    labels[train_idx] = warm_start.residual_clusters(ds.subset(train_idx), 3, seed=0)  # drawn with the training seed
    given = spffo.fit(ds, cfg, progress=False, init_labels=labels)
    rand = spffo.fit(ds, spffo.Config(**{**cfg.to_json(), "task_constraints": (), "init": "random"}), progress=False)
    for a, b, c in zip(*(jax.tree.leaves(r.params) for r in (auto, given, rand))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert any(not np.array_equal(np.asarray(a), np.asarray(c))
               for a, c in zip(jax.tree.leaves(auto.params), jax.tree.leaves(rand.params)))


@pytest.mark.parametrize("family,k", [("hidden_stage", 3), ("point_mass", 4), ("switching_linear", 5)])
def test_linear_hmm_recovers_the_hidden_mode_before_any_network(family, k):
    """The default warm start alone finds the mode on each family of the recovery benchmark,
    where per-step clusters do not (K = 4 and 5: the global fit's residuals mix the goals)."""
    ds = synthetic.GENERATORS[family](num_trajectories=24, horizon=100, num_modes=k, seed=1,
                                      min_duration=10, max_duration=25)
    labels = warm_start.linear_hmm(ds, k, seed=0)
    assert labels.shape == ds.mask.shape and labels.dtype == np.int32 and (labels[~ds.mask] == 0).all()
    assert option_recovery(labels, ds.mode, ds.mask)["accuracy"] >= 0.95


def test_window_clusters_label_whole_pieces():
    """Every step of a `window`-step piece shares its label; padding is 0."""
    ds = synthetic.point_mass(num_trajectories=6, horizon=40, num_modes=2, seed=0, min_length=20)
    labels = warm_start.window_clusters(ds, 2, seed=0, window=10)
    for n in range(6):
        for start in range(0, 40, 10):
            piece = labels[n, start:start + 10][ds.mask[n, start:start + 10]]
            assert len(np.unique(piece)) <= 1
    assert (labels[~ds.mask] == 0).all() and set(np.unique(labels[ds.mask])) <= {0, 1}


def test_labels_for_names_the_bad_init():
    ds = synthetic.point_mass(num_trajectories=4, horizon=20, num_modes=2, seed=0)
    assert warm_start.labels_for("random", ds, 2) is None
    with pytest.raises(ValueError, match="'kmeans' is not one of"):
        warm_start.labels_for("kmeans", ds, 2)


def test_one_start_warm_starts_restart_zero_only():
    """A named Config.init's labels start restart 0 of each seed and the other restarts start at
    random (held out, the likelihood chooses); labels given to fit start every restart."""
    ds = synthetic.hidden_stage(num_trajectories=12, horizon=30, num_modes=2, seed=1, min_length=10)
    cfg = spffo.Config(restarts=2, num_options=2, hidden_sizes=(8,), batch_size=4, max_epochs=2, eval_every=1,
                       patience=None, label_warmup_steps=5, init="linear_hmm")
    auto = spffo.fit(ds, cfg, seeds=[0, 1], progress=False)
    rand = spffo.fit(ds, spffo.Config(**{**cfg.to_json(), "task_constraints": (), "init": "random"}),
                     seeds=[0, 1], progress=False)
    train_idx = splits.of(ds, cfg).train
    given = []
    for seed in (0, 1):  # each seed's own labels (drawn with it), given to a fit of that seed alone
        labels = np.zeros(ds.mask.shape, np.int32)
        labels[train_idx] = warm_start.linear_hmm(ds.subset(train_idx), 2, seed)
        given.append(spffo.fit(ds, spffo.Config(**{**cfg.to_json(), "task_constraints": (), "init": "random"}),
                               seeds=[seed], progress=False, init_labels=labels).restart_scores[0])
    given = np.stack(given)
    # restart 1 of each seed trained as from a random start, restart 0 as from its labels
    np.testing.assert_allclose(auto.restart_scores[:, 1], rand.restart_scores[:, 1], rtol=1e-6)
    np.testing.assert_allclose(auto.restart_scores[:, 0], given[:, 0], rtol=1e-6)
    assert not np.allclose(auto.restart_scores[:, 0], rand.restart_scores[:, 0])
    assert not np.allclose(given[:, 1], rand.restart_scores[:, 1])


def test_default_fit_recovers_the_hidden_stage_that_random_starts_missed():
    """A recovery-benchmark instance (hidden stage, K = 3, 64 demos of 100 steps) where every
    random start stayed below 0.56: the default warm start (one restart, to keep it cheap) and
    EM after it recover the stage on the held-out demos."""
    from experiments import bench_recovery

    ds = bench_recovery.instance("hidden_stage", 3, 64, 100, 0)
    result = spffo.fit(ds, spffo.Config(num_options=3, restarts=1, max_epochs=1500), progress=False)
    test = ds.subset(result.test_indices)
    rec = option_recovery(np.asarray(spffo.segment(result, test, 0)), test.mode, test.mask)["accuracy"]
    assert rec >= 0.9, rec


def test_linear_hmm_on_too_few_pieces_uses_the_global_residuals():
    """Two 8-step demos are two 10-step pieces: too few for K = 3 window clusters, so only the
    global residuals start EM; the labels still cover every valid step with an option < K."""
    ds = synthetic.point_mass(num_trajectories=2, horizon=8, num_modes=3, seed=0, min_duration=2, max_duration=4)
    labels = warm_start.linear_hmm(ds, 3, seed=0)
    assert labels.shape == ds.mask.shape and labels[ds.mask].max() < 3


def test_linear_hmm_seeds_share_their_common_starts_through_the_memo(monkeypatch):
    """Seed s starts EM from k-means seeds s .. s + inits - 1 of each kind: with one memo, seeds
    0, 1, 2 run each of the inits + 2 k-means seeds once per kind, and each gets the labels it
    gets alone."""
    ds = synthetic.switching_linear(num_trajectories=8, horizon=40, num_modes=2, seed=1, min_length=30)
    alone = [warm_start.linear_hmm(ds, 2, seed=s, inits=2) for s in range(3)]
    runs = []
    em = warm_start._linear_hmm_em
    monkeypatch.setattr(warm_start, "_linear_hmm_em", lambda *a: runs.append(1) or em(*a))
    memo = {}
    shared = [warm_start.linear_hmm(ds, 2, seed=s, inits=2, memo=memo) for s in range(3)]
    assert len(runs) == len(memo) == 2 * (2 + 2)
    for a, b in zip(alone, shared):
        np.testing.assert_array_equal(a, b)


def test_piece_mixture_gives_each_piece_one_option():
    """The dwell's warm start: one label per `window`-step piece (the whole trajectory when
    window >= T); 0 on padding."""
    ds = synthetic.switching_linear(num_trajectories=24, horizon=40, num_modes=3, seed=5, min_length=30)
    whole = warm_start.labels_for("piece_mixture", ds, 3, seed=0, dwell=1000)
    assert all(len(np.unique(whole[n][ds.mask[n]])) == 1 for n in range(24))
    assert (whole[~ds.mask] == 0).all()
    tenths = warm_start.piece_mixture(ds, 3, seed=0, window=10)
    for n in range(24):
        for start in range(0, 40, 10):
            assert len(np.unique(tenths[n, start:start + 10][ds.mask[n, start:start + 10]])) <= 1


def test_piece_mixture_finds_the_cue_that_its_k_means_start_and_the_linear_hmm_miss():
    """On the shipped cue demos (the cue changes the action at the junction only) the mixture of
    linear regressions over whole trials sorts them by the cue; the k-means start it refines,
    and the switching linear regression (which cuts trials into motion phases), do not."""
    ds = Demonstrations.load(Path(__file__).resolve().parents[1] / "data" / "demos" / "cue.npz")
    recovery = {name: option_recovery(labels, ds.mode, ds.mask)["accuracy"] for name, labels in (
        ("mixture", warm_start.piece_mixture(ds, 3, seed=0, window=1000)),
        ("kmeans", warm_start.window_clusters(ds, 3, seed=0, window=1000)),
        ("linear_hmm", warm_start.linear_hmm(ds, 3, seed=0, inits=1)))}
    assert recovery["mixture"] >= 0.95, recovery
    assert recovery["kmeans"] < 0.8 and recovery["linear_hmm"] < 0.5, recovery


def _corridor(num_demos=12, trips=5, trip=100, turn=2, seed=0):
    """Demos of trips down a corridor x: 0 -> 1 in `trip` steps (obs [x], the same on every
    trip), whose last `turn` steps turn by the trip's choice (y-action -0.5, 0 or +0.5); the
    choices cycle from a random first one. The state never shows the choice, so only the turn
    tells it: int [N, T] choice of each step's trip, and the demos."""
    rng = np.random.default_rng(seed)
    x = np.tile(np.arange(trip) / trip, trips)
    choice = (rng.integers(0, 3, num_demos)[:, None] + np.repeat(np.arange(trips), trip)[None]) % 3
    act = np.zeros((num_demos, trips * trip, 2))
    act[..., 0] = 1.0 / trip
    turning = np.tile(np.arange(trip) >= trip - turn, trips)
    act[:, turning, 1] = 0.5 * (choice[:, turning] - 1)
    act += 0.01 * rng.normal(size=act.shape)
    obs = np.broadcast_to(x[None, :, None], (num_demos, trips * trip, 1)).copy()
    return Demonstrations.create(obs, act, mode=choice), choice


def test_decision_points_label_each_step_with_the_choice_to_come():
    """Hindsight labels: every step of a trip, most of them on states that say nothing, takes
    the choice the trip ends with, where the demos act differently from the same state."""
    ds, choice = _corridor()
    labels = warm_start.decision_points(ds, 3)
    assert labels.shape == ds.mask.shape and labels.dtype == np.int32
    assert option_recovery(labels, choice, ds.mask)["accuracy"] == 1.0
    # the per-step starts see nothing: the turn is 2 steps in 100, the rest is one motion
    assert option_recovery(warm_start.residual_clusters(ds, 3), choice, ds.mask)["accuracy"] < 0.5


def test_action_spread_is_high_only_where_the_demos_disagree():
    ds, _ = _corridor(num_demos=6, trips=2)
    spread = warm_start.action_spread(ds, neighbours=5)
    turning = np.tile(np.arange(100) >= 98, 2)
    assert spread[:, turning].min() > 10 * spread[:, ~turning].max()


def test_decision_points_name_what_they_cannot_use():
    ds, _ = _corridor(num_demos=1)
    with pytest.raises(ValueError, match="at least two demos"):
        warm_start.decision_points(ds, 3)
    assert warm_start.labels_for("decision_points", _corridor(num_demos=4)[0], 3).shape == (4, 500)
    assert spffo.Config(init="decision_points").init == "decision_points"


def _trips(num_demos=16, horizon=600, noise=0.05, seed=0):
    """Demos of trips down a corridor x: 0 -> 1, each at its own pace after a wait of its own
    length at x = 0 (a still stretch, like patrol's wait), ending in a 3-step turn by the
    trip's random choice (y-action -0.5, 0 or +0.5); Gaussian noise on every action. The
    decisions are known: int [N, T] choice of each step's trip, and the demos."""
    rng = np.random.default_rng(seed)
    obs, act = np.zeros((num_demos, horizon, 1)), np.zeros((num_demos, horizon, 2))
    choice, mask = np.zeros((num_demos, horizon), np.int64), np.zeros((num_demos, horizon), bool)
    for n in range(num_demos):
        t = 0
        while True:
            wait, length = rng.integers(5, 40), rng.integers(60, 140)
            if t + wait + length > horizon:
                break
            trip, moving = slice(t, t + wait + length), slice(t + wait, t + wait + length)
            c = rng.integers(0, 3)
            obs[n, moving, 0] = np.arange(length) / length
            act[n, moving, 0] = 1.0 / length
            act[n, t + wait + length - 3: t + wait + length, 1] = 0.5 * (c - 1)
            choice[n, trip], mask[n, trip] = c, True
            t += wait + length
    act += noise * rng.normal(size=act.shape) * mask[..., None]
    return Demonstrations.create(obs, act, mask=mask), choice


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_decision_points_find_the_choice_carried_across_waits_and_paces(seed):
    """Trips of different lengths and waits, decisions 3 steps in ~100, noise on every action:
    the next-decision labels are the trips' choices; per-step clusters are near chance.
    (The shipped patrol demos' figure, which the thresholds were chosen on, is a benchmark:
    experiments/bench_warm_start.py.)"""
    ds, choice = _trips(seed=seed)
    assert option_recovery(warm_start.decision_points(ds, 3), choice, ds.mask)["accuracy"] == 1.0
    assert option_recovery(warm_start.residual_clusters(ds, 3), choice, ds.mask)["accuracy"] < 0.5


def _two_runs(monkeypatch, gap):
    """Demo 0 has a run of high action spread at steps 10-11 (action +1), `gap` steps of none,
    and a weaker run (action -1); demo 1 has one clear step of each action. action_spread is
    replaced by this design, so only decision_points' rule for runs is under test."""
    act = np.zeros((2, 50, 1))
    spread = np.zeros((2, 50))
    spread[0, 10:12], act[0, 10:12] = 4.0, 1.0
    second = slice(12 + gap, 14 + gap)
    spread[0, second], act[0, second] = 2.0, -1.0
    spread[1, 20], act[1, 20] = 10.0, 1.0
    spread[1, 30], act[1, 30] = 10.0, -1.0
    ds = Demonstrations.create(np.zeros((2, 50, 1)), act)
    monkeypatch.setattr(warm_start, "action_spread", lambda d, neighbours=30: spread)
    return ds, second


@pytest.mark.parametrize("gap,max_gap,joined", [(2, 2, True), (3, 2, False), (3, 3, True), (1, 0, False)])
def test_decision_points_bridge_gaps_of_up_to_max_gap_steps(monkeypatch, gap, max_gap, joined):
    """A run of high spread continues across at most `max_gap` steps below `low` S (default 2,
    the rule the thresholds were chosen with): joined, the two runs are one decision, whose
    spread-weighted action (+1 outweighs -1) every step up to its end takes; apart, the steps
    between them take the second run's choice."""
    ds, second = _two_runs(monkeypatch, gap)
    kwargs = {} if max_gap == 2 else {"max_gap": max_gap}
    labels = warm_start.decision_points(ds, 2, top=0.97, **kwargs)
    first, between = labels[0, 5], labels[0, second.start - 1]
    assert (first == between) == joined, labels[0, :20]
    assert labels[0, second.stop - 1] == between


def test_linear_hmm_with_one_option_is_one_linear_regression():
    """K = 1: the switching linear regression's likelihood is the regression's own, from the
    first E-step on (its one transition row sums to 1; it summed to the stay probability 0.95)."""
    ds = synthetic.switching_linear(num_trajectories=6, horizon=30, num_modes=2, seed=0, min_length=20)
    mask, x, act = design = warm_start._design(ds)
    xv, yv = x[mask], act[mask]  # the ridge regression's likelihood, written out
    coef = np.linalg.solve(xv.T @ xv + 1e-3 * (len(xv) + 1.0) * np.eye(xv.shape[1]), xv.T @ yv)
    var = ((yv - xv @ coef) ** 2).mean(0) + warm_start._var_floor(yv)
    exact = -0.5 * (((yv - xv @ coef) ** 2 / var).sum() + len(xv) * np.log(2 * np.pi * var).sum())
    labels, ll = warm_start._linear_hmm_em(design, 1, np.zeros(mask.shape, np.int32), iters=1, ridge=1e-3,
                                           stay=0.95, tol=1e-5)
    assert (labels == 0).all()
    np.testing.assert_allclose(ll, exact, rtol=1e-5)


def test_each_training_seed_warm_starts_from_its_own_labels(monkeypatch):
    """Config.init's labels are drawn with the training seed, not the split's: seeds are
    independent fits. Here seed s's labels put every step on option s % 2: each seed of one
    fit is the fit of that seed alone from its own labels."""
    ds = synthetic.switching_linear(num_trajectories=12, horizon=30, num_modes=2, seed=3, min_length=20)
    drawn = []

    def labels_for(init, train_ds, num_options, seed=0, dwell=None, decision=None, memo=None):
        drawn.append(seed)
        return np.full(train_ds.mask.shape, seed % num_options, np.int32)

    monkeypatch.setattr(warm_start, "labels_for", labels_for)
    cfg = spffo.Config(num_options=2, restarts=1, hidden_sizes=(8,), batch_size=4, max_epochs=4, eval_every=2,
                       patience=None, label_warmup_steps=100, split_seed=7)
    both = spffo.fit(ds, cfg, seeds=[4, 1], progress=False)
    assert sorted(drawn) == [1, 4]
    train_idx = splits.of(ds, cfg).train
    for index, seed in enumerate((4, 1)):
        labels = np.zeros(ds.mask.shape, np.int32)
        labels[train_idx] = seed % 2
        alone = spffo.fit(ds, cfg, seeds=[seed], progress=False, init_labels=labels)
        for a, b in zip(jax.tree.leaves(both.member(index)), jax.tree.leaves(alone.member(0))):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


def test_auto_starts_each_restart_from_its_own_start(monkeypatch):
    """Config.init = "auto": restart r of each seed starts from AUTO_STARTS[r], drawn with that
    seed, so it trains exactly as a fit handed those labels does at restart r; the random
    restart as a random fit's."""
    ds = synthetic.hidden_stage(num_trajectories=12, horizon=30, num_modes=2, seed=1, min_length=10)
    kinds = [k for k in warm_start.AUTO_STARTS if k != "random"]

    def labels_for(init, train_ds, num_options, seed=0, dwell=None, decision=None, memo=None):  # a different labelling per start and seed
        t = np.arange(train_ds.mask.shape[1])
        return np.broadcast_to(((t // (2 + kinds.index(init))) + seed) % num_options, train_ds.mask.shape).astype(np.int32)

    monkeypatch.setattr(warm_start, "labels_for", labels_for)
    cfg = spffo.Config(restarts=4, num_options=2, hidden_sizes=(8,), batch_size=4, max_epochs=2, eval_every=1,
                       patience=None, label_warmup_steps=5, init="auto")
    assert warm_start.restart_starts("auto", 4) == warm_start.AUTO_STARTS
    assert warm_start.restart_starts("linear_hmm", 3) == ("linear_hmm", "random", "random")
    auto = spffo.fit(ds, cfg, seeds=[0, 1], progress=False)
    plain = spffo.Config(**{**cfg.to_json(), "task_constraints": (), "init": "random"})
    rand = spffo.fit(ds, plain, seeds=[0, 1], progress=False)
    train_idx = splits.of(ds, cfg).train
    for i, seed in enumerate((0, 1)):
        for r, kind in enumerate(warm_start.AUTO_STARTS):
            if kind == "random":
                np.testing.assert_allclose(auto.restart_scores[i, r], rand.restart_scores[i, r], rtol=1e-6)
                continue
            labels = np.zeros(ds.mask.shape, np.int32)
            labels[train_idx] = labels_for(kind, ds.subset(train_idx), 2, seed)
            given = spffo.fit(ds, plain, seeds=[seed], progress=False, init_labels=labels)
            np.testing.assert_allclose(auto.restart_scores[i, r], given.restart_scores[0, r], rtol=1e-6)
    assert len({round(float(s), 5) for s in auto.restart_scores[0]}) == 4  # four different starts


def test_auto_starts_at_random_where_the_demos_cannot_make_a_start():
    """A start these demos cannot make (decision_points with a single training demo) starts its
    restart at random and says so; named alone, the same start is an error."""
    ds = synthetic.hidden_stage(num_trajectories=3, horizon=30, num_modes=2, seed=1, min_length=10)
    cfg = spffo.Config(restarts=4, num_options=2, hidden_sizes=(8,), batch_size=4, max_epochs=1, eval_every=1,
                       patience=None, label_warmup_steps=5, init="auto", validation_fraction=0.34, test_fraction=0.34)
    said = []
    spffo.fit(ds, cfg, seeds=[0], progress=False, log=said.append)
    assert any("no decision_points start" in s for s in said)
    assert any("start from linear_hmm, random, piece_mixture, random" in s for s in said)
    with pytest.raises(ValueError, match="decision_points"):
        spffo.fit(ds, spffo.Config(**{**cfg.to_json(), "task_constraints": (), "init": "decision_points"}),
                  seeds=[0], progress=False)


def test_memory_window_is_the_span_a_choice_is_carried():
    """train_window = "auto": trips of 65-180 steps (wait + walk) each end in a decision, so the
    spans from one decision to the next are the trips' lengths: the window is their upper
    quantile, and no demo with a decision means whole demos."""
    ds, _ = _trips(seed=0)  # trips of a 5-39-step wait and a 60-139-step walk: 65-178 steps
    window = pieces.memory_window(ds)
    assert 140 <= window <= 178, window
    assert pieces.memory_window(ds, quantile=0.5) < window
    track = np.broadcast_to(np.arange(50)[None, :, None] / 50, (4, 50, 1))
    agree = Demonstrations.create(track, 0.5 * track)  # every demo acts alike from each state: no decision
    assert pieces.memory_window(agree) is None
    assert pieces.memory_window(ds.subset([0])) is None  # one demo: no neighbours, so no decision


def test_auto_train_window_fits_on_pieces_of_the_memory_span_and_names_them():
    ds, _ = _trips(num_demos=8, horizon=400, seed=1)
    cfg = spffo.Config(num_options=3, hidden_sizes=(8,), batch_size=8, max_epochs=1, eval_every=1, restarts=1,
                       init="random", patience=None, train_window="auto")
    said = []
    result = spffo.fit(ds, cfg, seeds=[0], progress=False, log=said.append)
    expected = pieces.memory_window(ds.subset(splits.of(ds, cfg).train))
    assert result.cfg.train_window == expected and isinstance(expected, int)
    assert any(f"pieces of {expected} steps" in s for s in said)
    with pytest.raises(ValueError, match="train_window"):
        spffo.Config(train_window="long")


def test_config_decision_thresholds_reach_the_start_and_the_pieces(monkeypatch):
    """Config.decision_thresholds is what decision_points' runs and train_window="auto"'s memory
    spans are cut with, in a fit; JSON's list is taken as the pair; a pair out of order or
    outside (0, 1] is refused by name."""
    ds, _ = _trips(num_demos=8, horizon=400, seed=1)
    seen, real = [], warm_start.decision_runs

    def decision_runs(d, neighbours=30, top=0.99, low=warm_start.DECISION_THRESHOLDS[0],
                      high=warm_start.DECISION_THRESHOLDS[1], max_gap=2):
        seen.append((low, high))
        return real(d, neighbours, top, low, high, max_gap)

    monkeypatch.setattr(warm_start, "decision_runs", decision_runs)
    cfg = spffo.Config(num_options=3, hidden_sizes=(8,), batch_size=8, max_epochs=1, eval_every=1, restarts=1,
                       init="decision_points", patience=None, train_window="auto", decision_thresholds=[0.3, 0.6])
    assert cfg.decision_thresholds == (0.3, 0.6)
    result = spffo.fit(ds, cfg, seeds=[0], progress=False)
    assert seen and set(seen) == {(0.3, 0.6)}, seen  # both the pieces and the labels
    assert result.cfg.train_window == pieces.memory_window(ds.subset(splits.of(ds, cfg).train), decision=(0.3, 0.6))
    for bad in [(0.6, 0.3), (0.0, 0.5), (0.3, 1.5), (0.3,)]:
        with pytest.raises(ValueError, match="decision_thresholds"):
            spffo.Config(decision_thresholds=bad)


def test_decision_weights_split_the_score_between_decisions_and_the_rest():
    """Config.decision_weight's step weights: `share` spread evenly over the steps of the demos'
    decisions (the trips' turns), the rest over the other valid steps, none on padding; without
    a decision every valid step weighs the same; a share outside (0, 1) is refused."""
    ds, _ = _trips(seed=0)
    mask = np.asarray(ds.mask, bool)
    w = pieces.decision_weights(ds, 0.5)
    inside = np.zeros_like(mask)
    for n, runs in enumerate(warm_start.decision_runs(ds)[2]):
        for r in runs:
            inside[n, r] = True
    assert 0 < inside.sum() < 0.1 * mask.sum()  # the 3-step turns of ~100-step trips
    np.testing.assert_allclose(w[inside].sum(), 0.5, rtol=1e-5)
    np.testing.assert_allclose(w[mask & ~inside].sum(), 0.5, rtol=1e-5)
    assert np.ptp(w[inside]) == 0 and np.ptp(w[mask & ~inside]) == 0 and np.all(w[~mask] == 0)
    track = np.broadcast_to(np.arange(50)[None, :, None] / 50, (4, 50, 1))
    agree = Demonstrations.create(track, 0.5 * track)  # no decision anywhere
    np.testing.assert_allclose(pieces.decision_weights(agree, 0.9), np.full((4, 50), 1 / 200), rtol=1e-6)
    for bad in (0.0, 1.0, -0.2):
        with pytest.raises(ValueError, match="share"):
            pieces.decision_weights(ds, bad)
        with pytest.raises(ValueError, match="decision_weight"):
            spffo.Config(decision_weight=bad)


def test_decision_weight_changes_the_selection_score_not_the_reported_likelihood():
    """With Config.decision_weight the fit ranks by the weighed predictive terms of the
    validation demos (its best_score is that score of the returned parameters) while the
    held-out log-likelihood it reports stays the plain per-step one."""
    from spffo_jax.spffo import objective
    ds, _ = _trips(num_demos=8, horizon=400, seed=1)
    cfg = spffo.Config(num_options=3, hidden_sizes=(8,), batch_size=8, max_epochs=2, eval_every=2, restarts=1,
                       init="random", patience=None, decision_weight=0.5)
    result = spffo.fit(ds, cfg, seeds=[0], progress=False)
    split = splits.of(ds, cfg)
    plain = objective.make_batch(ds, split.validation)
    weighed = plain._replace(weights=jax.numpy.asarray(pieces.decision_weights(ds.subset(split.validation), 0.5,
                                                                                cfg.decision_thresholds)))
    params = jax.tree.map(lambda x: x[0], result.params)
    score = float(objective.heldout_score(cfg, params, result.normalizer, weighed))
    ll = float(objective.log_likelihood_per_step(cfg, params, result.normalizer, plain))
    np.testing.assert_allclose(float(result.selection_score[0]), score, rtol=1e-4)
    np.testing.assert_allclose(float(result.heldout_ll[0]), ll, rtol=1e-4)
    assert abs(score - ll) > 1e-3  # the two differ, so the check above tells them apart
    # uniform weights give back the per-step log-likelihood: the weighed score is a reweighing
    uniform = plain._replace(weights=plain.mask / plain.mask.sum())
    np.testing.assert_allclose(float(objective.heldout_score(cfg, params, result.normalizer, uniform)), ll, rtol=1e-5)


def test_piece_mixture_seeds_share_their_common_starts_through_the_memo():
    """As linear_hmm's: seeds 0, 1, 2 with 2 k-means seeds each run 4 EMs, and each gets the
    labels it gets alone."""
    ds = synthetic.switching_linear(num_trajectories=8, horizon=40, num_modes=2, seed=1, min_length=30)
    memo = {}
    shared = [warm_start.piece_mixture(ds, 2, seed=s, inits=2, memo=memo) for s in range(3)]
    assert sorted(memo) == [0, 1, 2, 3]
    for s, labels in enumerate(shared):
        np.testing.assert_array_equal(labels, warm_start.piece_mixture(ds, 2, seed=s, inits=2))
