"""Model-based walking expert for the 10-joint biped (no learning), driven by a gait clock.

    policy_fn(params, carry, obs, key) -> (action, carry)      (pure JAX, jit/vmap-able)
    init_carry() -> carry

The carry is the controller's hidden state: the gait phase (clock), time since start,
the foot positions latched at the last support switch, and a low-passed base velocity.
The observation (envs/biped.py OBS_LAYOUT) gives everything else; the clock is never
in it, so demonstrations (obs, action) hide the phase.

Design, per 20 ms control step:
  * clock: phase in [0, 1) advances by dt / (2 step_time); phase < 0.5: left leg swings,
    right leg stands; phase >= 0.5 the other way round. At each switch the two feet's
    current positions (forward kinematics of the measured q and torso tilt) are latched.
  * stance foot: pushed back from its touchdown position at the (ramped) command speed,
    z target stance_z - stance_comp relative to the hip (blended in over comp_ramp of the
    stance): the extra 2.5 cm offsets the PD sag under the body weight.
  * swing foot: smooth (cosine) interpolation from its lift-off point to a Raibert
    placement x = v T/2 + k_x (v - v_cmd), y = +-width + k_y v_y (v: filtered base
    velocity, heading frame); z goes from its lift-off height to the measured stance-sole
    height (where the floor is) + swing_end, with a sine bump up to swing_apex (Table 1's
    z box is [-0.67, -0.59]). The command speed ramps up over ramp_time from standing.
  * torso: the stance hip pitch/roll targets get PD terms on torso pitch/roll.
  * analytic IK (`leg_ik`): hip yaw 0, hip roll from the lateral offset, hip pitch /
    knee / ankle from the sagittal 2-link IK with the sole kept level in the world.
  * joint targets -> `target_to_action` (clipped to [-1, 1]).

Measured with the defaults (`experiments/biped_walk.py --episodes 64 --seconds 20
--backend mjx`: MJX env envs.biped.Biped on CPU, reset noise +-0.01 on joints and
velocities, command speeds U[0.3, 0.5], 1000 control steps = 20 s per episode):
  seed 0: fall-free 64/64; mean forward speed 0.353 m/s vs mean command 0.404 m/s (0.87 of
          the command on average, the 2 s ramp from standing included); Table 1 ranges all
          held on 99.98% of steps (per-joint torque limits, |f_xy| <= 100 N, 0 <= f_z <= 400 N,
          the foot box); the few misses are touchdowns up to 456 N.
  seed 1: fall-free 64/64; speed/command 0.87; Table 1 on 99.97% of steps.
Robust to action noise, which is what imitation needs (a learner's errors are such noise):
executing action + N(0, 0.1^2) per step, 20 s episodes, the defaults keep 69% of 32 episodes
upright (`biped_walk.py --episodes 32 --action-noise 0.1`; 79% of 24 in the grid's draw), where
the earlier gains (before commit 5c2b6f1, 2026-12-12: k_pitch 3, k_roll 1, k_roll_d 0.1, 0.5 m/s)
kept 0% (38% at noise 0.05). Found by a grid over the gains under that noise: roll
stiffness and damping (3, 0.3) mattered most, then a slower command (0.4) and k_pitch 5;
swing_power 1.25 (a softer touchdown) brings f_z back under 400 N, which the stiffer roll
loop had pushed to 97% of steps; swing_power 2 holds f_z on 100% of steps but keeps only
16% upright under the noise. With these gains, BC on DART demos (make_demos --biped-noise
0.05) walks: 16/16 episodes fall-free at 0.99 of the expert's speed (results/biped.md).
Earlier defaults (k_roll 1, k_roll_d 0.1, k_pitch 3, swing_power 1, 0.5 m/s) walked 64/64
noise-free with Table 1 on 99.97% of steps, but no imitated policy stayed up beyond 2 s.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs.biped import OBS_LAYOUT, target_to_action

THIGH = 0.31
SHANK = 0.31
SOLE = 0.05  # ankle axis to sole centre
DT = 0.02



class ExpertParams(NamedTuple):
  command_speed: float = 0.4
  step_time: float = 0.3  # one single-support phase, s
  stance_z: float = -0.63  # swing start/end height of the sole relative to the hip
  stance_comp: float = 0.025  # stance target this much lower: offsets the PD sag under load
  comp_ramp: float = 1.0  # fraction of stance over which stance_comp is blended in
  swing_apex: float = -0.597  # highest swing target (Table 1: z <= -0.59)
  swing_power: float = 1.25  # 2: zero vertical foot speed at lift-off and touchdown
  swing_warp: float = 1.0
  unload: float = 0.0  # 1: blend the stance sag offset out over comp_ramp after lift-off
  ground_track: float = 1.0  # 1: land at the measured stance-sole height (_swing_z_ground)
  swing_x_frac: float = 1.0
  swing_end: float = -0.0085  # swing ends this much below the floor height (ensures touchdown)
  k_x: float = 0.25
  k_y: float = 0.15
  width: float = 0.0  # extra lateral foot offset from the hip, m
  k_pitch: float = 5.0
  k_pitch_d: float = 0.3
  k_roll: float = 3.0
  k_roll_d: float = 0.3
  ramp_time: float = 2.0
  vel_filter: float = 0.3  # low-pass weight per step on the measured velocity
  pitch_ref: float = 0.0


class ExpertCarry(NamedTuple):
  phase: jax.Array  # [] in [0, 1)
  time: jax.Array  # [] s
  start_pos: jax.Array  # [2, 3] foot positions (heading frame) latched at the last switch
  vel: jax.Array  # [3] filtered base velocity, heading frame


def init_carry() -> ExpertCarry:
  nom = jnp.array([[0.0, 0.0, -0.63], [0.0, 0.0, -0.63]])
  return ExpertCarry(jnp.zeros(()), jnp.zeros(()), nom, jnp.zeros(3))


def tilt_from_gravity(g: jax.Array) -> tuple[jax.Array, jax.Array]:
  """(pitch, roll) of the pelvis with R = R_y(pitch) R_x(roll), from g = R^T (0,0,-1)."""
  pitch = jnp.arcsin(jnp.clip(g[0], -1.0, 1.0))
  roll = jnp.arctan2(-g[1], -g[2])
  return pitch, roll


def _rx(a):
  c, s = jnp.cos(a), jnp.sin(a)
  return jnp.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a):
  c, s = jnp.cos(a), jnp.sin(a)
  return jnp.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(a):
  c, s = jnp.cos(a), jnp.sin(a)
  return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def tilt_rot(pitch, roll):
  """Pelvis-to-heading rotation (no yaw)."""
  return _ry(pitch) @ _rx(roll)


def leg_fk(q5: jax.Array) -> jax.Array:
  """Sole centre relative to the hip site, pelvis frame, for one leg's 5 joints."""
  yaw, roll, pitch, knee, ankle = q5[0], q5[1], q5[2], q5[3], q5[4]
  down = jnp.array([0.0, 0.0, -1.0])
  r_thigh = _rz(yaw) @ _rx(roll) @ _ry(pitch)
  r_shank = r_thigh @ _ry(knee)
  r_foot = r_shank @ _ry(ankle)
  return THIGH * (r_thigh @ down) + SHANK * (r_shank @ down) + SOLE * (r_foot @ down)


def leg_ik(p: jax.Array, foot_pitch: jax.Array = 0.0) -> jax.Array:
  """Joint angles (yaw, roll, pitch, knee, ankle) placing the sole at p (pelvis frame).

  foot_pitch: the sole's pitch relative to the pelvis, about y (for a level sole in the
  world, minus the pelvis pitch). Hip yaw is 0. Out-of-reach targets are clipped to a
  slightly bent knee.
  """
  px, py, pz = p[0], p[1], p[2]
  roll = jnp.arctan2(py, -pz)
  r = jnp.sqrt(py ** 2 + pz ** 2)  # sagittal-plane depth in the rolled frame
  # sole offset from the ankle in the rolled sagittal frame (x, z): R_y(phi) (0, -SOLE)
  ax = px + SOLE * jnp.sin(foot_pitch)
  az = -r + SOLE * jnp.cos(foot_pitch)
  d = jnp.sqrt(ax ** 2 + az ** 2)
  d = jnp.clip(d, 0.2, THIGH + SHANK - 1e-3)
  cos_k = (d ** 2 - THIGH ** 2 - SHANK ** 2) / (2 * THIGH * SHANK)
  knee = jnp.arccos(jnp.clip(cos_k, -1.0, 1.0))
  direction = jnp.arctan2(-ax, -az)
  # equal links: the thigh leads the hip-ankle line by half the knee angle
  alpha = jnp.arctan2(SHANK * jnp.sin(knee), THIGH + SHANK * jnp.cos(knee))
  pitch = direction - alpha
  ankle = foot_pitch - pitch - knee
  return jnp.stack([jnp.zeros_like(px), roll, pitch, knee, ankle])


def _smooth(s):
  return 0.5 - 0.5 * jnp.cos(jnp.pi * jnp.clip(s, 0.0, 1.0))


def _bump(s):
  # sin(pi * 1) is -8.7e-8 in float32, and a negative base to a traced float power is NaN.
  return jnp.maximum(jnp.sin(jnp.pi * s), 0.0)


def _swing_z(p, s):
  """Swing sole height: stance_z -> swing_apex (s = 0.5) -> stance_z + swing_end."""
  s = jnp.clip(s, 0.0, 1.0)
  sw = s ** p.swing_warp  # < 1: earlier apex, slower descent at touchdown
  up = p.stance_z + (p.swing_apex - p.stance_z) * _bump(sw) ** p.swing_power
  # the load comes off gradually: the stance sag offset is blended out as the new stance
  # leg blends its own in (no sudden drop of the body onto the landing leg)
  return up + p.swing_end * _smooth(s) - p.unload * p.stance_comp * (1.0 - _smooth(s / p.comp_ramp))


def _swing_z_ground(p, s, z_start, z_ground):
  """Swing sole height from its lift-off height to the measured stance-sole height (where
  the floor is, relative to the hip) plus swing_end, with a sine bump up to swing_apex."""
  s = jnp.clip(s, 0.0, 1.0)
  b = _smooth(s)
  base = z_start + b * (z_ground + p.swing_end - z_start)
  return base + (p.swing_apex - base) * _bump(s) ** p.swing_power


def policy_fn(params: ExpertParams, carry: ExpertCarry, obs: jax.Array, key=None):
  """One control step: (action [10], next carry). `key` is unused (deterministic)."""
  del key
  p = params
  part = lambda name: obs[slice(*OBS_LAYOUT[name])]
  g, v_body, w_body, q = part('gravity'), part('base_linvel'), part('base_angvel'), part('joint_pos')
  pitch, roll = tilt_from_gravity(g)
  rot = tilt_rot(pitch, roll)
  v = rot @ v_body
  vel = carry.vel + p.vel_filter * (v - carry.vel)

  # clock
  phase = carry.phase + DT / (2.0 * p.step_time)
  wrapped = phase >= 1.0
  phase = jnp.where(wrapped, phase - 1.0, phase)
  switched = wrapped | ((carry.phase < 0.5) & (phase >= 0.5))
  feet_now = jnp.stack([rot @ leg_fk(q[0:5]), rot @ leg_fk(q[5:10])])
  start_pos = jnp.where(switched, feet_now, carry.start_pos)
  left_swing = phase < 0.5
  s = jnp.where(left_swing, phase, phase - 0.5) * 2.0  # progress in this half
  t_in = s * p.step_time
  time = carry.time + DT
  v_cmd = p.command_speed * jnp.clip(time / p.ramp_time, 0.0, 1.0)

  side = jnp.where(left_swing, 1.0, -1.0)  # +y for the left leg

  # stance foot: push back at the commanded speed
  st_start = jnp.where(left_swing, start_pos[1], start_pos[0])
  st_now = jnp.where(left_swing, feet_now[1], feet_now[0])
  st = jnp.array([st_start[0] - v_cmd * t_in, st_start[1], p.stance_z - p.stance_comp * _smooth(s / p.comp_ramp)])
  # swing foot: Raibert placement
  sw_start = jnp.where(left_swing, start_pos[0], start_pos[1])
  x_td = vel[0] * p.step_time / 2 + p.k_x * (vel[0] - v_cmd)
  y_td = side * p.width + vel[1] * p.step_time / 2 + p.k_y * vel[1]
  x_td = jnp.clip(x_td, -0.25, 0.25)
  y_td = jnp.clip(y_td, -0.12, 0.12)
  b = _smooth(s / p.swing_x_frac)  # horizontal placement done by s = swing_x_frac
  sw = jnp.array([sw_start[0] + b * (x_td - sw_start[0]),
                  sw_start[1] + b * (y_td - sw_start[1]),
                  jnp.where(p.ground_track > 0, _swing_z_ground(p, s, sw_start[2], st_now[2]),
                            _swing_z(p, s))])

  left_h = jnp.where(left_swing, sw, st)
  right_h = jnp.where(left_swing, st, sw)
  # heading frame -> pelvis frame; sole level in the world
  left_b = rot.T @ left_h
  right_b = rot.T @ right_h
  q_l = leg_ik(left_b, -pitch)
  q_r = leg_ik(right_b, -pitch)

  # torso PD through the stance hip (pitch and roll)
  d_pitch = p.k_pitch * (pitch - p.pitch_ref) + p.k_pitch_d * w_body[1]
  d_roll = p.k_roll * roll + p.k_roll_d * w_body[0]
  corr = jnp.array([0.0, d_roll, d_pitch, 0.0, 0.0])
  q_l = q_l + jnp.where(left_swing, 0.0, 1.0) * corr
  q_r = q_r + jnp.where(left_swing, 1.0, 0.0) * corr
  target = jnp.concatenate([q_l, q_r])
  action = jnp.clip(target_to_action(target), -1.0, 1.0)
  return action, ExpertCarry(phase, time, start_pos, vel)
