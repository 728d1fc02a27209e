"""Tests of spffo_jax.spffo.tabular: sampling, E-step wiring, closed-form M-step, EM and recovery.

Every reference here is computed independently in float64 NumPy (path enumeration, explicit
loops over n and t), never with the code under test. Compiled programs are shared through
module-scoped fixtures, so each fit shape compiles once.
"""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from spffo_jax.spffo import tabular as tb, tabular_data as tbd

# ----------------------------------------------------------------------------------------
# The option chain: S = 4 states in a row, actions {0: left, 1: right}, K = 2 options
# ("go left", "go right"), in the spirit of Zhang & Paschalidis (AISTATS 2021, sec. 6).

S, A, K = 4, 2, 2
LEFT, RIGHT = 0, 1


def chain_dynamics() -> np.ndarray:
    """P[s, a, s']: move one cell in the action's direction w.p. 0.9 (stay at a wall), else stay."""
    P = np.zeros((S, A, S))
    for s in range(S):
        for a, d in ((LEFT, -1), (RIGHT, 1)):
            P[s, a, min(max(s + d, 0), S - 1)] += 0.9
            P[s, a, s] += 0.1
    return P


def chain_truth() -> tuple[np.ndarray, np.ndarray]:
    """pi_H [S, K+1, K] and pi_L [S, K, A] of the expert.

    Sticky options that switch mostly at the walls: option 0 turns into option 1 at the left
    end w.p. 0.6 and otherwise keeps w.p. 0.9-0.95; option 1 mirrors it. The start option
    depends on the state. pi_L differs by state so that the tables are not constant rows.
    """
    keep0 = np.array([0.4, 0.9, 0.9, 0.95])  # pi_H(0 | s, 0)
    pi_h = np.zeros((S, K + 1, K))
    pi_h[:, 0, 0], pi_h[:, 0, 1] = keep0, 1 - keep0
    pi_h[:, 1, 1], pi_h[:, 1, 0] = keep0[::-1], 1 - keep0[::-1]
    pi_h[:, K, 0] = [0.2, 0.5, 0.5, 0.8]
    pi_h[:, K, 1] = 1 - pi_h[:, K, 0]
    left0 = np.array([0.8, 0.9, 0.9, 0.95])  # pi_L(left | s, 0)
    pi_l = np.zeros((S, K, A))
    pi_l[:, 0, LEFT], pi_l[:, 0, RIGHT] = left0, 1 - left0
    pi_l[:, 1, RIGHT], pi_l[:, 1, LEFT] = left0[::-1], 1 - left0[::-1]
    return pi_h, pi_l


def as_params(pi_h, pi_l) -> tb.TabularParams:
    return tb.TabularParams(jnp.log(jnp.asarray(pi_h, jnp.float32)), jnp.log(jnp.asarray(pi_l, jnp.float32)))


def true_counts(obs, act, opt, mask):
    """Visit counts of every table row under the *true* options (float64 NumPy loops)."""
    n_h = np.zeros((S, K + 1))
    n_l = np.zeros((S, K))
    for n in range(obs.shape[0]):
        for t in range(obs.shape[1]):
            if not mask[n, t]:
                break
            n_h[obs[n, t], K if t == 0 else opt[n, t - 1]] += 1
            n_l[obs[n, t], opt[n, t]] += 1
    return n_h, n_l


# ----------------------------------------------------------------------------------------
# Float64 references.


def brute_force_posterior(log_pi_h, log_pi_l, obs, act, length):
    """gamma [L, K], xi [L, K, K] and log p(a | s) of one trajectory by enumerating all K^L paths."""
    pi_h, pi_l = np.exp(np.asarray(log_pi_h, np.float64)), np.exp(np.asarray(log_pi_l, np.float64))
    gamma, xi, total = np.zeros((length, K)), np.zeros((length, K, K)), 0.0
    for path in itertools.product(range(K), repeat=length):
        p, prev = 1.0, K
        for t, o in enumerate(path):
            p *= pi_h[obs[t], prev, o] * pi_l[obs[t], o, act[t]]
            prev = o
        total += p
        for t, o in enumerate(path):
            gamma[t, o] += p
            if t > 0:
                xi[t, path[t - 1], o] += p
    return gamma / total, xi / total, np.log(total)


def random_markov_posterior(rng, T):
    """A consistent option posterior of one trajectory: gamma_0 random, xi_t(i, j) = gamma_{t-1}(i)
    R_t(i, j) with random row-stochastic R_t, gamma_t = sum_i xi_t(i, .). Smoothing posteriors of
    a chain are exactly of this form, so sum_j xi_t(i, j) = gamma_{t-1}(i) holds as in real data."""
    gamma = np.zeros((T, K))
    xi = np.zeros((T, K, K))
    gamma[0] = rng.dirichlet(np.ones(K))
    for t in range(1, T):
        xi[t] = gamma[t - 1][:, None] * rng.dirichlet(np.ones(K), size=K)
        gamma[t] = xi[t].sum(0)
    return gamma, xi


def numpy_closed_form(gamma, xi, obs, act, mask, c):
    """The M-step formulas written out, with the gamma_{t-1} denominator of docs/design.md section 2.

    pi_H(o | s, o')    = (sum_t xi_t(o', o)[s_t = s] + c) / (sum_t gamma_{t-1}(o')[s_t = s] + K c)
    pi_H(o | s, start) = (sum_n gamma_0(o)[s_0 = s] + c) / (sum_n [s_0 = s] + K c)
    pi_L(a | s, o)     = (sum_t gamma_t(o)[s_t = s, a_t = a] + c) / (sum_t gamma_t(o)[s_t = s] + A c)
    Unvisited rows (zero denominator, c = 0) are uniform.
    """
    num_h, den_h = np.zeros((S, K + 1, K)), np.zeros((S, K + 1))
    num_l, den_l = np.zeros((S, K, A)), np.zeros((S, K))
    for n in range(obs.shape[0]):
        for t in range(obs.shape[1]):
            if not mask[n, t]:
                continue
            s, a = obs[n, t], act[n, t]
            for o in range(K):
                num_l[s, o, a] += gamma[n, t, o]
                den_l[s, o] += gamma[n, t, o]
                if t == 0:
                    num_h[s, K, o] += gamma[n, 0, o]
                    den_h[s, K] += gamma[n, 0, o]
                else:
                    for op in range(K):
                        num_h[s, op, o] += xi[n, t, op, o]
            if t > 0:
                den_h[s, :K] += gamma[n, t - 1]
    safe = lambda num, den, m: np.where(den[..., None] + m * c > 0, (num + c) / np.maximum(den[..., None] + m * c, 1e-300), 1.0 / m)
    return safe(num_h, den_h, K), safe(num_l, den_l, A), (num_h, num_l)


def q_value(pi_h, pi_l, counts, c=0.0):
    """Q + log prior in float64: sum C log pi + c sum log pi, with 0 log 0 = 0."""
    num_h, num_l = counts
    xlogy = lambda n, p: np.sum(np.where(n > 0, n * np.log(np.maximum(p, 1e-300)), 0.0))
    prior = c * (np.sum(np.log(pi_h)) + np.sum(np.log(pi_l))) if c > 0 else 0.0
    return xlogy(num_h, pi_h) + xlogy(num_l, pi_l) + prior


def chain_data(seed, n, t):
    pi_h, pi_l = chain_truth()
    obs, act, opt = tbd.sample(jax.random.PRNGKey(seed), as_params(pi_h, pi_l), chain_dynamics(), n, t)
    return np.asarray(obs), np.asarray(act), np.asarray(opt)


# ----------------------------------------------------------------------------------------
# Sampling and E-step wiring.


def test_sample_follows_the_model():
    """Empirical frequencies of sampled (s, o', o) and (s, o, a) match pi_H and pi_L."""
    pi_h, pi_l = chain_truth()
    obs, act, opt = chain_data(7, 2000, 20)
    assert obs.shape == act.shape == opt.shape == (2000, 20) and obs.dtype == np.int32
    assert obs.min() >= 0 and obs.max() < S and set(np.unique(opt)) == {0, 1}
    c_h, c_l = np.zeros((S, K + 1, K)), np.zeros((S, K, A))
    np.add.at(c_h, (obs[:, 0], K, opt[:, 0]), 1)
    np.add.at(c_h, (obs[:, 1:], opt[:, :-1], opt[:, 1:]), 1)
    np.add.at(c_l, (obs, opt, act), 1)
    np.testing.assert_array_less(200, c_h.sum(-1))  # every row sampled enough for the check below
    # 2000 x 20 draws: the rarest row has ~500 samples, binomial std <= 0.022; 0.07 is > 3 std.
    np.testing.assert_allclose(c_h / c_h.sum(-1, keepdims=True), pi_h, atol=0.07)
    np.testing.assert_allclose(c_l / c_l.sum(-1, keepdims=True), pi_l, atol=0.07)
    # s_0 uniform and the walk follows P: successive states differ by at most one cell.
    np.testing.assert_allclose(np.bincount(obs[:, 0], minlength=S) / 2000, 0.25, atol=0.04)
    assert np.abs(np.diff(obs, axis=1)).max() <= 1


def test_e_step_matches_path_enumeration():
    """gamma, xi, log p(a|s) of e_step equal brute-force sums over all option paths, on ragged data
    whose padding holds out-of-range garbage."""
    rng = np.random.default_rng(0)
    params = tb.random_params(jax.random.PRNGKey(3), S, A, K, concentration=0.7)
    T, lengths = 6, np.array([6, 4, 1, 5])
    mask = np.arange(T)[None] < lengths[:, None]
    obs = np.where(mask, rng.integers(0, S, (4, T)), 99)
    act = np.where(mask, rng.integers(0, A, (4, T)), -7)
    post = jax.tree.map(np.asarray, tb.e_step(params, obs, act, mask))
    for n, L in enumerate(lengths):
        gamma, xi, ll = brute_force_posterior(params.log_pi_h, params.log_pi_l, obs[n], act[n], L)
        np.testing.assert_allclose(np.exp(post.log_gamma[n, :L]), gamma, atol=1e-5)
        np.testing.assert_allclose(np.exp(post.log_xi[n, 1:L]), xi[1:], atol=1e-5)
        np.testing.assert_allclose(post.log_likelihood[n], ll, rtol=1e-5)
        assert np.all(np.exp(post.log_gamma[n, L:]) == 0) and np.all(np.exp(post.log_xi[n, L:]) == 0)


# ----------------------------------------------------------------------------------------
# M-step.


@pytest.fixture(scope="module")
def random_posterior_problem():
    """Random consistent posteriors on ragged data; state 3 is never visited (uniform rows)."""
    rng = np.random.default_rng(1)
    N, T = 6, 7
    lengths = np.array([7, 3, 5, 1, 7, 6])
    mask = np.arange(T)[None] < lengths[:, None]
    obs = np.where(mask, rng.integers(0, S - 1, (N, T)), -3)
    act = np.where(mask, rng.integers(0, A, (N, T)), 11)
    gamma, xi = np.zeros((N, T, K)), np.zeros((N, T, K, K))
    for n in range(N):
        gamma[n], xi[n] = random_markov_posterior(rng, T)
    # Garbage where the contract says zero mass: it must be masked, not trusted.
    gamma[~mask] = 5.0
    xi[~mask] = 5.0
    xi[:, 0] = 5.0
    with np.errstate(divide="ignore"):
        posterior = tb.Posterior(
            jnp.asarray(np.log(gamma), jnp.float32), jnp.asarray(np.log(xi), jnp.float32), jnp.zeros(N)
        )
    return posterior, gamma, xi, obs, act, mask


@pytest.mark.parametrize("c", [0.0, 0.3])
def test_m_step_matches_numpy_closed_form(random_posterior_problem, c):
    posterior, gamma, xi, obs, act, mask = random_posterior_problem
    params = tb.m_step(posterior, obs, act, mask, S, A, K, pseudocount=c)
    ref_h, ref_l, _ = numpy_closed_form(gamma, xi, obs, act, mask, c)
    np.testing.assert_allclose(np.exp(params.log_pi_h), ref_h, atol=1e-6)
    np.testing.assert_allclose(np.exp(params.log_pi_l), ref_l, atol=1e-6)
    np.testing.assert_allclose(np.exp(params.log_pi_h[S - 1]), 1.0 / K)  # unvisited state
    np.testing.assert_allclose(np.exp(params.log_pi_l[S - 1]), 1.0 / A)


@pytest.mark.parametrize("c", [0.0, 0.3])
def test_m_step_is_the_argmax_of_q(random_posterior_problem, c):
    """Moving the M-step output anywhere else on the simplex lowers Q (+ log prior), measured in
    float64 from counts computed independently of the code under test."""
    posterior, gamma, xi, obs, act, mask = random_posterior_problem
    params = tb.m_step(posterior, obs, act, mask, S, A, K, pseudocount=c)
    pi_h, pi_l = np.exp(np.asarray(params.log_pi_h, np.float64)), np.exp(np.asarray(params.log_pi_l, np.float64))
    _, _, counts = numpy_closed_form(gamma, xi, obs, act, mask, c)
    best = q_value(pi_h, pi_l, counts, c)
    # The library's Q (from its own counts) is the same function.
    stats = tb.expected_counts(posterior, obs, act, mask, S, A, K)
    q_lib = tb.expected_complete_log_likelihood(params, stats) + tb.log_prior(params, c)
    np.testing.assert_allclose(float(q_lib), best, rtol=1e-5)
    rng = np.random.default_rng(2)
    for eps in (0.02, 0.2, 0.7):
        for _ in range(20):
            # Mix the rows of one visited state with random points of the simplex.
            s = rng.integers(0, S - 1)
            h, l = pi_h.copy(), pi_l.copy()
            h[s] = (1 - eps) * h[s] + eps * rng.dirichlet(np.ones(K), size=K + 1)
            l[s] = (1 - eps) * l[s] + eps * rng.dirichlet(np.ones(A), size=K)
            assert q_value(h, l, counts, c) < best


# ----------------------------------------------------------------------------------------
# EM.

MONO_N, MONO_T = 120, 30
# One (shape, num_iters, num_restarts) for every small fit, so they share one compiled program.
SMALL_FIT = dict(num_iters=100, num_restarts=2)


@pytest.fixture(scope="module")
def small_chain():
    return chain_data(11, MONO_N, MONO_T)


@pytest.mark.parametrize("c", [0.0, 0.05])
def test_em_never_decreases_its_objective(small_chain, c):
    """EM's log-likelihood (c = 0), or MAP-EM's log-likelihood + log prior (c > 0), never decreases.

    Float32 sums of ~3,600 per-step log-normalisers carry a rounding noise of ~1e-7 * |ll| per
    evaluation; 2e-6 * |ll| (~0.005 nats here) is that noise with margin, while a wrong M-step
    loses whole nats per iteration.
    """
    obs, act, _ = small_chain
    mask = np.ones(obs.shape, bool)
    for seed in (0, 1):
        res = tb.fit(obs, act, mask, S, A, K, seed=seed, tol=None, pseudocount=c, **SMALL_FIT)
        hist = np.asarray(res.objective_history if c > 0 else res.log_likelihood_history, np.float64)
        np.testing.assert_array_less(-2e-6 * np.abs(hist[1:]), np.diff(hist))
        assert hist[-1] - hist[0] > 50.0  # it did climb: a frozen fit would pass the check trivially
        if c == 0:
            np.testing.assert_array_equal(res.log_likelihood_history, res.objective_history)
        assert res.num_iters_run == 100  # tol=None never freezes


def test_padding_changes_nothing(small_chain):
    """Padding steps (mask False, garbage obs/act, even out of range) and whole padding
    trajectories leave the fitted parameters and likelihoods unchanged."""
    obs, act, _ = small_chain
    rng = np.random.default_rng(5)
    lengths = rng.integers(1, MONO_T + 1, MONO_N)
    mask = np.arange(MONO_T)[None] < lengths[:, None]
    obs = np.where(mask, obs, 0)
    act = np.where(mask, act, 0)
    ref = tb.fit(obs, act, mask, S, A, K, seed=3, tol=None, **SMALL_FIT)

    extra_t, extra_n = 9, 4
    obs_p = rng.integers(-5, S + 5, (MONO_N + extra_n, MONO_T + extra_t))
    act_p = rng.integers(-5, A + 5, (MONO_N + extra_n, MONO_T + extra_t))
    mask_p = np.zeros(obs_p.shape, bool)
    mask_p[:MONO_N, :MONO_T] = mask
    obs_p[:MONO_N, :MONO_T] = np.where(mask, obs, obs_p[:MONO_N, :MONO_T])
    act_p[:MONO_N, :MONO_T] = np.where(mask, act, act_p[:MONO_N, :MONO_T])
    padded = tb.fit(obs_p, act_p, mask_p, S, A, K, seed=3, tol=None, **SMALL_FIT)

    np.testing.assert_allclose(np.exp(padded.params.log_pi_h), np.exp(ref.params.log_pi_h), atol=1e-5)
    np.testing.assert_allclose(np.exp(padded.params.log_pi_l), np.exp(ref.params.log_pi_l), atol=1e-5)
    np.testing.assert_allclose(padded.log_likelihood_history, ref.log_likelihood_history, rtol=1e-5)
    # The garbage really was garbage: counting it would have moved the parameters.
    leaky = tb.fit(obs_p, act_p, np.ones_like(mask_p), S, A, K, seed=3, tol=None, **SMALL_FIT)
    assert np.abs(np.exp(leaky.params.log_pi_l) - np.exp(ref.params.log_pi_l)).max() > 0.05


# ----------------------------------------------------------------------------------------
# Recovery of a known option chain.

REC_N, REC_T = 500, 50


@pytest.fixture(scope="module")
def chain_fit():
    obs, act, opt = chain_data(1, REC_N, REC_T)
    mask = np.ones(obs.shape, bool)
    res = tb.fit(obs, act, mask, S, A, K, num_iters=200, seed=0, num_restarts=4)
    return obs, act, opt, mask, res


def test_recovers_the_option_chain(chain_fit):
    obs, act, opt, mask, res = chain_fit
    pi_h, pi_l = chain_truth()
    truth = as_params(pi_h, pi_l)

    # EM found the global basin: the MLE fits its own training data at least as well as the truth
    # (here by ~11 nats, about half the 20 free parameters, as expected of an MLE).
    post_true = tb.e_step(truth, obs, act, mask)
    assert float(res.log_likelihood) >= float(jnp.sum(post_true.log_likelihood)) - 1.0

    post = tb.e_step(res.params, obs, act, mask)
    perm, acc = tbd.match_options(opt, np.argmax(post.log_gamma, -1), mask, K)
    learned = tbd.relabel_options(res.params, perm)
    err_h = np.abs(np.exp(np.asarray(learned.log_pi_h)) - pi_h).max(-1)  # [S, K+1]
    err_l = np.abs(np.exp(np.asarray(learned.log_pi_l)) - pi_l).max(-1)  # [S, K]
    n_h, n_l = true_counts(obs, act, opt, mask)

    # Tolerance: max abs error 0.1 on every probability. Every pi_L row and every pi_H transition
    # row is visited >= 800 times, but options are latent: at a wall "switched option" and "the
    # rarer action of the same option" explain the same step, so the effective sample size is far
    # below the visit count. Over data seeds 1-6 at this N the worst errors were 0.02-0.075 (pi_L),
    # 0.025-0.064 (pi_H), 0.027-0.077 (start rows, ~125 trajectories each: binomial std ~0.045);
    # 0.1 covers them, and a swapped, mislabelled or mis-normalised table errs by >= 0.3.
    assert n_l.min() >= 800 and n_h[:, :K].min() >= 800
    assert err_l.max() <= 0.1, err_l
    assert err_h.max() <= 0.1, err_h

    # Posterior option accuracy: as good as decoding with the true parameters (the ceiling, ~0.91
    # here: actions are only 80-95% informative) up to 0.01.
    _, acc_true = tbd.match_options(opt, np.argmax(post_true.log_gamma, -1), mask, K)
    assert acc >= 0.88 and acc >= acc_true - 0.01, (acc, acc_true)


def test_restarts_keep_the_best_and_tol_freezes(chain_fit):
    *_, res = chain_fit
    objs = np.asarray(res.restart_objectives)
    assert objs.shape == (4,) and int(res.best_restart) == int(np.argmax(objs))
    # The default tol stopped EM early; from then on the parameters, hence the history, are frozen.
    n_run = int(res.num_iters_run)
    hist = np.asarray(res.log_likelihood_history)
    assert 0 < n_run < 200
    assert np.all(hist[n_run:] == hist[n_run]) and hist[n_run] == float(res.log_likelihood)
    assert np.all(np.diff(hist[: n_run + 1]) != 0)  # and it moved on every iteration before that


def test_match_options_and_relabel():
    rng = np.random.default_rng(0)
    true = rng.integers(0, 3, (5, 9))
    perm_true = np.array([2, 0, 1])  # learned j is true perm_true[j]
    pred = np.argsort(perm_true)[true]
    pred[0, 0] = (pred[0, 0] + 1) % 3
    mask = np.ones(true.shape, bool)
    perm, acc = tbd.match_options(true, pred, mask, 3)
    np.testing.assert_array_equal(perm, perm_true)
    assert acc == pytest.approx(44 / 45)

    params = tb.TabularParams(rng.normal(size=(S, 4, 3)), rng.normal(size=(S, 3, A)))
    new = jax.tree.map(np.asarray, tbd.relabel_options(params, perm_true))
    for j in range(3):
        np.testing.assert_array_equal(new.log_pi_l[:, perm_true[j]], params.log_pi_l[:, j])
        np.testing.assert_array_equal(new.log_pi_h[:, 3, perm_true[j]], params.log_pi_h[:, 3, j])
        for i in range(3):
            np.testing.assert_array_equal(new.log_pi_h[:, perm_true[i], perm_true[j]], params.log_pi_h[:, i, j])
