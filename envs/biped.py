"""The paper's biped on MuJoCo MJX: floating pelvis/torso, two legs of five joints.

Model (`envs/assets/biped.xml`): 25.0 kg (13 kg pelvis/torso box, 6 kg per leg: hip yaw
link 0.7, hip roll link 0.7, thigh 2.5, shank 1.5, foot 0.6); thigh and shank 0.31 m,
ankle axis to sole 0.05 m; hips 0.09 m either side of the pelvis centre, 0.05 m below
it. Only the box feet collide, only with the floor; 4 ms physics steps, 5 per control
step (50 Hz control, `dt = 0.02` s). Every joint has armature 0.08 kg*m^2 (reflected rotor
inertia; it also keeps the explicit PD law stable at 4 ms) and passive damping 0.2.

For model-based controllers: JOINTS, NOMINAL_POSE, `joint_state(data)`,
`foot_pos_rel_hip(data, env.ids)`, `foot_contact_force(env.sys, data, env.ids)`,
`state_from_obs(obs)`,
`pd_torque`, `action_to_target`/`target_to_action`, and `env.mj_model` for MuJoCo C.

Joint order (JOINTS, also actuator order and action order), per leg left then right:
hip yaw (z), hip roll (x), hip pitch (y), knee (y), ankle pitch (y). Nominal standing
pose NOMINAL_POSE: (0, 0, -0.36, 0.72, -0.36) per leg, which puts each sole centre
0.630 m below its hip (Table 1's z box is [-0.67, -0.59]).

Control, `action_mode='joint'` (default): the action a in [-1, 1]^10 (clipped) is a joint
target q* = NOMINAL_POSE + ACTION_SCALE * a, with ACTION_SCALE = (0.3, 0.3, 0.8, 0.8, 0.5)
rad per leg; at every 4 ms physics substep the torque is `pd_torque(q*, q, qdot)` =
clip(Kp (q* - q) - Kd qdot, -TORQUE_LIMIT, TORQUE_LIMIT), Kp = 160 N*m/rad,
Kd = 18 N*m*s/rad, TORQUE_LIMIT = (28, 60, 60, 60, 28) N*m per leg (Table 3).
`action_mode='torque'`: tau = a * TORQUE_LIMIT held over the control step (for
model-based controllers that compute torques themselves).

Observation (OBS_LAYOUT, 40 floats, no clock or gait phase on purpose: the phase is the
hidden variable the demonstrations must not reveal):
  [0:1]   base (pelvis) height above the floor, m
  [1:4]   gravity direction (unit vector) in the pelvis frame
  [4:7]   pelvis linear velocity in the pelvis frame, m/s
  [7:10]  pelvis angular velocity in the pelvis frame, rad/s
  [10:20] joint positions q, rad (JOINTS order)
  [20:30] joint velocities qdot, rad/s
  [30:40] previous action (the one applied in the step that produced this observation)

Reward = w_p r_pose + w_e r_energy + w_m r_smooth + w_f r_foot + w_trk r_track, weights
(1.0, 0.1, 0.5, 0.3, 0.8) from Table 3:
  r_pose   = 0.5 exp(-||q - q_nom||^2 / pose_sigma) + 0.5 exp(-(g_x^2 + g_y^2) / 0.05),
             g = gravity direction in the pelvis frame (upright term)
  r_energy = -(1/100 W) * mean over substeps of sum_j |tau_j qdot_j|   (mechanical power)
  r_smooth = -||a_t - a_{t-1}||^2
  r_foot   = -(sum_feet [f_z > 5 N] ||v_foot,xy||^2) - [both feet have f_z <= 5 N]
             (slip of a loaded foot, m^2/s^2, and a flight penalty)
  r_track  = exp(-(v_x - command_speed)^2 / track_sigma) - 0.5 v_y^2 - 0.5 omega_z^2,
             v in the heading (pelvis-yaw) frame, omega_z the world yaw rate
Termination (done = 1): pelvis height < min_height (0.45 m), tilt (angle between the
pelvis z axis and world up) > max_tilt (0.8 rad), or `episode_length` steps
(then info['truncation'] = 1; brax's EpisodeWrapper with the same length agrees).

state.info, each step (Table 1 quantities):
  'torque'        [10]   the clipped PD torques applied at the last physics substep, N*m
  'foot_pos'      [2, 3] sole centre relative to its hip site (left, right), in the
                         heading frame: x forward along the pelvis yaw, y left, z world up
  'contact_force' [2, 3] force of the floor on each foot, summed over that foot's
                         contacts, same heading frame: (f_x, f_y) tangential, f_z normal, N
  'last_action' [10], 'step' (), 'truncation' ().
Timing: 'torque' and 'contact_force' are what acted during the last 4 ms substep (MuJoCo
computes constraint forces from the state before integrating); 'foot_pos' and the
observation are the state after it (kinematics are refreshed once per control step).
Reward terms are in state.metrics.

Speed, measured on the project's 2-core CPU (JAX 0.10.2 CPU, MJX 3.17, 16 envs, one
jitted vmapped step, nominal action): 3,500-4,000 control steps/s (17,500-20,000 physics
steps/s); compiling reset and step takes about 25 s each. Random bang-bang actions for
300 steps stay finite.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax import base
from brax.envs.base import PipelineEnv, State
from brax.io import mjcf
from mujoco import mjx
from mujoco.mjx._src import support as mjx_support

XML_PATH = os.path.join(os.path.dirname(__file__), 'assets', 'biped.xml')

_LEG = ('hip_yaw', 'hip_roll', 'hip_pitch', 'knee', 'ankle')
JOINTS = tuple(f'{side}_{j}' for side in ('left', 'right') for j in _LEG)
NOMINAL_POSE = np.array([0.0, 0.0, -0.36, 0.72, -0.36] * 2)
ACTION_SCALE = np.array([0.3, 0.3, 0.8, 0.8, 0.5] * 2)
TORQUE_LIMIT = np.array([28.0, 60.0, 60.0, 60.0, 28.0] * 2)
KP, KD = 160.0, 18.0
NOMINAL_BASE_HEIGHT = 0.681  # pelvis height of the 'home' keyframe, m
OBS_LAYOUT = {
    'base_height': (0, 1),
    'gravity': (1, 4),
    'base_linvel': (4, 7),
    'base_angvel': (7, 10),
    'joint_pos': (10, 20),
    'joint_vel': (20, 30),
    'last_action': (30, 40),
}
OBS_SIZE = 40


def pd_demand(q_target: jax.Array, q: jax.Array, qdot: jax.Array) -> jax.Array:
  """The PD law's torque before the actuator clips it, N*m: KP (q_target - q) - KD qdot.
  All args [..., 10] in JOINTS order (rad, rad/s)."""
  return KP * (q_target - q) - KD * qdot


def pd_torque(q_target: jax.Array, q: jax.Array, qdot: jax.Array) -> jax.Array:
  """Clipped PD torque, N*m. All args [..., 10] in JOINTS order (rad, rad/s).

  tau = clip(KP (q_target - q) - KD qdot, -TORQUE_LIMIT, TORQUE_LIMIT).
  """
  return jnp.clip(pd_demand(q_target, q, qdot), -TORQUE_LIMIT, TORQUE_LIMIT)


def action_to_target(action: jax.Array) -> jax.Array:
  """Joint target q* (rad) from an action in [-1, 1]^10 (clipped first)."""
  return NOMINAL_POSE + ACTION_SCALE * jnp.clip(action, -1.0, 1.0)


def target_to_action(q_target: jax.Array) -> jax.Array:
  """Inverse of action_to_target (not clipped): the action whose target is q_target."""
  return (q_target - NOMINAL_POSE) / ACTION_SCALE


def quat_to_rot(quat: jax.Array) -> jax.Array:
  """[4] (w, x, y, z) unit quaternion -> [3, 3] rotation matrix (body to world)."""
  w, x, y, z = quat
  return jnp.array([
      [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
  ])


def heading_rot(quat: jax.Array) -> jax.Array:
  """[3, 3] rotation about world z by the pelvis yaw (heading frame to world)."""
  w, x, y, z = quat
  yaw = jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
  c, s = jnp.cos(yaw), jnp.sin(yaw)
  return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def state_from_obs(obs: jax.Array) -> tuple[jax.Array, jax.Array]:
  """(qpos [17], qvel [16]) of the state an observation [40] was taken at, up to x, y, yaw.

  The observation holds the pelvis height, its gravity direction (roll and pitch), its
  velocities in the pelvis frame and the joint state; the pelvis is put at x = y = 0 with
  zero yaw. Contact with the flat, uniform floor does not depend on those three, and the
  heading-frame quantities (foot_pos_rel_hip, foot_contact_force) are the same as at the
  original state.
  """
  g = obs[1:4]  # -R^T e_z = -(third row of R); for R = Ry(pitch) Rx(roll): (sin p, -cos p sin r, -cos p cos r)
  pitch = jnp.arcsin(jnp.clip(g[0], -1.0, 1.0))
  roll = jnp.arctan2(-g[1], -g[2])
  cr, sr = jnp.cos(roll / 2), jnp.sin(roll / 2)
  cp, sp = jnp.cos(pitch / 2), jnp.sin(pitch / 2)
  quat = jnp.stack([cp * cr, cp * sr, sp * cr, -sp * sr])  # q_y(pitch) * q_x(roll), (w, x, y, z)
  lin_world = quat_to_rot(quat) @ obs[4:7]
  qpos = jnp.concatenate([jnp.zeros(2, obs.dtype), obs[0:1], quat, obs[10:20]])
  qvel = jnp.concatenate([lin_world, obs[7:10], obs[20:30]])
  return qpos, qvel


class BipedIds:
  """Static MuJoCo ids for the helpers below (numpy ints, safe to close over)."""

  def __init__(self, mj_model: mujoco.MjModel):
    site = lambda n: mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, n)
    geom = lambda n: mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, n)
    self.hip_sites = np.array([site('left_hip'), site('right_hip')])
    self.sole_sites = np.array([site('left_sole'), site('right_sole')])
    self.foot_geoms = np.array([geom('left_foot'), geom('right_foot')])


def foot_pos_rel_hip(data: Any, ids: BipedIds) -> jax.Array:
  """[2, 3] sole centre minus hip site (left, right) in the heading frame, m.

  `data` is an mjx.Data (or brax mjx State) after kinematics; qpos[3:7] the pelvis quat.
  """
  rel_world = data.site_xpos[ids.sole_sites] - data.site_xpos[ids.hip_sites]
  return rel_world @ heading_rot(data.qpos[3:7])  # rows: R^T v


def joint_state(data: Any) -> tuple[jax.Array, jax.Array]:
  """(q [10] rad, qdot [10] rad/s) in JOINTS order from an mjx.Data."""
  return data.qpos[7:], data.qvel[6:]


def foot_contact_force_world(sys: Any, data: Any, ids: BipedIds) -> jax.Array:
  """[2, 3] world-frame force of the floor on each foot, summed over its contacts, N.

  Decodes MJX's constraint forces (efc_force, pyramidal or elliptic cone) with
  mujoco.mjx's own support.contact_force_dim, as mj_contactForce does in C, and rotates
  each contact-frame force into the world. MuJoCo's contact force acts on geom2 along
  the normal from geom1 to geom2, so it is negated where the foot is geom1.
  """
  contact = data._impl.contact  # pylint: disable=protected-access
  force = jnp.zeros((2, 3))
  for dim in set(np.asarray(sys.geom_condim)[ids.foot_geoms].tolist()):
    f6, idx = mjx_support.contact_force_dim(sys, data, dim)
    if idx.size == 0:
      continue
    # contact frame rows are (normal, tangent1, tangent2): world = f @ frame
    f_world = jnp.einsum('ci,cij->cj', f6[:, :3], contact.frame[idx])
    g1, g2 = contact.geom1[idx], contact.geom2[idx]
    for k, g in enumerate(ids.foot_geoms):
      sign = (g2 == g).astype(f_world.dtype) - (g1 == g).astype(f_world.dtype)
      force = force.at[k].add(jnp.sum(sign[:, None] * f_world, axis=0))
  return force


def foot_contact_force(sys: Any, data: Any, ids: BipedIds) -> jax.Array:
  """[2, 3] per-foot floor force in the heading frame (f_x, f_y tangential, f_z), N."""
  return foot_contact_force_world(sys, data, ids) @ heading_rot(data.qpos[3:7])


class Biped(PipelineEnv):
  """Forward walking at `command_speed` for the 10-joint biped (see module docstring)."""

  JOINTS = JOINTS
  NOMINAL_POSE = NOMINAL_POSE
  ACTION_SCALE = ACTION_SCALE
  TORQUE_LIMIT = TORQUE_LIMIT
  OBS_LAYOUT = OBS_LAYOUT

  def __init__(
      self,
      command_speed: float = 0.5,
      episode_length: int = 1000,
      w_pose: float = 1.0,
      w_energy: float = 0.1,
      w_smooth: float = 0.5,
      w_foot: float = 0.3,
      w_track: float = 0.8,
      pose_sigma: float = 1.0,
      track_sigma: float = 0.25,
      min_height: float = 0.45,
      max_tilt: float = 0.8,
      reset_noise_scale: float = 0.01,
      action_mode: str = 'joint',
      **kwargs,
  ):
    if action_mode not in ('joint', 'torque'):
      raise ValueError(f"action_mode must be 'joint' or 'torque', got {action_mode!r}")
    mj_model = mujoco.MjModel.from_xml_path(XML_PATH)
    self.mj_model = mj_model
    self.ids = BipedIds(mj_model)
    sys = mjcf.load_model(mj_model)
    kwargs.setdefault('n_frames', 5)  # 5 x 4 ms = 50 Hz control
    super().__init__(sys=sys, backend='mjx', **kwargs)
    self.command_speed = command_speed
    self.episode_length = episode_length
    self.weights = dict(pose=w_pose, energy=w_energy, smooth=w_smooth, foot=w_foot,
                        track=w_track)
    self._pose_sigma = pose_sigma
    self._track_sigma = track_sigma
    self._min_height = min_height
    self._max_tilt = max_tilt
    self._reset_noise_scale = reset_noise_scale
    self.action_mode = action_mode
    self.init_qpos = jnp.asarray(mj_model.key_qpos[0])

  @property
  def observation_size(self) -> int:
    return OBS_SIZE

  @property
  def action_size(self) -> int:
    return 10

  def reset(self, rng: jax.Array) -> State:
    """Nominal standing pose plus uniform noise (+-reset_noise_scale) on joints and velocities."""
    rng_q, rng_v = jax.random.split(rng)
    s = self._reset_noise_scale
    qpos = self.init_qpos.at[7:].add(jax.random.uniform(rng_q, (10,), minval=-s, maxval=s))
    qvel = jax.random.uniform(rng_v, (self.sys.nv,), minval=-s, maxval=s)
    data = self.pipeline_init(qpos, qvel)
    zero_act = jnp.zeros(10)
    info = {
        'torque': pd_torque(NOMINAL_POSE, qpos[7:], qvel[6:]),
        'foot_pos': foot_pos_rel_hip(data, self.ids),
        'contact_force': foot_contact_force(self.sys, data, self.ids),
        'last_action': zero_act,
        'step': jnp.zeros((), jnp.int32),
        'truncation': jnp.zeros(()),
    }
    metrics = {k: jnp.zeros(()) for k in
               ('r_pose', 'r_energy', 'r_smooth', 'r_foot', 'r_track', 'v_x')}
    obs = self._get_obs(data, zero_act)
    return State(data, obs, jnp.zeros(()), jnp.zeros(()), metrics, info)

  def physics(self, data: Any, action: jax.Array):
    """One control step of `action` (clipped) from mjx data: n_frames substeps, the PD torque
    recomputed from the current q, qdot at each one (step calls this; so do the Table 1
    contact constraints, at demonstration states).

    Returns (data, last substep torque [10], mean mechanical power sum_j |tau qdot| in W).
    """
    q_target = action_to_target(action)
    hold = jnp.clip(action, -1.0, 1.0) * TORQUE_LIMIT

    def substep(d, _):
      if self.action_mode == 'joint':
        tau = pd_torque(q_target, d.qpos[7:], d.qvel[6:])
      else:
        tau = hold
      d = self._pipeline.step(self.sys, d, tau, self._debug)
      power = jnp.sum(jnp.abs(tau * d.qvel[6:]))
      return d, (tau, power)

    data, (taus, powers) = jax.lax.scan(substep, data, (), self._n_frames)
    # mjx.step leaves positions-derived fields (site_xpos, xpos, ...) at the state before
    # its integration, as mj_step does; refresh them so that foot positions match qpos.
    data = mjx.kinematics(self.sys, data)
    data = data.replace(x=base.Transform(pos=data.xpos[1:], rot=data.xquat[1:]))
    return data, taus[-1], jnp.mean(powers)

  def step(self, state: State, action: jax.Array) -> State:
    action = jnp.clip(action, -1.0, 1.0)
    data0 = state.pipeline_state
    data, tau, power = self.physics(data0, action)

    quat = data.qpos[3:7]
    rot = quat_to_rot(quat)
    head = heading_rot(quat)
    gravity = -rot[2]  # world -z in the pelvis frame: R^T (0, 0, -1)
    v_head = data.qvel[0:3] @ head  # world linear velocity -> heading frame
    yaw_rate = (rot @ data.qvel[3:6])[2]  # MuJoCo free-joint angvel is body-frame
    q = data.qpos[7:]

    foot_pos = foot_pos_rel_hip(data, self.ids)
    force = foot_contact_force(self.sys, data, self.ids)
    loaded = force[:, 2] > 5.0
    sole = self.ids.sole_sites
    v_foot = (data.site_xpos[sole] - data0.site_xpos[sole]) / self.dt

    r_pose = (0.5 * jnp.exp(-jnp.sum((q - NOMINAL_POSE) ** 2) / self._pose_sigma)
              + 0.5 * jnp.exp(-jnp.sum(gravity[:2] ** 2) / 0.05))
    r_energy = -power / 100.0
    r_smooth = -jnp.sum((action - state.info['last_action']) ** 2)
    r_foot = (-jnp.sum(loaded * jnp.sum(v_foot[:, :2] ** 2, axis=-1))
              - jnp.all(~loaded).astype(jnp.float32))
    r_track = (jnp.exp(-(v_head[0] - self.command_speed) ** 2 / self._track_sigma)
               - 0.5 * v_head[1] ** 2 - 0.5 * yaw_rate ** 2)
    w = self.weights
    reward = (w['pose'] * r_pose + w['energy'] * r_energy + w['smooth'] * r_smooth
              + w['foot'] * r_foot + w['track'] * r_track)

    step = state.info['step'] + 1
    fallen = (data.qpos[2] < self._min_height) | (-gravity[2] < jnp.cos(self._max_tilt))
    timeout = step >= self.episode_length
    done = (fallen | timeout).astype(jnp.float32)

    info = dict(state.info)
    info.update(torque=tau, foot_pos=foot_pos, contact_force=force, last_action=action,
                step=step, truncation=(timeout & ~fallen).astype(jnp.float32))
    metrics = dict(r_pose=r_pose, r_energy=r_energy, r_smooth=r_smooth, r_foot=r_foot,
                   r_track=r_track, v_x=v_head[0])
    obs = self._get_obs(data, action)
    return state.replace(pipeline_state=data, obs=obs, reward=reward, done=done,
                         metrics=metrics, info=info)

  def _get_obs(self, data: Any, last_action: jax.Array) -> jax.Array:
    """[40] observation, layout OBS_LAYOUT."""
    rot = quat_to_rot(data.qpos[3:7])
    return jnp.concatenate([
        data.qpos[2:3],
        -rot[2],  # gravity direction in the pelvis frame
        data.qvel[0:3] @ rot,  # R^T v: world linear velocity -> pelvis frame
        data.qvel[3:6],  # already pelvis frame for a MuJoCo free joint
        data.qpos[7:],
        data.qvel[6:],
        last_action,
    ])
