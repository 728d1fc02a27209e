"""HIPS baseline: the exact detector objective against enumeration, and learning on a problem
whose subgoal switches are known (the switching expert turns to a new goal at every mode switch)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from spffo_jax.baselines import hips, hips_segments
from spffo_jax.data import Demonstrations, synthetic
from spffo_jax.evaluation.metrics import option_recovery
from spffo_jax.spffo.models import gaussian_log_prob


@pytest.mark.parametrize("field,value", [("codebook_size", 0), ("min_segment_length", 11),
                                         ("max_segment_length", 0), ("detector_gradient", "ppo")])
def test_config_rejects_bad_values_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        hips.Config(**{field: value})


def _enumerate(cfg, model, params, ns, act, length, p):
    """(J, P(segment starts at i)) by walking every segmentation of [0, L-1] with ends j = 1..H."""
    n = ns.shape[0]
    t, i, e = (x.ravel() for x in np.meshgrid(np.arange(n), np.arange(n), np.arange(n), indexing="ij"))

    @jax.jit
    def log_lik(params):  # one call for every (t, start, end)
        _, sub = hips_segments._subgoal(model, params, ns[i], ns[e])
        mean, log_std = model.apply(params, ns[t], sub, method=hips.HIPSNets.low)
        return gaussian_log_prob(act[t], mean, log_std)

    ll = np.asarray(log_lik(params), np.float64).reshape(n, n, n)

    def walk(i, prob, ret, starts):
        if i == length - 1:
            yield prob, ret, starts
            return
        for j in range(1, cfg.max_segment_length + 1):
            if p[i, j - 1] > 0:
                e = i + j  # the segment ending at L-1 also holds step L-1
                r = sum(ll[t, i, e] for t in range(i, e + (e == length - 1))) - cfg.segment_penalty
                yield from walk(e, prob * p[i, j - 1], ret + r, starts + [i])

    total, expected, starts = 0.0, 0.0, np.zeros(n)
    for prob, ret, st in walk(0, 1.0, 0.0, []):
        total, expected = total + prob, expected + prob * ret
        starts[st] += prob
    assert total == pytest.approx(1.0, abs=1e-5)  # the candidates' probabilities are a distribution
    return expected, starts


@pytest.mark.parametrize("min_len", [1, 2])
def test_expected_return_and_segment_probabilities_match_enumeration(min_len):
    cfg = hips.Config(hidden_sizes=(8,), codebook_size=4, code_dim=2, max_segment_length=3,
                      min_segment_length=min_len, segment_penalty=0.3)
    num_steps, length = 8, 7  # one padded step
    model = hips._model(cfg, 2, 2)
    params = jax.jit(model.init)(jax.random.PRNGKey(0), jnp.zeros((1, 2)), jnp.zeros((1, 2)))
    params = jax.tree.map(lambda x: 3.0 * x, params)  # a detector far from uniform
    ns = jax.random.normal(jax.random.PRNGKey(1), (num_steps, 2))
    act = jax.random.normal(jax.random.PRNGKey(2), (num_steps, 2))

    @jax.jit
    def dynamic_program(params):
        det = hips_segments.detector(cfg, model, params, ns, jnp.arange(num_steps) < length)
        reward = hips_segments.segment_rewards(cfg, model, params, ns, act, det)
        return det.p, hips_segments.expected_return(det.p, reward, det.length), hips_segments.start_probabilities(det.p, det.length)

    p, value, starts = dynamic_program(params)
    want_value, want_starts = _enumerate(cfg, model, params, ns, act, length, np.asarray(p, np.float64))
    assert float(value) == pytest.approx(want_value, rel=1e-5)
    np.testing.assert_allclose(np.asarray(starts), want_starts, atol=1e-5)


# ------------------------------------------------------------------------------- learning
# Modes last 6..10 steps, so with H = 10 one segment per mode is possible and the segmentation
# that predicts actions best cuts exactly at the mode switches.
@pytest.fixture(scope="module")
def switching():
    return synthetic.switching_linear(num_trajectories=40, horizon=40, num_modes=3, seed=1,
                                      min_duration=6, max_duration=10)


CFG = hips.Config(hidden_sizes=(32,), codebook_size=8, code_dim=4, max_segment_length=10,
                  learning_rate=3e-3, batch_size=8, max_epochs=600, eval_every=50, patience=None)


@pytest.fixture(scope="module")
def fitted(switching):
    return hips.fit(switching, CFG, seeds=[0])


def _true_switches(ds):
    out = np.zeros(ds.mode.shape, bool)
    out[:, 1:] = (ds.mode[:, 1:] != ds.mode[:, :-1]) & ds.mask[:, 1:]
    return out


def _boundary_f1(pred, true, tolerance=1):
    """F1 of predicted segment starts (t >= 1) against the true switches, each matched within tolerance steps."""
    pred = pred.copy()
    pred[:, 0] = False
    hit_pred = hit_true = 0
    for p_row, t_row in zip(pred, true):
        p_idx, t_idx = np.flatnonzero(p_row), np.flatnonzero(t_row)
        hit_pred += sum(np.any(np.abs(t_idx - i) <= tolerance) for i in p_idx)
        hit_true += sum(np.any(np.abs(p_idx - i) <= tolerance) for i in t_idx)
    precision, recall = hit_pred / max(pred.sum(), 1), hit_true / max(true.sum(), 1)
    return 2 * precision * recall / max(precision + recall, 1e-12)


def _random_boundaries(pred, mask, rng):
    """As many boundaries per trajectory as `pred` has, at random valid steps t >= 1."""
    out = np.zeros_like(pred)
    for n, (row, m) in enumerate(zip(pred, mask)):
        k, length = int(row[1:].sum()), int(m.sum())
        out[n, 1 + rng.choice(length - 1, size=min(k, length - 1), replace=False)] = True
    return out


def _check_learned(result, switching, min_f1):
    test = switching.subset(result.test_indices)
    model = hips._result_model(result)
    untrained = jax.jit(model.init)(jax.random.PRNGKey(0), jnp.zeros((1, 2)), jnp.zeros((1, 2)))
    heldout = jax.jit(lambda p: hips_segments.heldout_log_likelihood(result.cfg, model, p, result.normalizer, test.to_jax()))
    before = float(heldout(untrained))
    assert result.test_ll[0] > before + 2.0, (result.test_ll, before)  # nats per step

    pred, true = np.asarray(hips.boundaries(result, test)), _true_switches(test)
    f1 = _boundary_f1(pred, true)
    chance = np.mean([_boundary_f1(_random_boundaries(pred, test.mask, np.random.default_rng(s)), true)
                      for s in range(5)])
    assert f1 >= min_f1 and f1 > chance + 0.3, (f1, chance)

    codes = np.asarray(hips.segment(result, test))
    rec = option_recovery(codes, test.mode, test.mask)
    assert rec["accuracy"] >= 0.8, rec  # a random labelling of 3 balanced modes scores about 1/3


def test_reinforce_learns_the_subgoal_structure(fitted, switching):
    _check_learned(fitted, switching, min_f1=0.8)


@pytest.mark.slow
def test_exact_gradient_learns_it_too(switching):
    cfg = dataclasses.replace(CFG, detector_gradient="exact", max_epochs=100, eval_every=25)
    _check_learned(hips.fit(switching, cfg, seeds=[0]), switching, min_f1=0.8)


def test_segment_labels_with_nan_padding_and_one_step_trajectories(fitted, switching):
    test = switching.subset(fitted.test_indices[:4])
    mask = np.arange(test.horizon)[None, :] < np.array([1, 2, 17, test.horizon])[:, None]
    obs = np.where(mask[..., None], test.obs, np.nan)  # padding may hold anything (data/demonstrations.py)
    short = Demonstrations.create(obs, test.act, mask, test.mode, test.reward, test.meta)
    codes, starts = np.asarray(hips.segment(fitted, short)), np.asarray(hips.boundaries(fitted, short))
    assert codes.shape == mask.shape and codes.dtype == np.int32
    assert np.all(codes[~mask] == -1) and np.all((codes[mask] >= 0) & (codes[mask] < CFG.codebook_size))
    assert not starts[~mask].any() and not starts[0].any() and starts[1:, 0].all()
    model = hips._result_model(fitted)
    params = jax.tree.map(lambda x: x[0], fitted.params)
    heldout = jax.jit(lambda p: hips_segments.heldout_log_likelihood(CFG, model, p, fitted.normalizer, short.to_jax()))
    assert np.isfinite(float(heldout(params)))


def test_policy_rolls_out_under_jit_and_vmap_with_a_fixed_carry(fitted, switching):
    params, init_carry, policy = hips.make_policy(fitted)
    goals = np.asarray(switching.meta["goals"])

    @jax.jit
    def rollout(params, keys):  # as envs/rollout.py calls a policy: vmap over episodes, scan over time
        def episode(key):
            def body(c, k):
                s, carry = c
                a, carry = policy(params, carry, s, k)
                return (s + 0.1 * a, carry), (s, carry)  # the expert's dynamics, dt = 0.1

            s0 = 0.1 * jax.random.normal(key, (2,))
            return jax.lax.scan(body, (s0, init_carry()), jax.random.split(key, 80))[1]

        return jax.vmap(episode)(keys)

    carry0 = init_carry()
    obs = jnp.asarray(switching.obs[0, 0])
    after = jax.eval_shape(lambda c: policy(params, c, obs, jax.random.PRNGKey(0))[1], carry0)
    assert jax.tree.structure(after) == jax.tree.structure(carry0)
    assert [(x.shape, x.dtype) for x in jax.tree.leaves(after)] == [(x.shape, x.dtype) for x in jax.tree.leaves(carry0)]

    states, carries = rollout(params, jax.random.split(jax.random.PRNGKey(3), 16))
    states, steps, codes = (np.asarray(x) for x in (states, carries.steps, carries.code))
    assert states.shape == (16, 80, 2) and np.all(np.isfinite(states))
    assert np.all((steps >= 1) & (steps <= CFG.max_segment_length))
    assert np.all((codes >= 0) & (codes < CFG.codebook_size))
    # Like the expert it heads for goals and turns to others: from the start, 1.5 from every
    # goal, it comes within 0.8 of one (the expert's median closest approach is 0.4 here),
    # and it uses more than one subgoal code per episode.
    dist = np.linalg.norm(states[:, :, None, :] - goals[None, None], axis=-1).min(-1)
    assert np.median(dist.min(1)) < 0.8, dist.min(1)
    assert np.mean([len(np.unique(c)) for c in codes]) >= 2, codes
