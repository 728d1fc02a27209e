"""Specifications of the SPFFO learner: EM identities, constraints, recovery, seeds, masks."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from spffo_jax import inference, spffo
from spffo_jax.data import synthetic
from spffo_jax.evaluation.metrics import option_recovery
from spffo_jax.spffo import constraints as cons, features, models


@pytest.fixture(scope="module")
def small_ds():
    return synthetic.switching_linear(num_trajectories=12, horizon=30, num_modes=3, seed=1, min_length=10)


@pytest.fixture(scope="module")
def small_cfg():
    return spffo.Config(restarts=1, num_options=3, hidden_sizes=(16, 16), batch_size=4, max_epochs=4, eval_every=2, patience=None)


def test_fisher_identity_grad_of_log_likelihood_equals_grad_of_q(small_ds, small_cfg):
    """At the current theta: grad log p(tau) = grad Q(theta; posteriors at theta held fixed)."""
    state = spffo.init_state(small_cfg, small_ds, jax.random.PRNGKey(0))
    batch = spffo.make_batch(small_ds, np.arange(6))

    def log_lik(params):
        return jnp.sum(spffo.marginal_log_likelihood(small_cfg, params, state.normalizer, batch))

    def q(params):
        chain = spffo.potentials(small_cfg, params, state.normalizer, batch)
        post = spffo.e_step(small_cfg, chain, batch.mask)
        return spffo.expected_log_likelihood(chain, post)

    g_ll, g_q = jax.grad(log_lik)(state.params), jax.grad(q)(state.params)
    for a, b in zip(jax.tree.leaves(g_ll), jax.tree.leaves(g_q)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-3, atol=2e-4)
    # And Q is not the likelihood: the identity is about gradients, not values.
    assert abs(float(log_lik(state.params)) - float(q(state.params))) > 1.0


def test_head_smoothing_spreads_the_low_level_weights_over_options_on_valid_steps_only():
    # A hand-made chain of 2 trajectories (the second padded after 2 steps), K = 3.
    k, steps = 3, 4
    key = jax.random.PRNGKey(7)
    log_emit = jax.random.normal(key, (2, steps, k))
    log_trans = jax.nn.log_softmax(jax.random.normal(jax.random.PRNGKey(8), (2, steps, k, k)), -1)
    log_init = jax.nn.log_softmax(jnp.zeros((2, k)), -1)
    chain = spffo.ChainPotentials(log_init, log_trans, log_emit)
    mask = jnp.array([[True] * 4, [True, True, False, False]])
    post = jax.vmap(inference.forward_backward)(log_init, log_trans, log_emit, mask)
    gamma = np.exp(np.asarray(post.log_gamma))
    rest = float(spffo.expected_log_likelihood(chain, post) - np.sum(gamma * np.asarray(log_emit)))
    emit = np.asarray(log_emit)
    for eps in (0.0, 0.3, 1.0):
        w = (1 - eps) * gamma + eps / k * np.asarray(mask)[..., None]
        np.testing.assert_allclose(float(spffo.expected_log_likelihood(chain, post, eps)),
                                   np.sum(w * emit) + rest, rtol=1e-5)
    # eps = 1: every head gets the same weight, 1/K per valid step; padding gets none.
    np.testing.assert_allclose(float(spffo.expected_log_likelihood(chain, post, 1.0)) - rest,
                               emit[np.asarray(mask)].sum() / k, rtol=1e-5)
    with pytest.raises(ValueError, match="head_smoothing"):
        spffo.Config(restarts=1, head_smoothing=1.5)


def test_beta_weighted_log_prob_keeps_the_likelihoods_optimum_and_reweights_the_mean():
    """beta = 0 is the log-density, value and gradient; for every beta the std's gradient
    vanishes where the likelihood's does (sigma = |a - mu|); beta = 1 gives the mean the
    gradient of squared error, whatever sigma; in between, (a - mu) sigma^(2 beta - 2)."""
    from spffo_jax.spffo.models import beta_weighted_log_prob, gaussian_log_prob

    act, mean, log_std = jnp.array([0.3, -1.0]), jnp.array([0.1, 0.5]), jnp.log(jnp.array([0.05, 2.0]))
    np.testing.assert_allclose(beta_weighted_log_prob(act, mean, log_std, 0.0), gaussian_log_prob(act, mean, log_std))
    for beta in (0.0, 0.5, 1.0):
        g_mean, g_log_std = jax.grad(beta_weighted_log_prob, argnums=(1, 2))(act, mean, log_std, beta)
        sigma = jnp.exp(log_std)
        np.testing.assert_allclose(g_mean, (act - mean) * sigma ** (2 * beta - 2), rtol=1e-5)
        at_optimum = jnp.log(jnp.abs(act - mean))
        np.testing.assert_allclose(jax.grad(beta_weighted_log_prob, argnums=2)(act, mean, at_optimum, beta), 0.0,
                                   atol=1e-5)
    g_ml = jax.grad(gaussian_log_prob, argnums=(1, 2))(act, mean, log_std)
    g_0 = jax.grad(beta_weighted_log_prob, argnums=(1, 2))(act, mean, log_std, 0.0)
    for a, b in zip(g_ml, g_0):
        np.testing.assert_allclose(a, b, rtol=1e-6)


def test_nll_beta_reweights_the_m_step_only(small_ds, small_cfg):
    """With nll_beta the update changes, the E-step does not: the likelihood the step reports
    (the E-step's) is the same, Q is not; out of [0, 1] the Config names the field."""
    state = spffo.init_state(small_cfg, small_ds, jax.random.PRNGKey(0))
    batch = spffo.make_batch(small_ds, np.arange(6))
    s0, m0 = spffo.make_train_step(small_cfg)(state, batch)
    s1, m1 = spffo.make_train_step(dataclasses.replace(small_cfg, nll_beta=0.5))(state, batch)
    np.testing.assert_allclose(float(m0["log_likelihood"]), float(m1["log_likelihood"]), rtol=1e-6)
    assert abs(float(m0["q"]) - float(m1["q"])) > 1e-3
    moved = [float(jnp.max(jnp.abs(a - b))) for a, b in zip(jax.tree.leaves(s0.params), jax.tree.leaves(s1.params))]
    assert max(moved) > 1e-6
    for bad in (-0.1, 1.5):
        with pytest.raises(ValueError, match="nll_beta"):
            spffo.Config(restarts=1, nll_beta=bad)


def test_train_step_ignores_padded_steps(small_ds, small_cfg):
    """Garbage on padded steps changes neither the loss nor the update."""
    step = spffo.make_train_step(small_cfg)
    state = spffo.init_state(small_cfg, small_ds, jax.random.PRNGKey(0))
    batch = spffo.make_batch(small_ds, np.arange(4))
    assert not bool(batch.mask.all())
    pad = ~batch.mask
    noisy = batch._replace(
        obs=jnp.where(pad[..., None], 1e3, batch.obs), act=jnp.where(pad[..., None], -1e3, batch.act)
    )
    s1, m1 = step(state, batch)
    s2, m2 = step(state, noisy)
    np.testing.assert_allclose(float(m1["loss"]), float(m2["loss"]), rtol=1e-6)
    for a, b in zip(jax.tree.leaves(s1.params), jax.tree.leaves(s2.params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)
    # One compiled program for both calls.
    assert step._cache_size() == 1


@pytest.mark.slow
def test_parallel_e_step_gives_the_same_update(small_ds, small_cfg):
    batch = spffo.make_batch(small_ds, np.arange(4))
    state = spffo.init_state(small_cfg, small_ds, jax.random.PRNGKey(0))
    seq_cfg = spffo.Config(**{**small_cfg.__dict__, "parallel_inference": False})
    par_cfg = spffo.Config(**{**small_cfg.__dict__, "parallel_inference": True})
    s1, m1 = spffo.make_train_step(seq_cfg)(state, batch)
    s2, m2 = spffo.make_train_step(par_cfg)(state, batch)
    np.testing.assert_allclose(float(m1["loss"]), float(m2["loss"]), rtol=1e-5)
    for a, b in zip(jax.tree.leaves(s1.params), jax.tree.leaves(s2.params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)


@pytest.mark.slow
def test_vmap_over_seeds_equals_separate_runs(small_ds, small_cfg):
    joint = spffo.fit(small_ds, small_cfg, seeds=(3, 5), progress=False)
    for i, seed in enumerate((3, 5)):
        alone = spffo.fit(small_ds, small_cfg, seeds=(seed,), progress=False)
        for a, b in zip(jax.tree.leaves(joint.member(i)), jax.tree.leaves(alone.member(0))):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(joint.selection_score[i], alone.selection_score[0], rtol=1e-4)
    # Different seeds really are different runs.
    a, b = (jax.tree.leaves(joint.member(i))[0] for i in (0, 1))
    assert not np.allclose(np.asarray(a), np.asarray(b))


def test_dual_ascent_enforces_a_task_constraint(small_ds):
    """A constraint the data violates: the mean of every option's action dimension 0 <= -1.

    Unconstrained, pi_L fits the data (mean action ~0); with the Lagrangian the multiplier
    grows while the constraint is violated and the fitted means end up near the bound
    (gradient descent-ascent oscillates about it, so the test averages the last epochs).
    """

    def mean_action_bound(inputs: cons.ConstraintInputs):
        w = inputs.gamma * inputs.mask[..., None]
        mean0 = jnp.sum(w * inputs.act_mean[..., 0]) / jnp.sum(w)
        return mean0 + 1.0

    task = cons.Constraint("mean_action", mean_action_bound, step_size=0.5)
    base = dict(num_options=2, hidden_sizes=(16,), batch_size=12, max_epochs=300, eval_every=50, patience=None,
                min_usage=None, learning_rate=3e-3)
    free = spffo.make_train_chunk(spffo.Config(restarts=1, **base), 12, 300)
    held = spffo.make_train_chunk(spffo.Config(restarts=1, **base, task_constraints=(task,)), 12, 300)
    data = spffo.make_batch(small_ds, np.arange(12))
    s_free = spffo.init_state(spffo.Config(restarts=1, **base), small_ds, jax.random.PRNGKey(0))
    s_held = spffo.init_state(spffo.Config(restarts=1, **base, task_constraints=(task,)), small_ds, jax.random.PRNGKey(0))
    _, m_free = jax.jit(free)(s_free, data)
    s_held, m_held = jax.jit(held)(s_held, data)
    c = np.asarray(m_held["constraint/mean_action"])
    assert c[0] > 0.5  # violated at the start
    assert c[-100:].mean() < 0.1, c[-100:].mean()  # held on average once the duals have settled
    assert np.asarray(m_held["multiplier/mean_action"]).max() > 1.0
    assert float(m_free["q"][-100:].mean()) > float(m_held["q"][-100:].mean())  # and it costs likelihood


def test_precomputed_features_travel_with_their_trajectories(small_ds, small_cfg):
    """Constraint.precompute runs once on the training data; every shuffled batch hands the
    constraint the features of its own trajectories (here 3 * obs, compared with the batch's obs)."""
    calls = []

    def precompute(obs, act, mask):
        calls.append(obs.shape)
        return {"scaled": 3.0 * obs}

    def misaligned(inputs: cons.ConstraintInputs):
        return jnp.max(jnp.abs(inputs.features["aligned"]["scaled"] - 3.0 * inputs.obs)) - 1.0

    task = cons.Constraint("aligned", misaligned, precompute=precompute)
    cfg = spffo.Config(**{**small_cfg.__dict__, "task_constraints": (task,)})
    data = spffo.make_batch(small_ds, np.arange(12), spffo.constraint_set(cfg))
    assert calls[-1] == small_ds.obs[:12].shape
    state = spffo.init_state(cfg, small_ds, jax.random.PRNGKey(0))
    _, metrics = jax.jit(spffo.make_train_chunk(cfg, 12, 4))(state, data)
    np.testing.assert_allclose(np.asarray(metrics["constraint/aligned"]), -1.0, atol=1e-5)
    # A batch without them is refused with the way to build one.
    with pytest.raises(ValueError, match="make_batch"):
        jax.jit(spffo.make_train_chunk(cfg, 12, 1))(state, spffo.make_batch(small_ds, np.arange(12)))


@pytest.mark.slow
def test_precomputed_features_are_kept_for_a_resume(small_ds, small_cfg, tmp_path):
    """fit keeps what a constraint precomputes beside its checkpoints: a resume reads it back
    instead of computing it again; other trajectories get their own."""
    calls = []

    def precompute(obs, act, mask):
        calls.append(obs.shape)
        return {"scaled": {"obs": 3.0 * obs}}

    def misaligned(inputs: cons.ConstraintInputs):
        return jnp.max(jnp.abs(inputs.features["aligned"]["scaled"]["obs"] - 3.0 * inputs.obs)) - 1.0

    task = cons.Constraint("aligned", misaligned, precompute=precompute)
    cfg = spffo.Config(**{**small_cfg.__dict__, "task_constraints": (task,)})
    run = tmp_path / "run"
    spffo.fit(small_ds, cfg, out_dir=run, progress=False)
    assert len(calls) == 1 and len(list(run.glob("features-*.msgpack"))) == 1
    longer = spffo.Config(**{**cfg.__dict__, "max_epochs": cfg.max_epochs + cfg.eval_every})
    spffo.fit(small_ds, longer, out_dir=run, resume=True, progress=False)
    assert len(calls) == 1  # read back
    last = json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])
    assert last["epoch"] == longer.max_epochs and abs(last["constraint/aligned"] + 1.0) < 1e-5  # the right features
    shifted = dataclasses.replace(small_ds, obs=small_ds.obs + 1.0)
    batch = features.train_batch(shifted, spffo.constraint_set(cfg), run)
    assert len(calls) == 2 and len(list(run.glob("features-*.msgpack"))) == 2
    np.testing.assert_allclose(np.asarray(batch.features["aligned"]["scaled"]["obs"]), 3.0 * np.asarray(batch.obs))


def test_features_are_shared_by_runs_on_the_same_demos(small_ds, tmp_path, monkeypatch):
    """A new run on the same demos reads the shared cache; an edited precompute module or
    SPFFO_CACHE_DIR=off computes them again."""
    monkeypatch.setenv("SPFFO_CACHE_DIR", str(tmp_path / "cache"))
    calls = []

    def precompute(obs, act, mask):
        calls.append(obs.shape)
        return {"scaled": {"obs": 3.0 * obs}}

    task = [cons.Constraint("aligned", lambda inputs: jnp.zeros(()), precompute=precompute)]
    features.train_batch(small_ds, task, tmp_path / "a")
    assert len(calls) == 1 and len(list((tmp_path / "cache" / "features").glob("features-*.msgpack"))) == 1
    batch = features.train_batch(small_ds, task, tmp_path / "b")  # another run: read, and kept for its resume
    assert len(calls) == 1 and len(list((tmp_path / "b").glob("features-*.msgpack"))) == 1
    np.testing.assert_allclose(np.asarray(batch.features["aligned"]["scaled"]["obs"]), 3.0 * np.asarray(batch.obs))
    monkeypatch.setattr(features, "_source", lambda fn: b"an edited module")
    features.train_batch(small_ds, task, tmp_path / "c")
    assert len(calls) == 2
    monkeypatch.setenv("SPFFO_CACHE_DIR", "off")
    assert features.shared_dir() is None
    features.train_batch(small_ds, task, tmp_path / "d")
    assert len(calls) == 3 and len(list((tmp_path / "cache" / "features").glob("*"))) == 2


def test_dual_ascent_projection():
    c_ineq = cons.Constraint("a", lambda x: x, step_size=0.5)
    c_eq = cons.Constraint("b", lambda x: x, equality=True, step_size=0.5)
    duals = cons.DualState((jnp.array([0.2, 0.0]), jnp.array([0.0])))
    new = cons.dual_ascent([c_ineq, c_eq], [jnp.array([-1.0, 2.0]), jnp.array([-1.0])], duals)
    np.testing.assert_allclose(np.asarray(new.multipliers[0]), [0.0, 1.0])  # projected onto lambda >= 0
    np.testing.assert_allclose(np.asarray(new.multipliers[1]), [-0.5])  # equalities are not projected


def test_usage_constraint_prevents_collapse():
    """Two true modes, three options: unconstrained EM lets an option die; epsilon keeps each alive.

    Gradient descent-ascent oscillates about the constraint, so usage is averaged over the
    last epochs (the averaged iterate is what the Lagrangian guarantees).
    """
    ds = synthetic.switching_linear(num_trajectories=16, horizon=40, num_modes=2, seed=2)
    data = spffo.make_batch(ds, np.arange(16))
    usage = {}
    for eps in (None, 0.2):
        cfg = spffo.Config(restarts=1, num_options=3, hidden_sizes=(16,), batch_size=16, max_epochs=600, eval_every=600,
                           patience=None, min_usage=eps, usage_step_size=5.0, learning_rate=3e-3)
        states = jax.tree.map(lambda *xs: jnp.stack(xs), *[spffo.init_state(cfg, ds, jax.random.PRNGKey(s)) for s in (0, 1)])
        chunk = jax.jit(jax.vmap(spffo.make_train_chunk(cfg, 16, 600), in_axes=(0, None)))
        _, m = chunk(states, data)
        usage[eps] = np.asarray(m["usage"])[:, -200:].mean(1)  # [seed, K]
    assert usage[None].min() < 0.1, usage[None]  # an option collapses without the constraint
    assert usage[0.2].min() > 0.18, usage[0.2]  # and keeps its share with it


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="num_options"):
        spffo.Config(restarts=1, num_options=0)
    with pytest.raises(ValueError, match="test_fraction"):
        spffo.Config(restarts=1, test_fraction=1.5)
    with pytest.raises(ValueError, match="validation_fraction"):
        spffo.Config(restarts=1, validation_fraction=0.0)
    with pytest.raises(ValueError, match="min_usage"):
        spffo.Config(restarts=1, num_options=4, min_usage=0.3)


@pytest.fixture(scope="module")
def two_epoch_fit(small_ds, small_cfg):
    """A model that is barely trained: what the policy and shape checks below need of one."""
    return spffo.fit(small_ds, spffo.Config(**{**small_cfg.__dict__, "max_epochs": 2}), progress=False)


def test_model_rejects_data_of_other_dimensions(two_epoch_fit):
    other = synthetic.switching_linear(num_trajectories=3, horizon=10, num_modes=2, obs_dim=3, seed=0)
    with pytest.raises(ValueError, match="obs_dim=3"):
        spffo.segment(two_epoch_fit, other)


def test_policy_runs_in_a_jitted_vmapped_rollout(small_ds, small_cfg, two_epoch_fit):
    result = two_epoch_fit
    params, init_carry, policy = spffo.make_policy(result)

    def rollout(key):
        def step(carry, key_t):
            s, pc = carry
            a, pc = policy(params, pc, s, key_t)
            return (s + 0.1 * a, pc), (a, pc.option)

        return jax.lax.scan(step, (jnp.zeros(2), init_carry()), jax.random.split(key, 25))[1]

    acts, opts = jax.jit(jax.vmap(rollout))(jax.random.split(jax.random.PRNGKey(0), 8))
    assert acts.shape == (8, 25, 2) and opts.shape == (8, 25)
    assert np.all((np.asarray(opts) >= 0) & (np.asarray(opts) < small_cfg.num_options))
    assert np.all(np.isfinite(np.asarray(acts)))


def test_marginal_policy_acts_with_the_belief_weighted_mean_of_the_option_heads(small_ds, small_cfg, two_epoch_fit):
    result = two_epoch_fit
    params, init_carry, marginal = spffo.make_policy(result, sample_option=False, marginal=True)
    _, _, argmax = spffo.make_policy(result, sample_option=False)
    obs = jax.random.normal(jax.random.PRNGKey(3), (6, small_ds.obs_dim))
    carry_m, carry_a = init_carry(), init_carry()
    for t in range(obs.shape[0]):
        key = jax.random.PRNGKey(t)
        a_m, carry_m = marginal(params, carry_m, obs[t], key)
        a_a, carry_a = argmax(params, carry_a, obs[t], key)
        # the same belief and option; by hand: sum_o b_t(o) mean_o(s_t) against the argmax head
        np.testing.assert_array_equal(np.asarray(carry_m.log_belief), np.asarray(carry_a.log_belief))
        _, mean, _ = spffo.heads(result.cfg, small_ds.act_dim, params, result.normalizer, obs[t])
        belief = np.exp(np.asarray(carry_m.log_belief[: small_cfg.num_options], np.float64))
        np.testing.assert_allclose(np.asarray(a_m), belief @ np.asarray(mean, np.float64), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(np.asarray(a_a), np.asarray(mean)[int(carry_a.option)], rtol=1e-6)
        assert int(carry_m.option) == int(np.argmax(belief))
    assert belief.max() < 0.999 and not np.allclose(np.asarray(a_m), np.asarray(a_a))  # a split belief blends heads
    with pytest.raises(ValueError, match="sample_option=False"):
        spffo.make_policy(result, sample_option=True, marginal=True)


def test_most_likely_option_is_the_filtered_marginal_of_the_option_chain():
    # Brute force: P(o_t | s_{0:t}) by enumerating every option sequence o_0..o_t of a K=3 chain
    # with step-dependent transitions (row K: the start), against choose_option's filter.
    import itertools

    k, steps = 3, 5
    logits = jax.random.normal(jax.random.PRNGKey(4), (steps, k + 1, k)) + 2.0 * jnp.eye(k + 1, k)
    log_trans = jax.nn.log_softmax(logits, axis=-1)
    carry = spffo.initial_carry(k)
    for t in range(steps):
        option, carry = spffo.choose_option(log_trans[t], carry, jax.random.PRNGKey(t), sample=False)
        marginal = np.zeros(k)
        for seq in itertools.product(range(k), repeat=t + 1):
            prev = [k, *seq[:-1]]
            marginal[seq[-1]] += np.exp(sum(float(log_trans[i, prev[i], seq[i]]) for i in range(t + 1)))
        np.testing.assert_allclose(np.exp(np.asarray(carry.log_belief[:k])), marginal, rtol=1e-5, atol=1e-6)
        assert int(option) == int(np.argmax(marginal)) and float(carry.log_belief[k]) == -np.inf


def test_most_likely_option_leaves_a_sticky_option_where_greedy_chaining_does_not():
    # Stay 0.6, else the next option: greedy chaining (argmax of its own row) never moves; the
    # filtered chain's mass drifts forward and its most likely option follows the cycle.
    k = 3
    stay = jnp.log(0.6 * jnp.eye(k) + 0.4 * jnp.roll(jnp.eye(k), 1, axis=1))
    log_trans = jnp.concatenate([stay, jnp.log(jnp.eye(k)[:1])], axis=0)
    carry, greedy, chosen = spffo.initial_carry(k), 0, []
    for t in range(12):
        option, carry = spffo.choose_option(log_trans, carry, jax.random.PRNGKey(t), sample=False)
        chosen.append(int(option))
        greedy = int(jnp.argmax(log_trans[greedy if t else k]))
    assert greedy == 0 and len(set(chosen)) == k
    # sampling draws from the row of the option actually taken
    draws = [int(spffo.choose_option(log_trans, spffo.PolicyCarry(jnp.asarray(1), carry.log_belief),
                                     jax.random.PRNGKey(i), sample=True)[0]) for i in range(200)]
    assert set(draws) == {1, 2} and 0.5 < draws.count(1) / 200 < 0.7


# --------------------------------------------------------------------------- recovery


@pytest.fixture(scope="module")
def recovery_data():
    return synthetic.switching_linear(num_trajectories=200, horizon=100, num_modes=4, seed=0)


@pytest.fixture(scope="module")
def recovery_fit(recovery_data):
    # Only the number of options, the epochs and the seed: the defaults must do the rest.
    return spffo.fit(recovery_data, spffo.Config(restarts=1, num_options=4, max_epochs=600, seed=0), progress=False)


def test_spffo_recovers_hidden_modes_on_held_out_trajectories(recovery_data, recovery_fit):
    test = recovery_data.subset(recovery_fit.test_indices)
    pred = np.asarray(spffo.segment(recovery_fit, test))
    rec = option_recovery(pred, test.mode, test.mask)
    assert rec["accuracy"] >= 0.9, rec
    # Posterior marginals agree with the Viterbi path on most steps.
    post = np.asarray(spffo.posterior(recovery_fit, test)).argmax(-1)
    assert np.mean(post[test.mask] == pred[test.mask]) > 0.95


def test_spffo_beats_markov_bc_on_held_out_likelihood(recovery_data, recovery_fit):
    bc = spffo.fit(recovery_data, spffo.Config(restarts=1, num_options=1, max_epochs=600, seed=0), progress=False)
    assert recovery_fit.test_ll[0] > bc.test_ll[0] + 0.5, (recovery_fit.test_ll, bc.test_ll)
    # The reported held-out and test scores are the per-step log-likelihoods of those splits.
    for idx, reported in ((recovery_fit.validation_indices, recovery_fit.heldout_ll),
                          (recovery_fit.test_indices, recovery_fit.test_ll)):
        part = recovery_data.subset(idx)
        ll = np.asarray(spffo.log_likelihood(recovery_fit, part))
        np.testing.assert_allclose(ll.sum() / part.lengths.sum(), reported[0], rtol=1e-4)


def test_train_window_trains_on_pieces_of_the_trajectories(small_ds, small_cfg):
    import dataclasses

    whole = spffo.fit(small_ds, small_cfg, seeds=(0,), progress=False)
    # pieces as long as the horizon are the trajectories themselves: the same fit
    same = spffo.fit(small_ds, dataclasses.replace(small_cfg, train_window=small_ds.horizon), seeds=(0,), progress=False)
    for a, b in zip(jax.tree.leaves(whole.params), jax.tree.leaves(same.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    short = spffo.fit(small_ds, dataclasses.replace(small_cfg, train_window=5), seeds=(0,), progress=False)
    assert not np.allclose(np.asarray(jax.tree.leaves(short.params)[0]), np.asarray(jax.tree.leaves(whole.params)[0]))
    # held-out scores are of whole trajectories either way
    assert short.heldout_ll.shape == whole.heldout_ll.shape == short.test_ll.shape == (1,)
    with pytest.raises(ValueError, match="train_window"):
        spffo.Config(restarts=1, train_window=0)


def test_only_constraints_that_ask_for_it_are_differentiated_through_the_e_step(small_ds, small_cfg):
    """With the usage constraint on (it needs the posterior's gradient), a task constraint that
    reads the posterior without asking for it sees the fixed posterior: no gradient through
    forward-backward reaches theta from it. The usage constraint's does."""
    from spffo_jax.spffo import objective

    reads_gamma = cons.Constraint("reads_gamma", lambda x: jnp.sum(x.gamma[..., 0] * x.mask) / jnp.sum(x.mask))
    cfg = spffo.Config(**{**small_cfg.__dict__, "task_constraints": (reads_gamma,)})
    assert [c.name for c in spffo.constraint_set(cfg)] == ["option_usage", "reads_gamma"]
    state = spffo.init_state(cfg, small_ds, jax.random.PRNGKey(0))
    batch = spffo.make_batch(small_ds, np.arange(4))

    def value(params, which):
        inputs = objective._e_and_constraint_inputs(cfg, params, state.normalizer, batch)[2]
        return spffo.constraint_set(cfg)[which].fn(inputs[which])[..., 0] if which == 0 else \
            spffo.constraint_set(cfg)[which].fn(inputs[which])

    g_task = jax.grad(lambda p: value(p, 1))(state.params)
    g_usage = jax.grad(lambda p: jnp.sum(value(p, 0)))(state.params)
    assert max(float(jnp.max(jnp.abs(x))) for x in jax.tree.leaves(g_task)) == 0.0
    assert max(float(jnp.max(jnp.abs(x))) for x in jax.tree.leaves(g_usage)) > 0.0


def test_the_usage_constraint_gradient_is_finite_on_padded_demos(small_ds, small_cfg):
    """The usage constraint is differentiated through forward-backward; padded steps (small_ds
    has trajectories of 10-30 steps) and exact zeros must not make that gradient NaN."""
    from spffo_jax.spffo import objective

    assert not small_ds.mask.all()  # padding present
    cfg = spffo.Config(**{**small_cfg.__dict__, "min_usage": 0.2})
    state = spffo.init_state(cfg, small_ds, jax.random.PRNGKey(0))
    batch = spffo.make_batch(small_ds, np.arange(small_ds.num_trajectories))

    def usage_penalty(params):
        inputs = objective._e_and_constraint_inputs(cfg, params, state.normalizer, batch)[2]
        return jnp.sum(spffo.constraint_set(cfg)[0].fn(inputs[0]))

    grads = jax.grad(usage_penalty)(state.params)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(grads))
    step = spffo.make_train_step(cfg)
    for _ in range(5):
        state, metrics = step(state, batch)
    assert np.isfinite(float(metrics["loss"])) and all(np.all(np.isfinite(np.asarray(x)))
                                                        for x in jax.tree.leaves(state.params))


# ------------------------------------------------------------------ warm start from labels


def test_label_posterior_is_the_labels_own_chain_on_valid_steps():
    labels = jnp.array([[0, 0, 2, 1], [1, 2, 0, 0]])
    mask = jnp.array([[True] * 4, [True, True, False, False]])
    post = spffo.label_posterior(labels, mask, 3)
    gamma, xi = np.exp(np.asarray(post.log_gamma)), np.exp(np.asarray(post.log_xi))
    np.testing.assert_array_equal(gamma[0], np.eye(3)[[0, 0, 2, 1]])
    np.testing.assert_array_equal(gamma[1, :2], np.eye(3)[[1, 2]])
    assert (gamma[1, 2:] == 0).all() and (xi[1, 2:] == 0).all() and (xi[:, 0] == 0).all()  # padding, t = 0
    assert xi[0, 2, 0, 2] == 1 and xi[0, 3, 2, 1] == 1 and xi[1, 1, 1, 2] == 1
    np.testing.assert_array_equal(xi.sum(-1)[:, 1:], gamma[:, :-1] * np.asarray(mask)[:, 1:, None])  # sum_o xi = gamma_{t-1}


def test_warm_start_names_the_options_after_the_labels(small_ds):
    """Trained on the labels alone (the warm start lasting the whole fit), option k is label k:
    with the true modes permuted as labels, the options recover the permutation, not the
    identity; without the labels the same fit's option names are arbitrary."""
    perm = np.array([2, 0, 1])
    ds = synthetic.switching_linear(num_trajectories=24, horizon=40, num_modes=3, seed=3)
    cfg = spffo.Config(restarts=1, num_options=3, hidden_sizes=(16, 16), batch_size=8, max_epochs=60, eval_every=20,
                       patience=None, learning_rate=3e-3, label_warmup_steps=10**6, min_usage=None)
    result = spffo.fit(ds, cfg, seeds=[0], progress=False, init_labels=perm[ds.mode])
    test = ds.subset(result.test_indices)
    path = np.asarray(spffo.segment(result, test, 0))
    assert (path == perm[test.mode])[test.mask].mean() > 0.9


def test_warm_start_rejects_bad_labels_before_writing(small_ds, small_cfg, tmp_path):
    labels = np.zeros(small_ds.mask.shape, np.int32)
    with pytest.raises(ValueError, match=r"shape \(12, 30\)"):
        spffo.fit(small_ds, small_cfg, init_labels=labels[:, :5], out_dir=tmp_path, progress=False)
    with pytest.raises(ValueError, match="int labels"):
        spffo.fit(small_ds, small_cfg, init_labels=labels.astype(float), out_dir=tmp_path, progress=False)
    bad = labels.copy()
    bad[4, 3] = 3
    with pytest.raises(ValueError, match="label 3 at trajectory 4, step 3"):
        spffo.fit(small_ds, small_cfg, init_labels=bad, out_dir=tmp_path, progress=False)
    assert not any(tmp_path.iterdir())


def test_switch_rate_is_the_posterior_expected_number_of_switches_per_transition():
    """Brute force over every option path of two tiny chains (one padded): the dwell constraint's
    rate is E[#{t : o_t != o_{t-1}}] under p(o | tau), over the valid (t-1, t) pairs."""
    import itertools

    k, t = 2, 4
    rng = np.random.default_rng(3)
    mask = np.array([[1, 1, 1, 1], [1, 1, 1, 0]], bool)
    chains = [(rng.normal(size=k), rng.normal(size=(t, k, k)), rng.normal(size=(t, k))) for _ in range(2)]
    expected, pairs = 0.0, 0
    xis = []
    for (log_init, log_trans, log_emit), m in zip(chains, mask):
        length = int(m.sum())
        log_trans = log_trans - jax.scipy.special.logsumexp(log_trans, axis=-1, keepdims=True)
        log_init = log_init - jax.scipy.special.logsumexp(log_init)
        weights, switches = [], []
        for path in itertools.product(range(k), repeat=length):
            lp = log_init[path[0]] + log_emit[0, path[0]]
            lp += sum(log_trans[s, path[s - 1], path[s]] + log_emit[s, path[s]] for s in range(1, length))
            weights.append(np.exp(lp))
            switches.append(sum(path[s] != path[s - 1] for s in range(1, length)))
        expected += np.dot(weights, switches) / np.sum(weights)
        pairs += length - 1
        post = inference.forward_backward(jnp.asarray(log_init), jnp.asarray(log_trans), jnp.asarray(log_emit),
                                          jnp.asarray(m))
        xis.append(np.exp(np.asarray(post.log_xi)))
    inputs = cons.ConstraintInputs(None, None, jnp.asarray(mask), None, None, None, None, xi=jnp.asarray(np.stack(xis)))
    np.testing.assert_allclose(float(cons.switch_rate(inputs.xi, inputs.mask)), expected / pairs, rtol=1e-5)
    dwell = cons.min_option_dwell(4.0)
    assert dwell.needs_posterior_grad
    np.testing.assert_allclose(float(dwell.fn(inputs)), expected / pairs - 0.25, rtol=1e-5)
    with pytest.raises(ValueError, match="xi"):
        dwell.fn(inputs._replace(xi=None))


def test_dwell_constraint_makes_the_posterior_switch_less_often():
    """Modes that switch every 5-12 steps: unconstrained EM follows them; with min_dwell = 60 the
    posterior's switch rate is held near 1/60 (averaged over the last epochs, as for usage)."""
    ds = synthetic.switching_linear(num_trajectories=16, horizon=60, num_modes=2, seed=4, min_duration=5, max_duration=12)
    data = spffo.make_batch(ds, np.arange(16))
    rate = {}
    for dwell in (None, 60.0):
        cfg = spffo.Config(restarts=1, num_options=2, hidden_sizes=(16,), batch_size=16, max_epochs=400, eval_every=400,
                           patience=None, min_usage=None, learning_rate=3e-3, min_dwell=dwell)
        state = spffo.init_state(cfg, ds, jax.random.PRNGKey(0))
        state, _ = jax.jit(spffo.make_train_chunk(cfg, 16, 400))(state, data)
        post = spffo.e_step(cfg, spffo.potentials(cfg, state.params, state.normalizer, data), data.mask)
        rate[dwell] = float(cons.switch_rate(jnp.exp(post.log_xi), data.mask))
    assert rate[None] > 0.05, rate  # EM follows the modes' switches (about 1 in 8 steps)
    assert rate[60.0] < 2.0 / 60, rate  # the prior holds them to a few per trajectory


def test_heldout_score_penalises_switching_above_the_dwell_prior_only(small_ds, small_cfg, two_epoch_fit):
    """Without min_dwell the score is the held-out log-likelihood per step; a dwell the model
    already meets (D = 1) leaves it unchanged; a long one lowers it for the same parameters."""
    test = spffo.make_batch(small_ds, np.arange(len(small_ds.mask)))
    params, norm = jax.tree.map(lambda x: x[0], two_epoch_fit.params), two_epoch_fit.normalizer
    ll = float(jnp.sum(spffo.marginal_log_likelihood(small_cfg, params, norm, test)) / jnp.sum(test.mask))
    score = {d: float(spffo.heldout_score(dataclasses.replace(small_cfg, min_dwell=d), params, norm, test))
             for d in (None, 1.0, 1000.0)}
    np.testing.assert_allclose([score[None], score[1.0]], [ll, ll], rtol=1e-5)
    assert score[1000.0] < ll - 10.0, score  # a barely trained pi_H switches on ~1 step in 5


def test_config_rejects_a_dwell_below_one_step():
    with pytest.raises(ValueError, match="min_dwell"):
        spffo.Config(restarts=1, min_dwell=0.5)
    with pytest.raises(ValueError, match="steps must be >= 1"):
        cons.min_option_dwell(0.0)


def test_min_std_floors_every_head_and_the_e_steps_emissions(small_ds, small_cfg, two_epoch_fit):
    """Config.min_std raises the floor of pi_L's std for the whole model: the heads' log-std is
    at least log(min_std) everywhere, the means do not move, the E-step's emissions are the
    floored densities, and None keeps the model bit for bit."""
    small_cfg = dataclasses.replace(small_cfg, min_std=None)  # the unfloored model (the default floors at 0.3)
    params, norm = jax.tree.map(lambda x: x[0], two_epoch_fit.params), two_epoch_fit.normalizer
    obs = jnp.asarray(small_ds.obs[:4])
    _, _, log_std = spffo.heads(small_cfg, small_ds.act_dim, params, norm, obs)
    floor = float(jnp.exp(jnp.max(log_std))) * 2.0  # above every std of this fit
    floored = dataclasses.replace(small_cfg, min_std=floor)
    _, mean_f, log_std_f = spffo.heads(floored, small_ds.act_dim, params, norm, obs)
    np.testing.assert_allclose(np.asarray(log_std_f), np.log(floor), rtol=1e-6)
    _, mean, _ = spffo.heads(small_cfg, small_ds.act_dim, params, norm, obs)
    np.testing.assert_array_equal(np.asarray(mean_f), np.asarray(mean))  # the floor moves no mean
    none = dataclasses.replace(small_cfg, min_std=None)
    np.testing.assert_array_equal(np.asarray(spffo.heads(none, small_ds.act_dim, params, norm, obs)[2]),
                                  np.asarray(log_std))
    # The E-step's emissions are the floored heads' densities.
    batch = spffo.make_batch(small_ds, np.arange(4))
    emit = spffo.potentials(floored, params, norm, batch).log_emit
    want = models.gaussian_log_prob(batch.act[:, :, None, :], mean, jnp.full_like(log_std, np.log(floor)))
    np.testing.assert_allclose(np.asarray(emit), np.asarray(want), rtol=1e-5, atol=1e-5)


def test_config_rejects_a_std_floor_outside_the_models_range():
    for bad in (0.0, -0.1, 1e-4, 10.0):
        with pytest.raises(ValueError, match="min_std"):
            spffo.Config(restarts=1, min_std=bad)


def test_a_resume_past_the_label_warmup_makes_no_starts_and_reaches_the_same_fit(small_ds, small_cfg, tmp_path,
                                                                                   monkeypatch):
    """The starts' labels steer only the first label_warmup_steps Adam steps: a resume whose
    checkpoint is past them does not make them again (minutes on ant) and ends where the
    uninterrupted run ends; a resume inside the warm-up makes them."""
    from spffo_jax.spffo import warm_start

    cfg = dataclasses.replace(small_cfg, init="linear_hmm", label_warmup_steps=2, max_epochs=4, eval_every=2,
                              train_window=None, min_std=None, decision_weight=None)
    longer = dataclasses.replace(cfg, max_epochs=8)
    whole = spffo.fit(small_ds, longer, out_dir=tmp_path / "whole", progress=False)
    spffo.fit(small_ds, cfg, out_dir=tmp_path / "cut", progress=False)
    made = []
    real = warm_start.labels_for
    monkeypatch.setattr(warm_start, "labels_for", lambda *a, **k: made.append(a[0]) or real(*a, **k))
    resumed = spffo.fit(small_ds, longer, out_dir=tmp_path / "cut", resume=True, progress=False)
    assert made == []
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6), resumed.params, whole.params)
    np.testing.assert_allclose(resumed.heldout_ll, whole.heldout_ll, rtol=1e-5)
    # inside the warm-up (1000 steps), the resume makes the labels it still needs
    inside = dataclasses.replace(cfg, label_warmup_steps=1000)
    spffo.fit(small_ds, inside, out_dir=tmp_path / "inside", progress=False)
    spffo.fit(small_ds, dataclasses.replace(inside, max_epochs=8), out_dir=tmp_path / "inside", resume=True,
              progress=False)
    assert made == ["linear_hmm", "linear_hmm"]  # the fit's, and its resume's again
