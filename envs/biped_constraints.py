"""Table 1's physics limits of the biped as SPFFO M-step constraints (`Config.task_constraints`).

Computed on the demonstration states from the policy's predicted action (the mean of
pi_L for every option, weighted by the posterior gamma), differentiable in the parameters:

  torque      tau = Kp (q* - q) - Kd qdot with q* = NOMINAL_POSE + ACTION_SCALE a and (q, qdot)
              read from the observation: the PD torque the action asks for at the first
              physics substep of the control step (later substeps see a q closer to q*, so
              this is the largest of them when the joint starts at rest).
              c_j = E[max(0, |tau_j| - limit_j) / limit_j] - tol, one entry per joint.
  foot box    the target sole position relative to the hip, leg_fk(q*) per leg (the pose the
              PD loop drives towards); c = E[distance outside Table 1's box, m] - tol, one
              entry per axis (x, y, z).

The contact-force limits of Table 1 are not constrained here: they need the contact solve
of a simulated step (mjx.step) at every demonstration state and option, which we leave to a
later version; `experiments/biped_walk.py` measures them on rollouts.
E[.] is over valid steps and options with weights gamma; tol = 1e-3 leaves room for float
noise and for demonstrations that themselves touch a limit. Multipliers start at
lambda_phys = 0.01 (the issue's value) and move by projected dual ascent like every
constraint of the core (spffo_jax/constraints.py); their values and violation rates are
logged every epoch in metrics.jsonl.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs import biped, biped_expert
from spffo_jax.constraints import Constraint, ConstraintInputs

FOOT_BOX_LOW = np.array([-0.3, -0.15, -0.67])
FOOT_BOX_HIGH = np.array([0.3, 0.15, -0.59])
LAMBDA_PHYS = 0.01
TOL = 1e-3


def _joint_state(obs):
    lo, hi = biped.OBS_LAYOUT["joint_pos"]
    vlo, vhi = biped.OBS_LAYOUT["joint_vel"]
    return obs[..., lo:hi], obs[..., vlo:vhi]


def target_pose(act):
    return jnp.asarray(biped.NOMINAL_POSE) + jnp.asarray(biped.ACTION_SCALE) * act


def implied_torque(obs, act):
    """[..., 10] PD torque of action `act` at state `obs` (before clipping)."""
    q, qd = _joint_state(obs)
    return biped.pd_demand(target_pose(act), q, qd)


def target_feet(act):
    """[..., 2, 3] sole centres of the target pose relative to each hip (pelvis frame)."""
    q = target_pose(act)
    fk = jnp.vectorize(biped_expert.leg_fk, signature="(5)->(3)")
    return jnp.stack([fk(q[..., :5]), fk(q[..., 5:])], axis=-2)


def _expect(inputs: ConstraintInputs, values):
    """E over valid steps and options, weights gamma: values [B, T, K, ...] -> [...]."""
    w = inputs.gamma * inputs.mask[..., None]
    w = w.reshape(w.shape + (1,) * (values.ndim - 3))
    return jnp.sum(w * values, axis=(0, 1, 2)) / jnp.maximum(jnp.sum(inputs.mask), 1)


def torque_excess(inputs: ConstraintInputs):
    obs = inputs.obs[:, :, None, :]  # one state, every option's action
    tau = implied_torque(obs, inputs.act_mean)
    limit = jnp.asarray(biped.TORQUE_LIMIT)
    return _expect(inputs, jax.nn.relu(jnp.abs(tau) - limit) / limit) - TOL


def foot_box_excess(inputs: ConstraintInputs):
    feet = target_feet(inputs.act_mean)  # [B, T, K, 2, 3]
    out = jax.nn.relu(feet - FOOT_BOX_HIGH) + jax.nn.relu(FOOT_BOX_LOW - feet)
    return _expect(inputs, out.sum(-2)) - TOL


def table1_constraints(step_size: float = 1.0) -> tuple[Constraint, ...]:
    return (
        Constraint("torque", torque_excess, step_size=step_size, init_multiplier=LAMBDA_PHYS),
        Constraint("foot_box", foot_box_excess, step_size=step_size, init_multiplier=LAMBDA_PHYS),
    )
