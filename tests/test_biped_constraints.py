"""Table 1 constraints of the biped for the SPFFO M-step."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import biped
from envs import biped_constraints as bc
from spffo_jax.data import Demonstrations
from spffo_jax.spffo.constraints import ConstraintInputs


def _obs(q=None, qd=None):
    obs = np.zeros(biped.OBS_SIZE, np.float32)
    lo, hi = biped.OBS_LAYOUT["joint_pos"]
    obs[lo:hi] = biped.NOMINAL_POSE if q is None else q
    vlo, vhi = biped.OBS_LAYOUT["joint_vel"]
    obs[vlo:vhi] = 0.0 if qd is None else qd
    return jnp.asarray(obs)


def test_implied_torque_is_the_pd_law():
    act = np.zeros(10, np.float32)
    act[2] = 0.5
    qd = np.zeros(10, np.float32)
    qd[3] = 2.0
    tau = np.asarray(bc.implied_torque(_obs(qd=qd), jnp.asarray(act)))
    expected = np.zeros(10)
    expected[2] = 160.0 * 0.8 * 0.5  # Kp * ACTION_SCALE * a
    expected[3] = -18.0 * 2.0  # -Kd * qdot
    np.testing.assert_allclose(tau, expected, atol=1e-4)


def test_nominal_pose_puts_both_feet_inside_the_box():
    feet = np.asarray(bc.target_feet(jnp.zeros(10)))
    assert feet.shape == (2, 3)
    np.testing.assert_allclose(feet[:, :2], 0.0, atol=1e-6)
    assert np.all((feet[:, 2] > -0.67) & (feet[:, 2] < -0.59))


def _inputs(act_mean, obs=None):
    B, T, K = act_mean.shape[:3]
    obs = jnp.broadcast_to(_obs() if obs is None else obs, (B, T, biped.OBS_SIZE))
    return ConstraintInputs(obs=obs, act=jnp.zeros((B, T, 10)), mask=jnp.ones((B, T), bool),
                            gamma=jnp.full((B, T, K), 1.0 / K), log_pi_h=jnp.zeros((B, T, K + 1, K)),
                            act_mean=act_mean, act_log_std=jnp.zeros((B, T, K, 10)))


def test_constraints_hold_at_the_nominal_pose_and_are_violated_by_big_actions():
    ok = _inputs(jnp.zeros((2, 3, 2, 10)))
    np.testing.assert_allclose(np.asarray(bc.torque_excess(ok)), -bc.TOL, atol=1e-7)
    np.testing.assert_allclose(np.asarray(bc.foot_box_excess(ok)), -bc.TOL, atol=1e-7)
    big = _inputs(jnp.full((2, 3, 2, 10), 3.0))
    assert np.all(np.asarray(bc.torque_excess(big)) > 0)
    assert np.any(np.asarray(bc.foot_box_excess(big)) > 0)
    # Differentiable in the predicted actions: the gradient pushes them back.
    grad = jax.grad(lambda a: jnp.sum(bc.torque_excess(_inputs(a))))(jnp.full((2, 3, 2, 10), 3.0))
    assert np.all(np.isfinite(np.asarray(grad))) and np.all(np.asarray(grad) > 0)


def test_padded_steps_and_options_without_mass_do_not_count():
    act = jnp.zeros((1, 2, 2, 10)).at[0, 1].set(3.0).at[0, 0, 1].set(3.0)
    inp = _inputs(act)._replace(mask=jnp.array([[True, False]]), gamma=jnp.array([[[1.0, 0.0], [0.5, 0.5]]]))
    np.testing.assert_allclose(np.asarray(bc.torque_excess(inp)), -bc.TOL, atol=1e-7)


def test_constraints_build_with_the_issue_multiplier():
    cons = bc.table1_constraints()
    assert [c.name for c in cons] == ["torque", "foot_box", "contact"]
    assert all(c.init_multiplier == pytest.approx(0.01) and not c.equality for c in cons)
    assert cons[2].precompute is bc.contact_linearisation
    assert [c.name for c in bc.table1_constraints(contact=False)] == ["torque", "foot_box"]


def _demo_steps():
    """16 demonstration steps of two trajectories (single and double support), two of them padding."""
    ds = Demonstrations.load(os.path.join(os.path.dirname(__file__), "..", "data", "demos", "biped.npz"))
    obs = ds.obs[:2, 200:208].astype(np.float32)
    act = ds.act[:2, 200:208].astype(np.float32)
    mask = np.ones((2, 8), bool)
    mask[1, 6:] = False  # two padded steps
    return obs, act, mask


@pytest.fixture(scope="module")
def demo_states():
    """The demo steps with their linearisation."""
    obs, act, mask = _demo_steps()
    return obs, act, mask, bc.contact_linearisation(obs, act, mask)


@pytest.mark.slow
def test_contact_linearisation_is_the_simulated_force_and_tracks_fresh_solves(demo_states):
    obs, act, mask, lin = demo_states
    assert lin["force"].shape == (2, 8, 2, 3) and lin["jacobian"].shape == (2, 8, 2, 3, 10)
    assert np.all(np.asarray(lin["force"])[~mask] == 0) and np.all(np.asarray(lin["jacobian"])[~mask] == 0)
    o, a = obs[mask], act[mask]
    f0 = np.asarray(lin["force"])[mask]
    np.testing.assert_allclose(f0, np.asarray(bc.contact_force(o, a)), atol=1e-3)
    assert f0[..., 2].sum(-1).min() > 100  # the feet carry the robot (25 kg): a real contact state
    # A nearby action: the linear model is much closer to a fresh simulation than f0 is.
    delta = np.random.default_rng(0).normal(0, 0.03, a.shape).astype(np.float32)
    fresh = np.asarray(bc.contact_force(o, a + delta))
    linear = f0 + np.einsum("nfij,nj->nfi", np.asarray(lin["jacobian"])[mask], delta)
    assert np.abs(linear - fresh).mean() < 0.6 * np.abs(f0 - fresh).mean()


@pytest.fixture(scope="module")
def linear_contact_model():
    """The demo steps of `demo_states` with a random force Jacobian of the linearisation's shape:
    what contact_excess does with a linear model does not depend on where the Jacobian came from
    (the slow test above checks the real one), and the real one costs two minutes of compile."""
    obs, act, mask = _demo_steps()
    jac = 100.0 * np.random.default_rng(0).standard_normal((2, 8, 2, 3, 10)).astype(np.float32)
    jac[~mask] = 0.0  # as contact_linearisation leaves padded steps
    return obs, act, mask, jac


def test_contact_excess_counts_force_over_the_limits_and_its_gradient_lowers_it(linear_contact_model):
    obs, act, mask, jac = linear_contact_model
    # Synthetic linear model: 450 N on the left foot at the demonstrated action.
    force = np.zeros((2, 8, 2, 3), np.float32)
    force[..., 0, 2] = 450.0
    features = {"contact": {"force": jnp.asarray(force), "jacobian": jnp.asarray(jac), "action": jnp.asarray(act)}}
    K = 2
    act_mean = jnp.broadcast_to(jnp.asarray(act)[:, :, None], (2, 8, K, 10))
    inputs = _inputs(act_mean, obs=jnp.asarray(obs))._replace(mask=jnp.asarray(mask), features=features)
    c = np.asarray(bc.contact_excess(inputs))
    np.testing.assert_allclose(c, [50.0 / 400.0 - bc.TOL, -bc.TOL, -bc.TOL], atol=1e-6)
    grad = jax.grad(lambda m: bc.contact_excess(inputs._replace(act_mean=m))[0])(act_mean)
    assert np.all(np.asarray(grad)[~mask] == 0)
    step = act_mean - 1e-3 * grad / jnp.max(jnp.abs(grad))
    assert float(bc.contact_excess(inputs._replace(act_mean=step))[0]) < c[0]


def test_table1_constraints_change_a_fit():
    """Demos whose actions ask for 3x the torque limits: plain EM fits them, the Lagrangian
    M-step with the torque and foot-box constraints keeps the predicted actions within Table 1.
    (Fails if the constraints do not reach the M-step, or their multipliers never move.)"""
    from spffo_jax import spffo

    rng = np.random.default_rng(0)
    n, t = 8, 12
    obs = np.broadcast_to(np.asarray(_obs()), (n, t, biped.OBS_SIZE)).copy()
    obs += 0.01 * rng.standard_normal(obs.shape).astype(np.float32)
    act = np.full((n, t, 10), 2.5, np.float32) + 0.05 * rng.standard_normal((n, t, 10)).astype(np.float32)
    ds = Demonstrations.create(obs, act, np.ones((n, t), bool), meta={"task": "biped"})
    base = dict(num_options=2, hidden_sizes=(16,), batch_size=8, max_epochs=300, eval_every=100, patience=None,
                learning_rate=3e-3, min_usage=None, validation_fraction=0.25, test_fraction=0.0)
    free = spffo.fit(ds, spffo.Config(restarts=1, **base), progress=False)
    held = spffo.fit(ds, spffo.Config(restarts=1, **base, task_constraints=bc.table1_constraints(step_size=5.0, contact=False)),
                     progress=False)

    def excess(result):
        batch = spffo.make_batch(ds, np.arange(n))
        log_pi_h, mean, log_std = spffo.heads(result.cfg, 10, result.member(0), result.normalizer, batch.obs)
        k = result.cfg.num_options
        inputs = ConstraintInputs(batch.obs, batch.act, batch.mask, jnp.full((n, t, k), 1.0 / k), log_pi_h, mean,
                                  log_std)
        return float(jnp.max(bc.torque_excess(inputs)))

    assert excess(free) > 0.5  # plain EM imitates the over-limit actions
    assert excess(held) < 0.1 < excess(free)  # the Lagrangian pulls them back to the limits
