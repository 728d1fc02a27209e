"""Specification of spffo_jax.evaluation.metrics.option_recovery."""

import itertools
import math

import numpy as np
import pytest

from spffo_jax.evaluation.metrics import contingency_table, option_recovery


def test_permuted_labels_are_perfect():
    rng = np.random.default_rng(0)
    mode = rng.integers(0, 4, size=(8, 50))
    perm = np.array([2, 0, 3, 1])
    r = option_recovery(perm[mode], mode, np.ones(mode.shape, bool))
    assert r["accuracy"] == 1.0
    assert r["nmi"] == pytest.approx(1.0, abs=1e-12)
    assert r["mapping"] == {2: 0, 0: 1, 3: 2, 1: 3}


def test_independent_labels_have_low_nmi_and_chance_accuracy():
    rng = np.random.default_rng(1)
    mode = rng.integers(0, 4, size=(64, 200))
    pred = rng.integers(0, 4, size=(64, 200))
    r = option_recovery(pred, mode)
    assert r["nmi"] < 0.01
    assert 0.25 <= r["accuracy"] < 0.27  # best matching of noise is barely above chance


def test_masked_steps_are_ignored():
    mode = np.array([[0, 0, 1, 1, 1, 0], [1, 1, 0, 0, 0, 0]])
    mask = np.array([[1, 1, 1, 1, 0, 0], [1, 1, 1, 0, 0, 0]], bool)
    pred = 1 - mode
    pred[~mask] = 7  # garbage (and labels never seen on valid steps) on padding
    r = option_recovery(pred, mode, mask)
    assert r == {"accuracy": 1.0, "nmi": pytest.approx(1.0), "mapping": {1: 0, 0: 1}}


def test_nmi_matches_hand_computation():
    pred, mode = np.array([0, 0, 0, 1]), np.array([0, 0, 1, 1])
    h_pred = -(0.75 * math.log(0.75) + 0.25 * math.log(0.25))
    h_mode = math.log(2)
    h_joint = -(0.5 * math.log(0.5) + 2 * 0.25 * math.log(0.25))
    expected = (h_pred + h_mode - h_joint) / ((h_pred + h_mode) / 2)
    r = option_recovery(pred, mode)
    assert r["nmi"] == pytest.approx(expected, rel=1e-12)
    assert r["accuracy"] == 0.75


def test_more_options_than_modes_is_one_to_one():
    # Many-to-one would merge options 0 and 1 into mode 0 and score 1.0.
    pred = np.array([0, 0, 1, 1, 2, 2])
    mode = np.array([0, 0, 0, 0, 1, 1])
    r = option_recovery(pred, mode)
    assert r["accuracy"] == pytest.approx(4 / 6)
    assert r["mapping"][2] == 1 and len(r["mapping"]) == 2


def test_fewer_options_than_modes():
    pred = np.array([0, 0, 0, 1, 1, 1])
    mode = np.array([0, 0, 1, 2, 2, 2])
    r = option_recovery(pred, mode)
    assert r["accuracy"] == pytest.approx(5 / 6)
    assert r["mapping"] == {0: 0, 1: 2}


def test_accuracy_is_the_best_permutation():
    rng = np.random.default_rng(2)
    for _ in range(20):
        mode = rng.integers(0, 4, size=300)
        pred = np.where(rng.random(300) < 0.4, mode, rng.integers(0, 4, size=300))
        table, _, _ = contingency_table(pred, mode)
        brute = max(sum(table[i, p[i]] for i in range(4)) for p in itertools.permutations(range(4)))
        assert option_recovery(pred, mode)["accuracy"] == pytest.approx(brute / 300)


def test_degenerate_partitions():
    ones = np.zeros(10, int)
    assert option_recovery(ones, ones)["nmi"] == 1.0
    assert option_recovery(ones, np.arange(10) % 2)["nmi"] == 0.0


@pytest.mark.parametrize(
    "pred, mode, mask, msg",
    [
        (np.zeros(3, int), np.zeros(4, int), None, "shapes differ"),
        (np.zeros(3), np.zeros(3, int), None, "integer"),
        (np.array([0, -1, 0]), np.zeros(3, int), None, ">= 0"),
        (np.zeros(3, int), np.zeros(3, int), np.zeros(3, bool), "no valid steps"),
    ],
)
def test_bad_input(pred, mode, mask, msg):
    with pytest.raises(ValueError, match=msg):
        option_recovery(pred, mode, mask)
