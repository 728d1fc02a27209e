"""ISW-BC: the discriminator's weights single out expert pairs, and the weighted policy is
closer to the expert than BC on the pooled data (tests/test_dvl.py reuses the problem)."""

import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from spffo_jax.baselines import bc, iswbc
from spffo_jax.data import Demonstrations

# A linear-Gaussian expert circling the origin: a = A s + N(0, 0.1^2), s' = s + dt a.
ROTATION = np.array([[0.0, -1.0], [1.0, 0.0]])
DT, ACTION_NOISE, RANDOM_LOW, RANDOM_HIGH = 0.1, 0.1, -2.0, 2.0


def expert_mean(obs):
    return obs @ ROTATION.T


def rollouts(num, horizon, seed, random_prob=0.0):
    """(Demonstrations, is_random [N, T]): each step takes a uniform random action in
    [-2, 2]^2 with probability `random_prob`, else the expert's."""
    rng = np.random.default_rng(seed)
    s = np.array([1.0, 0.0]) + 0.1 * rng.normal(size=(num, 2))
    obs, act = np.empty((num, horizon, 2)), np.empty((num, horizon, 2))
    is_random = rng.random((num, horizon)) < random_prob
    for t in range(horizon):
        a = expert_mean(s) + ACTION_NOISE * rng.normal(size=(num, 2))
        a = np.where(is_random[:, t, None], rng.uniform(RANDOM_LOW, RANDOM_HIGH, size=(num, 2)), a)
        obs[:, t], act[:, t] = s, a
        s = s + DT * a + 0.01 * rng.normal(size=(num, 2))
    ds = Demonstrations.create(obs.astype(np.float32), act.astype(np.float32), meta={"task": "circle"})
    return ds, is_random


def imperfect_problem(num_expert=20, num_supp=40, horizon=50, random_prob=0.5, seed=0):
    """Expert demos, supplementary data (each step random with probability 1/2), its
    random-step flags, and fresh expert trajectories to score policies on."""
    expert, _ = rollouts(num_expert, horizon, seed)
    supp, supp_random = rollouts(num_supp, horizon, seed + 1, random_prob)
    fresh, _ = rollouts(10, horizon, seed + 2)
    return expert, supp, supp_random, fresh


def concat(a: Demonstrations, b: Demonstrations) -> Demonstrations:
    return Demonstrations.create(np.concatenate([a.obs, b.obs]), np.concatenate([a.act, b.act]),
                                 np.concatenate([a.mask, b.mask]), meta=dict(a.meta))


def policy_error(params, policy, ds: Demonstrations) -> float:
    """Mean squared distance of the policy's mean action from the expert's, on ds's states."""
    obs = jnp.asarray(ds.obs[ds.mask], jnp.float32)
    act = jax.vmap(lambda o: policy(params, None, o, None)[0])(obs)
    return float(np.mean(np.sum((np.asarray(act) - expert_mean(np.asarray(obs))) ** 2, -1)))


def bc_on_union(expert, supp, fitted, epochs, lr):
    """BC on the same pooled training trajectories as the method under test (`fitted`)."""
    held_out = np.concatenate([fitted.validation_indices, fitted.test_indices])
    train = expert.subset(np.setdiff1d(np.arange(expert.num_trajectories), held_out))
    res = bc.fit(concat(train, supp), bc.Config(hidden_sizes=(32,), max_epochs=epochs, eval_every=epochs // 4,
                                                patience=None, learning_rate=lr, batch_size=8,
                                                validation_fraction=0.05, test_fraction=0.0))
    params, _, policy = bc.make_policy(res)
    return params, policy


@pytest.fixture(scope="module")
def problem():
    return imperfect_problem()


@pytest.fixture(scope="module")
def fitted(problem):
    expert, supp, _, _ = problem
    cfg = iswbc.Config(hidden_sizes=(32,), disc_hidden_sizes=(32,), max_epochs=160, eval_every=40, patience=None,
                       learning_rate=3e-3, batch_size=8)
    t0 = time.time()
    res = iswbc.fit(expert, cfg, seeds=[0, 1], supplementary=supp)
    print(f"ISW-BC fit: {time.time() - t0:.1f} s")
    return res


def test_weights_single_out_expert_pairs(problem, fitted):
    expert, supp, supp_random, _ = problem
    # the same states with the expert's mean action instead of the random one
    swapped = Demonstrations.create(supp.obs, expert_mean(supp.obs).astype(np.float32))
    far = np.linalg.norm(supp.act - expert_mean(supp.obs), axis=-1)[supp_random] > 1.0
    weights = [iswbc.importance_weights(fitted, d) for d in (expert, supp, swapped)]
    assert weights[0].shape == (2,) + expert.mask.shape
    for seed, (w_expert, w_supp, w_swapped) in enumerate(zip(*weights)):
        w_expert, w_supp, w_swapped = w_expert[expert.mask], w_supp[supp_random], w_swapped[supp_random]
        print(f"seed {seed} mean weight: expert demos {w_expert.mean():.3f}, random steps of supp "
              f"{w_supp.mean():.3f}, expert action at those states {w_swapped.mean():.3f}")
        # w estimates d_E / d_U: high on the expert's pairs, low on random actions. The gradient
        # penalty keeps the logit about 1-Lipschitz, so the ratio grows with the action's distance.
        assert w_expert.mean() > 3.0 * w_supp.mean()
        assert np.mean(w_swapped[far] > w_supp[far]) > 0.8
        assert w_swapped[far].mean() > 1.5 * w_supp[far].mean()


def test_weighted_policy_is_closer_to_expert_than_bc_on_union(problem, fitted):
    expert, supp, _, fresh = problem
    params, init_carry, policy = iswbc.make_policy(fitted)
    assert init_carry is None
    err = policy_error(params, policy, fresh)
    bc_params, bc_policy = bc_on_union(expert, supp, fitted, 400, 3e-3)
    err_bc = policy_error(bc_params, bc_policy, fresh)
    print(f"policy MSE to the expert's mean action: ISW-BC {err:.4f}, BC on the union {err_bc:.4f}")
    assert err < 0.4 * err_bc
    assert np.all(np.isfinite(fitted.heldout_ll)) and np.all(np.isfinite(fitted.test_ll))


def test_supplementary_must_match_the_demonstrations(problem):
    expert, supp, _, _ = problem
    bad = Demonstrations.create(np.concatenate([supp.obs, supp.obs[..., :1]], -1), supp.act)
    with pytest.raises(ValueError, match="obs_dim = 3 but the expert demonstrations have obs_dim = 2"):
        iswbc.fit(expert, iswbc.Config(max_epochs=1, eval_every=1), supplementary=bad)
    with pytest.raises(ValueError, match="act_dim"):
        iswbc.fit(expert, iswbc.Config(max_epochs=1, eval_every=1),
                  supplementary=Demonstrations.create(supp.obs, supp.act[..., :1]))
    with pytest.raises(ValueError, match="supplementary data is required"):
        iswbc.fit(expert, iswbc.Config(max_epochs=1, eval_every=1))
