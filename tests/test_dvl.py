"""ReCOIL (DVL): the chi^2 dual reaches its closed-form optimum, transitions and terminal
steps are read off the mask, and on the circling linear expert plus random-action data the
advantage favours expert actions and the extracted policy beats BC on the pooled data."""

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from spffo_jax.baselines import dvl, iswbc
from spffo_jax.data import Demonstrations
from tests.test_iswbc import bc_on_union, expert_mean, imperfect_problem, policy_error


def _bandit(num_expert, num_supp):
    """One-step episodes ending in a terminal state (length 1 of horizon 2) at one state:
    the expert always plays a = +1, the supplementary data +1 or -1 alternately."""
    def demos(actions):
        n = len(actions)
        act = np.zeros((n, 2, 1), np.float32)
        act[:, 0, 0] = actions
        mask = np.zeros((n, 2), bool)
        mask[:, 0] = True
        return Demonstrations.create(np.zeros((n, 2, 1), np.float32), act, mask)

    return demos(np.ones(num_expert)), demos(np.where(np.arange(num_supp) % 2 == 0, 1.0, -1.0))


def test_chi2_dual_reaches_its_closed_form_optimum():
    # Q(s, a) - gamma V(s') = 2 beta d_E / (beta d_E + (1 - beta) d_S) at the optimum; with a
    # terminal successor (value 0) that is Q itself. d_S is the union: 4 expert (+1) and 8
    # supplementary (4 x +1, 4 x -1) pairs, so d_S(+1) = 2/3, d_E(+1) = 1 and, for beta = 1/2,
    # Q(+1) = 1 / (1/2 + 1/3) = 1.2, Q(-1) = 0; V = log E_{d_S} exp(Q) (Gumbel regression, T_V = 1).
    expert, supp = _bandit(5, 8)
    cfg = dvl.Config(critic_hidden_sizes=(16,), hidden_sizes=(8,), test_fraction=0.2)
    train, _, normalizer = iswbc.union_batch(expert, supp, dataclasses.replace(cfg, test_fraction=0.0))
    assert int(train.expert.sum()) == 4 and bool(train.terminal.all())
    model, critics = dvl.GaussianPolicy(1, cfg.hidden_sizes), dvl.Critics(cfg.critic_hidden_sizes)
    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    params = {"pi": model.init(k1, jnp.zeros((1, 1))), **critics.init(k2, 1, 1)}
    opt = optax.adam(1e-2)

    @jax.jit
    def steps(params, state):
        def one(c, _):
            p, s = c
            g = jax.grad(lambda p: sum(dvl.recoil_losses(cfg, critics, model, normalizer, p, train).values()))(p)
            u, s = opt.update(g, s, p)
            return (optax.apply_updates(p, u), s), None
        return jax.lax.scan(one, (params, state), None, length=800)[0]

    params, _ = steps(params, opt.init(params))
    s0 = normalizer(jnp.zeros((2, 1)))
    q1, q2 = critics.qs(params, s0, jnp.array([[1.0], [-1.0]]))
    v = float(critics.value(params, s0)[0])
    print(f"Q1 {np.asarray(q1)}, Q2 {np.asarray(q2)}, V {v:.3f}")
    np.testing.assert_allclose(np.asarray(q1), [1.2, 0.0], atol=0.05)
    np.testing.assert_allclose(np.asarray(q2), [1.2, 0.0], atol=0.05)
    assert v == pytest.approx(np.log(2 / 3 * np.exp(1.2) + 1 / 3), abs=0.05)


def test_transitions_terminal_and_time_limit_ends():
    obs = np.arange(12, dtype=np.float32).reshape(2, 6, 1)
    mask = np.array([[1, 1, 1, 0, 0, 0], [1, 1, 1, 1, 1, 1]], bool)  # a fall at t=2; a full-length run
    ds = Demonstrations.create(obs, np.zeros((2, 6, 1), np.float32), mask)
    halves = dvl.Config(validation_fraction=0.5, test_fraction=0.0)
    train = iswbc.union_batch(ds, ds, halves)[0]
    next_obs, has_next, terminal = dvl.transitions(train)
    for i, length in enumerate(np.asarray(train.mask).sum(1)):
        assert np.asarray(has_next[i]).tolist() == [t < length - 1 for t in range(6)]
        assert np.asarray(terminal[i]).tolist() == [t == length - 1 and length < 6 for t in range(6)]
        np.testing.assert_array_equal(np.asarray(next_obs[i, : length - 1]), np.asarray(train.obs[i, 1:length]))
    off = iswbc.union_batch(ds, ds, halves, early_end_is_terminal=False)[0]
    assert not np.asarray(dvl.transitions(off)[2]).any()


@pytest.fixture(scope="module")
def problem():
    return imperfect_problem()


@pytest.fixture(scope="module")
def fitted(problem):
    expert, supp, _, _ = problem
    # No test split: the expert demos train as many as before it (the margin over BC was set on them).
    cfg = dvl.Config(hidden_sizes=(32,), critic_hidden_sizes=(32,), max_epochs=200, eval_every=40, patience=None,
                     learning_rate=3e-3, batch_size=8, test_fraction=0.0)
    t0 = time.time()
    res = dvl.fit(expert, cfg, seeds=[0, 1], supplementary=supp)
    print(f"ReCOIL fit: {time.time() - t0:.1f} s")
    return res


def test_advantage_favours_expert_actions(problem, fitted):
    expert, supp, supp_random, _ = problem
    adv_expert = dvl.advantage(fitted, expert.obs, expert.act)
    adv_random = dvl.advantage(fitted, supp.obs, supp.act)
    # the same states with the expert's mean action instead of the random one
    adv_swapped = dvl.advantage(fitted, supp.obs, expert_mean(supp.obs))
    assert adv_expert.shape == (2,) + expert.mask.shape
    for seed in range(2):
        a_e, a_r, a_s = adv_expert[seed][expert.mask], adv_random[seed][supp_random], adv_swapped[seed][supp_random]
        print(f"seed {seed} Q - V: expert demos {a_e.mean():.3f}, random steps {a_r.mean():.3f}, "
              f"expert action at those states {a_s.mean():.3f}")
        assert a_e.mean() > a_r.mean() + 0.5
        assert np.mean(a_s > a_r) > 0.85


def test_extracted_policy_is_closer_to_expert_than_bc_on_union(problem, fitted):
    expert, supp, _, fresh = problem
    params, init_carry, policy = dvl.make_policy(fitted)
    assert init_carry is None and set(params) == {"pi", "q1", "q2", "v"}
    err = policy_error(params, policy, fresh)
    bc_params, bc_policy = bc_on_union(expert, supp, fitted, 400, 3e-3)
    err_bc = policy_error(bc_params, bc_policy, fresh)
    print(f"policy MSE to the expert's mean action: ReCOIL {err:.4f}, BC on the union {err_bc:.4f}")
    assert err < 0.4 * err_bc
    assert np.all(np.isfinite(fitted.heldout_ll)) and np.isnan(fitted.test_ll).all()


def test_supplementary_must_match_the_demonstrations(problem):
    expert, supp, _, _ = problem
    bad = Demonstrations.create(supp.obs[..., :1], supp.act)
    with pytest.raises(ValueError, match="obs_dim = 1 but the expert demonstrations have obs_dim = 2"):
        dvl.fit(expert, dvl.Config(max_epochs=1, eval_every=1), supplementary=bad)
    with pytest.raises(ValueError, match="mixture_beta"):
        dvl.fit(expert, dvl.Config(mixture_beta=1.0), supplementary=supp)
