"""Model-based biped walking expert: IK against MuJoCo, jit + clock, a short walk (MuJoCo C)."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs import biped as B
from envs import biped_expert as E

from experiments import biped_walk as W


@pytest.fixture(scope='module')
def model():
  m = mujoco.MjModel.from_xml_path(B.XML_PATH)
  return m, mujoco.MjData(m), B.BipedIds(m)


def test_ik_reproduces_foot_position_in_mujoco(model):
  m, d, ids = model
  rng = np.random.default_rng(0)
  ik = jax.jit(E.leg_ik)
  for _ in range(20):
    p = np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.1, 0.1), rng.uniform(-0.65, -0.59)])
    foot_pitch = rng.uniform(-0.2, 0.2)
    q5 = np.asarray(ik(jnp.asarray(p), foot_pitch), np.float64)
    assert q5[0] == 0.0
    for leg in (0, 1):
      d.qpos[:] = m.key_qpos[0]
      d.qpos[7 + 5 * leg:12 + 5 * leg] = q5
      mujoco.mj_kinematics(m, d)
      rel = d.site_xpos[ids.sole_sites[leg]] - d.site_xpos[ids.hip_sites[leg]]
      np.testing.assert_allclose(rel, p, atol=1e-5)
      # sole pitch relative to the (level) pelvis is foot_pitch: its x axis tilts down by it
      foot_body = m.site_bodyid[ids.sole_sites[leg]]
      xaxis = d.xmat[foot_body].reshape(3, 3)[:, 0]
      c, s = np.cos(q5[1]), np.sin(q5[1])
      expect = np.array([[1, 0, 0], [0, c, -s], [0, s, c]]) @ np.array(
          [np.cos(foot_pitch), 0.0, -np.sin(foot_pitch)])
      np.testing.assert_allclose(xaxis, expect, atol=1e-5)
    np.testing.assert_allclose(np.asarray(E.leg_fk(jnp.asarray(q5))), p, atol=1e-5)


def test_nominal_pose_is_ik_of_nominal_foot():
  p = E.leg_fk(jnp.asarray(B.NOMINAL_POSE[:5], jnp.float32))
  assert float(p[2]) == pytest.approx(-0.630, abs=2e-3)
  q5 = np.asarray(E.leg_ik(p, 0.0))
  np.testing.assert_allclose(q5, B.NOMINAL_POSE[:5], atol=1e-4)


def test_policy_jits_and_clock_advances():
  params = E.ExpertParams()
  pol = jax.jit(E.policy_fn)
  obs = jnp.zeros(B.OBS_SIZE).at[0].set(B.NOMINAL_BASE_HEIGHT).at[3].set(-1.0)
  obs = obs.at[10:20].set(jnp.asarray(B.NOMINAL_POSE, jnp.float32))
  carry = E.init_carry()
  phases, actions = [], []
  for _ in range(40):
    a, carry = pol(params, carry, obs, jax.random.PRNGKey(0))
    phases.append(float(carry.phase))
    actions.append(np.asarray(a))
  assert np.all(np.isfinite(actions)) and np.all(np.abs(actions) <= 1.0)
  step = E.DT / (2 * params.step_time)
  assert phases[0] == pytest.approx(step, abs=1e-6)
  assert float(carry.time) == pytest.approx(40 * E.DT, abs=1e-5)
  # wraps after one cycle (2 step_time = 30 control steps)
  assert min(phases) < 0.05 and max(phases) > 0.9
  assert phases[31] < phases[29]
  # different legs swing in the two halves of the cycle: the actions differ
  assert np.abs(actions[7] - actions[22]).max() > 0.05


def test_short_walk_does_not_fall_mujoco_c():
  params = E.ExpertParams()
  recs = W.run_c([params], seconds=3.0, seed=0)
  r = recs[0]
  assert not r['fell'] and r['steps'] == 150
  assert np.min(r['height']) > 0.6
  # it moves forward and steps: both feet take turns carrying the weight
  assert r['distance'] > 0.5 * params.command_speed * 1.5  # half of 1.5 s at the command speed (after a 2 s ramp)
  fz = r['contact_force'][..., 2]
  assert (fz[:, 0] < 1.0).mean() > 0.2 and (fz[:, 1] < 1.0).mean() > 0.2
