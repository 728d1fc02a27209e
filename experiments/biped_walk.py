"""Run the model-based biped walking expert and measure it (Table 1 ranges, falls, speed).

    python experiments/biped_walk.py --episodes 64 --seconds 20 [--command 0.4]
        [--backend mjx|c] [--out results/]

Command speeds are drawn from U[command - 0.1, command + 0.1] per episode; the env's
reset noise (+-0.01 on joints and velocities) randomises the initial state. The last
printed line is a JSON summary. A figure (base height, forward speed, foot heights,
contact forces, torques vs limits; episode 0) goes to --out.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402

from envs import biped as B  # noqa: E402
from envs import biped_expert as E  # noqa: E402

from envs.biped_gait import table1_ok  # noqa: E402  (shared with the learned policies' gait report)


# ----------------------------------------------------------------------------- MuJoCo C
class CSim:
  """MuJoCo C mirror of envs.biped.Biped (same XML, PD per 4 ms substep, obs, info)."""

  def __init__(self):
    self.m = mujoco.MjModel.from_xml_path(B.XML_PATH)
    self.d = mujoco.MjData(self.m)
    self.ids = B.BipedIds(self.m)
    self.foot_geoms = list(self.ids.foot_geoms)

  def reset(self, rng: np.random.Generator, noise=0.01):
    m, d = self.m, self.d
    mujoco.mj_resetData(m, d)
    d.qpos[:] = m.key_qpos[0]
    d.qpos[7:] += rng.uniform(-noise, noise, 10)
    d.qvel[:] = rng.uniform(-noise, noise, m.nv)
    mujoco.mj_forward(m, d)
    self.last_action = np.zeros(10)
    return self.obs()

  def rot(self):
    r = np.zeros(9)
    mujoco.mju_quat2Mat(r, self.d.qpos[3:7])
    return r.reshape(3, 3)

  def head(self):
    return np.asarray(B.heading_rot(np.asarray(self.d.qpos[3:7])))

  def obs(self):
    d, rot = self.d, self.rot()
    return np.concatenate([d.qpos[2:3], -rot[2], d.qvel[0:3] @ rot, d.qvel[3:6], d.qpos[7:],
                           d.qvel[6:], self.last_action])

  def contact_force(self):
    m, d = self.m, self.d
    f = np.zeros((2, 3))
    f6 = np.zeros(6)
    for i in range(d.ncon):
      c = d.contact[i]
      for k, g in enumerate(self.foot_geoms):
        sign = int(c.geom2 == g) - int(c.geom1 == g)
        if sign:
          mujoco.mj_contactForce(m, d, i, f6)
          f[k] += sign * (f6[:3] @ c.frame.reshape(3, 3))
    return f @ self.head()

  def step(self, action):
    m, d = self.m, self.d
    action = np.clip(action, -1, 1)
    qt = B.NOMINAL_POSE + B.ACTION_SCALE * action
    for _ in range(5):
      # the env's PD law; pd_demand is plain arithmetic, so numpy in gives numpy out (no jax dispatch per substep)
      tau = np.clip(B.pd_demand(qt, d.qpos[7:], d.qvel[6:]), -B.TORQUE_LIMIT, B.TORQUE_LIMIT)
      d.ctrl[:] = tau
      mujoco.mj_forward(m, d)  # contact forces of the state that is integrated
      force = self.contact_force()
      mujoco.mj_step(m, d)
    mujoco.mj_kinematics(m, d)
    self.last_action = action
    rel = d.site_xpos[self.ids.sole_sites] - d.site_xpos[self.ids.hip_sites]
    foot_pos = rel @ self.head()
    v_head = d.qvel[0:3] @ self.head()
    rot = self.rot()
    fallen = d.qpos[2] < 0.45 or rot[2, 2] < np.cos(0.8)
    sole_z = d.site_xpos[self.ids.sole_sites][:, 2].copy()
    return self.obs(), dict(torque=tau, contact_force=force, foot_pos=foot_pos,
                            v_x=v_head[0], height=d.qpos[2], sole_z=sole_z,
                            x=d.qpos[0]), fallen


_POLICY = jax.jit(E.policy_fn)


def run_c(params_list, seconds, seed=0):
  sim = CSim()
  rng = np.random.default_rng(seed)
  n = int(round(seconds / 0.02))
  out = []
  for params in params_list:
    obs = sim.reset(rng)
    carry = E.init_carry()
    x0 = sim.d.qpos[0]
    logs = []
    fell = False
    for t in range(n):
      a, carry = _POLICY(params, carry, jnp.asarray(obs, jnp.float32), None)
      obs, info, fallen = sim.step(np.asarray(a, np.float64))
      logs.append(info)
      if fallen:
        fell = True
        break
    rec = {k: np.stack([l[k] for l in logs]) for k in logs[0]}
    rec['fell'] = fell
    rec['steps'] = len(logs)
    rec['distance'] = sim.d.qpos[0] - x0
    out.append(rec)
  return out


# ----------------------------------------------------------------------------- MJX
def run_mjx(params_list, seconds, seed=0, action_noise=0.0):
  n = int(round(seconds / 0.02))
  env = B.Biped(episode_length=n + 1)
  params = jax.tree_util.tree_map(lambda *x: jnp.asarray(np.array(x), jnp.float32), *params_list)
  keys = jax.random.split(jax.random.PRNGKey(seed), len(params_list))

  def episode(p, key):
    state = env.reset(key)

    def body(c, step_key):
      state, carry, dead = c
      a, carry2 = E.policy_fn(p, carry, state.obs, None)
      if action_noise > 0:  # robustness probe: perturb the executed action, as a learner's errors do
        a = jnp.clip(a + action_noise * jax.random.normal(step_key, a.shape), -1.0, 1.0)
      ns = env.step(state, a)
      fallen = (ns.done > 0) & (ns.info['truncation'] == 0)
      # freeze after a fall
      ns = jax.tree_util.tree_map(lambda new, old: jnp.where(dead, old, new), ns, state)
      alive = ~dead
      dead2 = dead | fallen
      rec = dict(torque=ns.info['torque'], contact_force=ns.info['contact_force'],
                 foot_pos=ns.info['foot_pos'], v_x=ns.metrics['v_x'],
                 height=ns.pipeline_state.qpos[2],
                 sole_z=ns.pipeline_state.site_xpos[env.ids.sole_sites][:, 2],
                 x=ns.pipeline_state.qpos[0], alive=alive)
      return (ns, carry2, dead2), rec

    (_, _, dead), rec = jax.lax.scan(body, (state, E.init_carry(), jnp.array(False)),
                                     jax.random.split(jax.random.fold_in(key, 7), n))
    return dead, rec

  dead, rec = jax.jit(jax.vmap(episode))(params, keys)
  dead = np.asarray(dead)
  rec = jax.tree_util.tree_map(np.asarray, rec)
  out = []
  for i in range(len(params_list)):
    steps = int(rec['alive'][i].sum())
    r = {k: v[i, :steps] for k, v in rec.items() if k != 'alive'}
    r['fell'] = bool(dead[i])
    r['steps'] = steps
    r['distance'] = float(r['x'][-1] - r['x'][0]) if steps else 0.0
    out.append(r)
  return out


def summarize(recs, cmds, seconds):
  fall_free = np.mean([not r['fell'] for r in recs])
  speeds = np.array([r['distance'] / max(r['steps'] * 0.02, 1e-9) for r in recs])
  ok = np.concatenate([table1_ok(r['torque'], r['contact_force'], r['foot_pos']) for r in recs])
  ratio = speeds / np.asarray(cmds)
  return dict(episodes=len(recs), seconds=seconds, fall_free_fraction=float(fall_free),
              mean_speed=float(speeds.mean()), command_speed=float(np.mean(cmds)),
              mean_speed_ratio=float(ratio.mean()),
              table1_within_fraction=float(ok.mean()),
              table1_fz_max=float(max(r['contact_force'][..., 2].max() for r in recs)),
              table1_z_range=[float(min(r['foot_pos'][..., 2].min() for r in recs)),
                              float(max(r['foot_pos'][..., 2].max() for r in recs))])


def plot(rec, path, cmd):
  import matplotlib
  matplotlib.use('Agg')
  import matplotlib.pyplot as plt
  t = np.arange(rec['steps']) * 0.02
  fig, ax = plt.subplots(5, 1, figsize=(11, 13), sharex=True)
  ax[0].plot(t, rec['height']); ax[0].axhline(0.45, color='r', ls='--')
  ax[0].set_ylabel('base height, m')
  ax[1].plot(t, rec['v_x'], label='v_x'); ax[1].axhline(cmd, color='k', ls='--', label='cmd')
  ax[1].set_ylabel('forward speed, m/s'); ax[1].legend()
  ax[2].plot(t, rec['sole_z'][:, 0], label='left sole z (world)')
  ax[2].plot(t, rec['sole_z'][:, 1], label='right sole z (world)')
  ax[2].plot(t, rec['foot_pos'][:, 0, 2] + 0.63, ':', label='left z rel hip + 0.63')
  ax[2].plot(t, rec['foot_pos'][:, 1, 2] + 0.63, ':', label='right z rel hip + 0.63')
  ax[2].axhline(-0.59 + 0.63, color='r', ls='--', lw=0.8)
  ax[2].set_ylabel('foot height, m'); ax[2].legend(fontsize=7)
  ax[3].plot(t, rec['contact_force'][:, 0, 2], label='left f_z')
  ax[3].plot(t, rec['contact_force'][:, 1, 2], label='right f_z')
  ax[3].plot(t, rec['contact_force'][:, 0, 0], label='left f_x', lw=0.7)
  ax[3].plot(t, rec['contact_force'][:, 1, 0], label='right f_x', lw=0.7)
  ax[3].axhline(400, color='r', ls='--'); ax[3].set_ylabel('contact force, N')
  ax[3].legend(fontsize=7)
  for j in range(10):
    ax[4].plot(t, rec['torque'][:, j], lw=0.7, label=B.JOINTS[j])
  for lim in (28, 60):
    ax[4].axhline(lim, color='r', ls='--', lw=0.8); ax[4].axhline(-lim, color='r', ls='--', lw=0.8)
  ax[4].set_ylabel('torque, N*m'); ax[4].set_xlabel('time, s'); ax[4].legend(fontsize=6, ncol=5)
  fig.tight_layout()
  fig.savefig(path, dpi=80)
  plt.close(fig)


def main():
  ap = argparse.ArgumentParser()
  ap.add_argument('--episodes', type=int, default=8)
  ap.add_argument('--seconds', type=float, default=20.0)
  ap.add_argument('--command', type=float, default=E.ExpertParams().command_speed)
  ap.add_argument('--spread', type=float, default=0.1)
  ap.add_argument('--backend', choices=('mjx', 'c'), default='mjx')
  ap.add_argument('--out', default='results')
  ap.add_argument('--seed', type=int, default=0)
  ap.add_argument('--action-noise', type=float, default=0.0,
                  help='MJX only: execute action + N(0, sigma^2) per step (robustness to imitation errors)')
  ap.add_argument('--params', default='{}', help='JSON overrides of ExpertParams fields')
  args = ap.parse_args()
  rng = np.random.default_rng(args.seed + 1)
  cmds = rng.uniform(args.command - args.spread, args.command + args.spread, args.episodes)
  overrides = json.loads(args.params)
  params_list = [E.ExpertParams(command_speed=float(c), **overrides) for c in cmds]
  t0 = time.time()
  if args.action_noise and args.backend != 'mjx':
    ap.error('--action-noise needs --backend mjx')
  if args.backend == 'c':
    recs = run_c(params_list, args.seconds, args.seed)
  else:
    recs = run_mjx(params_list, args.seconds, args.seed, args.action_noise)
  summary = summarize(recs, cmds, args.seconds)
  summary['backend'] = args.backend
  summary['action_noise'] = args.action_noise
  summary['params_overrides'] = overrides
  summary['wall_s'] = round(time.time() - t0, 1)
  os.makedirs(args.out, exist_ok=True)
  fig = os.path.join(args.out, f'biped_walk_{args.backend}.png')
  plot(recs[0], fig, cmds[0])
  summary['figure'] = fig
  print(json.dumps(summary))


if __name__ == '__main__':
  main()
