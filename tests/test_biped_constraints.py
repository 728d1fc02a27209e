"""Table 1 constraints of the biped for the SPFFO M-step."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import biped
from envs import biped_constraints as bc
from spffo_jax.constraints import ConstraintInputs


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
    assert [c.name for c in cons] == ["torque", "foot_box"]
    assert all(c.init_multiplier == pytest.approx(0.01) and not c.equality for c in cons)
