"""Specification of spffo_jax.warm_start: k-means, and residual clusters that find a hidden mode."""

import jax
import numpy as np
import pytest

from spffo_jax import spffo, synthetic, warm_start
from spffo_jax.metrics import option_recovery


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


def test_kmeans_keeps_every_cluster_when_points_repeat():
    points = np.zeros((10, 1))
    points[-1] = 1.0
    labels = warm_start.kmeans(points, 3, np.random.default_rng(0))
    assert set(np.unique(labels)) == {0, 1, 2}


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
    train_idx = ds.split_indices(cfg.test_fraction, cfg.split_seed)[0]
    labels = np.zeros(ds.mask.shape, np.int32)
    labels[train_idx] = warm_start.residual_clusters(ds.subset(train_idx), 3, cfg.split_seed)
    given = spffo.fit(ds, cfg, progress=False, init_labels=labels)
    rand = spffo.fit(ds, spffo.Config(**{**cfg.to_json(), "task_constraints": (), "init": "random"}), progress=False)
    for a, b, c in zip(*(jax.tree.leaves(r.params) for r in (auto, given, rand))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert any(not np.array_equal(np.asarray(a), np.asarray(c))
               for a, c in zip(jax.tree.leaves(auto.params), jax.tree.leaves(rand.params)))
