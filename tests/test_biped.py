"""Biped env: shapes and determinism, PD law, Table 1 info against MuJoCo C, standing, falls.

MJX on CPU compiles slowly (~25 s each for reset and step), so one module-scoped pair of
jitted, vmapped (2 envs) functions serves every test that steps physics.
"""

import types

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from envs import biped as B

N_ENVS = 2


@pytest.fixture(scope='module')
def env():
  return B.Biped()


@pytest.fixture(scope='module')
def fns(env):
  return jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))


@pytest.fixture(scope='module')
def keys():
  return jax.random.split(jax.random.PRNGKey(0), N_ENVS)


def _rollout(fns, keys, actions):
  reset, step = fns
  state = reset(keys)
  states = [state]
  for a in actions:
    state = step(state, a)
    states.append(state)
  return states


def _unbatch(tree, i):
  return jax.tree_util.tree_map(lambda x: x[i], tree)


def test_model_matches_spec(env):
  m = env.mj_model
  assert 20.0 <= m.body_mass.sum() <= 30.0
  assert m.nu == 10 and m.nq == 17 and m.nv == 16
  names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, m.actuator_trnid[i, 0])
           for i in range(m.nu)]
  assert tuple(names) == B.JOINTS
  np.testing.assert_allclose(m.actuator_ctrlrange[:, 1], B.TORQUE_LIMIT)
  assert m.opt.timestep == pytest.approx(0.004) and env.dt == pytest.approx(0.02)
  # only feet-floor pairs can collide
  floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, 'floor')
  for g1 in range(m.ngeom):
    for g2 in range(g1 + 1, m.ngeom):
      can = (m.geom_contype[g1] & m.geom_conaffinity[g2]) or (
          m.geom_contype[g2] & m.geom_conaffinity[g1])
      if can:
        assert {g1, g2} - {floor} <= set(env.ids.foot_geoms.tolist()) and floor in (g1, g2)
  # nominal pose: soles 0.63 m below the hips (Table 1 z box [-0.67, -0.59])
  d = mujoco.MjData(m)
  d.qpos[:] = m.key_qpos[0]
  mujoco.mj_kinematics(m, d)
  rel = d.site_xpos[env.ids.sole_sites] - d.site_xpos[env.ids.hip_sites]
  np.testing.assert_allclose(rel[:, 2], -0.630, atol=2e-3)
  np.testing.assert_allclose(rel[:, :2], 0.0, atol=1e-9)
  np.testing.assert_allclose(d.site_xpos[env.ids.sole_sites][:, 2], 0.0, atol=2e-3)


def test_pd_torque_hand_computed():
  zeros = np.zeros(10)
  np.testing.assert_allclose(B.pd_torque(np.full(10, 0.1), zeros, zeros), np.full(10, 16.0),
                             rtol=1e-6)
  # 160 * (0.2 - 0.1) - 18 * 0.5 = 7
  np.testing.assert_allclose(
      B.pd_torque(np.full(10, 0.2), np.full(10, 0.1), np.full(10, 0.5)), np.full(10, 7.0),
      rtol=1e-5)
  # 160 * 0.3 = 48: clipped to 28 at hip yaw and ankle only
  np.testing.assert_allclose(B.pd_torque(np.full(10, 0.3), zeros, zeros),
                             [28, 48, 48, 48, 28] * 2, rtol=1e-6)
  # damping alone, negative: -18 * 2 = -36 -> -28 at yaw/ankle
  np.testing.assert_allclose(B.pd_torque(zeros, zeros, np.full(10, 2.0)),
                             [-28, -36, -36, -36, -28] * 2, rtol=1e-6)
  lim = np.array([28.0, 60.0, 60.0, 60.0, 28.0] * 2)
  assert np.array_equal(np.asarray(B.pd_torque(np.full(10, 1e3), zeros, zeros)), lim)
  assert np.array_equal(np.asarray(B.pd_torque(np.full(10, -1e3), zeros, zeros)), -lim)
  # batched
  assert B.pd_torque(np.zeros((4, 10)), np.zeros((4, 10)), np.zeros((4, 10))).shape == (4, 10)


def test_action_mapping():
  np.testing.assert_allclose(B.action_to_target(np.zeros(10)), B.NOMINAL_POSE)
  a = np.linspace(-0.9, 0.9, 10)
  np.testing.assert_allclose(B.target_to_action(B.action_to_target(a)), a, atol=1e-6)
  np.testing.assert_allclose(B.action_to_target(np.full(10, 5.0)),
                             B.NOMINAL_POSE + B.ACTION_SCALE, atol=1e-6)


def test_reset_step_shapes_finite_deterministic(env, fns, keys):
  assert env.observation_size == B.OBS_SIZE == 40 and env.action_size == 10
  assert max(hi for _, hi in B.OBS_LAYOUT.values()) == B.OBS_SIZE
  acts = jax.random.uniform(jax.random.PRNGKey(1), (10, N_ENVS, 10), minval=-1, maxval=1)
  run1 = _rollout(fns, keys, acts)
  run2 = _rollout(fns, keys, acts)
  for s1, s2 in zip(run1, run2):
    assert s1.obs.shape == (N_ENVS, 40)
    assert np.all(np.isfinite(np.asarray(s1.obs)))
    np.testing.assert_array_equal(np.asarray(s1.obs), np.asarray(s2.obs))
    np.testing.assert_array_equal(np.asarray(s1.reward), np.asarray(s2.reward))
  last = run1[-1]
  assert last.reward.shape == (N_ENVS,) and last.done.shape == (N_ENVS,)
  assert np.all(np.isfinite(np.asarray(last.reward)))
  assert last.info['torque'].shape == (N_ENVS, 10)
  assert last.info['foot_pos'].shape == (N_ENVS, 2, 3)
  assert last.info['contact_force'].shape == (N_ENVS, 2, 3)
  np.testing.assert_array_equal(np.asarray(last.info['last_action']), np.asarray(acts[-1]))
  # the two keys give different noisy resets
  assert not np.allclose(run1[0].obs[0], run1[0].obs[1])
  # observation layout
  obs, d = np.asarray(last.obs), last.pipeline_state
  lay = B.OBS_LAYOUT
  np.testing.assert_allclose(obs[:, slice(*lay['base_height'])][:, 0], d.qpos[:, 2], rtol=1e-6)
  np.testing.assert_allclose(obs[:, slice(*lay['joint_pos'])], d.qpos[:, 7:], rtol=1e-6)
  np.testing.assert_allclose(obs[:, slice(*lay['joint_vel'])], d.qvel[:, 6:], rtol=1e-6)
  np.testing.assert_allclose(obs[:, slice(*lay['last_action'])], acts[-1], rtol=1e-6)
  g = obs[:, slice(*lay['gravity'])]
  np.testing.assert_allclose(np.linalg.norm(g, axis=-1), 1.0, rtol=1e-5)


def test_info_matches_mujoco_c(env, fns, keys):
  """Torque, foot positions and contact forces against MuJoCo C on the same MJX state."""
  acts = 0.3 * jax.random.uniform(jax.random.PRNGKey(2), (6, N_ENVS, 10), minval=-1, maxval=1)
  state = _unbatch(_rollout(fns, keys, acts)[-1], 0)
  m = env.mj_model
  md = mjx.get_data(m, state.pipeline_state)  # MJX's own solution as an MjData

  # torque: the clipped PD torque is what the motors applied (gear 1) at the last substep
  np.testing.assert_allclose(state.info['torque'], md.ctrl, rtol=1e-6)
  np.testing.assert_allclose(state.info['torque'], md.qfrc_actuator[6:], rtol=1e-5, atol=1e-5)
  assert np.all(np.abs(md.ctrl) <= B.TORQUE_LIMIT + 1e-6)

  # heading frame from the pelvis quaternion, with MuJoCo C's own quat -> matrix
  rot = np.zeros(9)
  mujoco.mju_quat2Mat(rot, md.qpos[3:7])
  fwd = rot.reshape(3, 3)[:, 0]
  yaw = np.arctan2(fwd[1], fwd[0])
  head = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])

  # foot positions: C kinematics on the same qpos
  dc = mujoco.MjData(m)
  dc.qpos[:] = md.qpos
  mujoco.mj_kinematics(m, dc)
  rel = dc.site_xpos[env.ids.sole_sites] - dc.site_xpos[env.ids.hip_sites]
  np.testing.assert_allclose(state.info['foot_pos'], rel @ head, atol=1e-5)

  # contact forces: each foot contact's force decoded from the solver's pyramid rows (as
  # mj_contactForce does for condim 3: normal = sum of the 4 edge forces, tangent i = (edge 2i -
  # edge 2i+1) * friction_i), contact frame -> world. Decoded here from md's arrays rather than by
  # mj_contactForce itself: in a long full-suite process that call once returned 1e248 for one
  # contact of this same (deterministic) state, which passes in a fresh process; the cause was
  # not found, and this form checks the same physics from the arrays get_data fills.
  assert m.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
  expect = np.zeros((2, 3))
  for i in range(md.ncon):
    c = md.contact[i]
    assert c.dim == 3 and 0 <= c.efc_address and c.efc_address + 4 <= md.nefc, (i, c.dim, c.efc_address, md.nefc)
    edges = np.array(md.efc_force[c.efc_address:c.efc_address + 4], np.float64)
    f3 = np.array([edges.sum(), (edges[0] - edges[1]) * c.friction[0], (edges[2] - edges[3]) * c.friction[1]])
    f_world = c.frame.reshape(3, 3).T @ f3  # force on geom2
    for k, g in enumerate(env.ids.foot_geoms):
      expect[k] += f_world * (float(c.geom2 == g) - float(c.geom1 == g))
  assert expect[:, 2].sum() > 50.0  # the state has the robot on the floor
  np.testing.assert_allclose(state.info['contact_force'], expect @ head, rtol=1e-4, atol=1e-3)


def test_foot_pos_heading_frame():
  """A pelvis yawed by 90 deg still reads the nominal feet straight below the hips."""
  m = mujoco.MjModel.from_xml_path(B.XML_PATH)
  ids = B.BipedIds(m)
  d = mujoco.MjData(m)
  d.qpos[:] = m.key_qpos[0]
  d.qpos[3:7] = [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]
  d.qpos[7 + 2] -= 0.2  # left hip pitch forward: the left foot moves forward (+x heading)
  mujoco.mj_kinematics(m, d)
  pos = np.asarray(B.foot_pos_rel_hip(types.SimpleNamespace(site_xpos=d.site_xpos,
                                                            qpos=d.qpos), ids))
  np.testing.assert_allclose(pos[1], [0, 0, -0.630], atol=2e-3)
  assert pos[0, 0] > 0.1 and abs(pos[0, 1]) < 1e-6


def test_stands_5s_under_nominal_action(env, fns, keys):
  reset, step = fns
  state = reset(keys)
  z0 = np.asarray(state.obs[:, 0])
  zero = jnp.zeros((N_ENVS, 10))  # action 0 -> target = nominal pose
  heights, fz, foot_z, done = [], [], [], []
  for _ in range(int(round(5.0 / env.dt))):
    state = step(state, zero)
    heights.append(np.asarray(state.obs[:, 0]))
    fz.append(np.asarray(state.info['contact_force'][..., 2]))
    foot_z.append(np.asarray(state.info['foot_pos'][..., 2]))
    done.append(np.asarray(state.done))
  heights = np.array(heights)
  assert not np.any(np.array(done))
  assert np.all(np.abs(heights - z0) < 0.03), (heights.min(), heights.max())
  assert np.ptp(heights[-50:], axis=0).max() < 2e-3  # settled, not drifting down
  # Table 1 ranges while standing; both feet carry the 25 kg (245 N) between them
  fz_end = np.array(fz)[-1]
  np.testing.assert_allclose(fz_end.sum(-1), 25.0 * 9.81, rtol=0.03)
  assert np.all(np.array(fz) >= 0) and np.all(np.array(fz) <= 400)
  assert np.all((np.array(foot_z) > -0.67) & (np.array(foot_z) < -0.59))
  assert np.all(np.abs(np.asarray(state.info['torque'])) <= B.TORQUE_LIMIT)


def test_done_on_forced_fall(env, fns, keys):
  reset, step = fns
  state = reset(keys)
  zero = jnp.zeros((N_ENVS, 10))
  assert not np.any(np.asarray(step(state, zero).done))
  d = state.pipeline_state
  # env 0: lying on its back (pitched 90 deg) 0.3 m up; env 1: upright but 0.4 m low
  # with the feet lifted clear of the floor (knees fully bent).
  qpos = np.array(d.qpos)
  qpos[0, 2], qpos[0, 3:7] = 0.3, [np.cos(np.pi / 4), 0, np.sin(np.pi / 4), 0]
  qpos[1, 2] = 0.40
  qpos[1, 7:] = np.array([0, 0, -1.5, 2.2, 0] * 2)
  fallen = state.replace(pipeline_state=d.replace(qpos=jnp.asarray(qpos)))
  out = step(fallen, zero)
  np.testing.assert_array_equal(np.asarray(out.done), [1.0, 1.0])
  np.testing.assert_array_equal(np.asarray(out.info['truncation']), [0.0, 0.0])


def test_state_from_obs_inverts_the_observation(env):
  """obs -> (qpos, qvel) -> obs is the identity; the state differs from the original only in
  x, y and yaw, which the observation does not see."""
  rng = np.random.default_rng(3)
  for _ in range(5):
    yaw, pitch, roll = rng.uniform(-0.6, 0.6, 3)
    quat = np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
    for axis, angle in ((2, pitch), (1, roll)):  # q_z(yaw) q_y(pitch) q_x(roll)
      q = np.zeros(4); q[0], q[axis] = np.cos(angle / 2), np.sin(angle / 2)
      w1, v1, w2, v2 = quat[0], quat[1:], q[0], q[1:]
      quat = np.concatenate([[w1 * w2 - v1 @ v2], w1 * v2 + w2 * v1 + np.cross(v1, v2)])
    qpos = np.concatenate([rng.normal(size=2), [0.65], quat, rng.normal(0, 0.3, 10)]).astype(np.float32)
    qvel = rng.normal(0, 0.5, 16).astype(np.float32)
    data = types.SimpleNamespace(qpos=jnp.asarray(qpos), qvel=jnp.asarray(qvel))
    obs = env._get_obs(data, jnp.zeros(10))
    rec_qpos, rec_qvel = B.state_from_obs(obs)
    again = env._get_obs(types.SimpleNamespace(qpos=rec_qpos, qvel=rec_qvel), jnp.zeros(10))
    np.testing.assert_allclose(np.asarray(again), np.asarray(obs), atol=1e-5)
    np.testing.assert_allclose(np.asarray(rec_qpos[:2]), 0.0)
    np.testing.assert_allclose(np.asarray(B.heading_rot(rec_qpos[3:7])), np.eye(3), atol=1e-6)  # zero yaw
