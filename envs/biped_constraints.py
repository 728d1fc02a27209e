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
  contact     the force of the floor on each foot after the control step, as the env reports it
              (info['contact_force'], the last 4 ms substep), simulated from the demonstration
              state (`biped.state_from_obs`) under the predicted action with `Biped.physics`;
              c = E[excess over 400 N normal, over 100 N per tangential axis, / limit] - tol,
              entries (normal, tangential x, tangential y) summed over both feet. The normal
              force is >= 0 by MuJoCo's friction cone, so its lower bound needs no multiplier.

The contact solve is a `lax.while_loop`, which reverse mode cannot differentiate, and a
simulated step costs far more than the networks. So the force is linearised once, before
training, about the demonstrated action a_d at every training state (`contact_linearisation`,
the constraint's `precompute`): f(a) ~ f(a_d) + J (a - a_d), J = df/da by forward mode
(`jax.jacfwd`, 10 tangents through the five substeps). MuJoCo's soft contacts make f smooth
in a while the contact set and cone faces stay the same, and the predicted actions stay near
the demonstrated ones; `test_biped_constraints` checks the linear model against fresh
simulations. The force is that of the control step rather than the first substep's, whose
torque jump puts 7% of the demonstrations' own steps above 400 N (0.8% after the step).
E[.] is over valid steps and options with weights gamma; tol = 1e-3 leaves room for float
noise and for demonstrations that themselves touch a limit. Multipliers start at
lambda_phys = 0.01 (the value the biped task specifies) and move by projected dual ascent like every
constraint of the core (spffo_jax/spffo/constraints.py); their values and violation rates are
logged every epoch in metrics.jsonl.
"""

from __future__ import annotations

import functools
import os
import subprocess
import sys
import tempfile

import jax
import jax.numpy as jnp
import numpy as np

from envs import biped, biped_expert
from spffo_jax.spffo.constraints import Constraint, ConstraintInputs

FOOT_BOX_LOW = np.array([-0.3, -0.15, -0.67])
FOOT_BOX_HIGH = np.array([0.3, 0.15, -0.59])
LAMBDA_PHYS = 0.01
TOL = 1e-3
NORMAL_FORCE_MAX = 400.0  # N
TANGENTIAL_FORCE_MAX = 100.0  # N, each axis of the heading frame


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


@functools.lru_cache(maxsize=1)
def _contact_model():
    """{"force": jitted (obs [n, 40], act [n, 10]) -> (force [n, 2, 3],), "jacobian": (the force, d/da [n, 2, 3, 10])}."""
    env = biped.Biped()

    def force(obs, act):
        data = env.pipeline_init(*biped.state_from_obs(obs))
        data, _, _ = env.physics(data, act)
        return biped.foot_contact_force(env.sys, data, env.ids)

    def with_jacobian(obs, act):
        return force(obs, act), jax.jacfwd(lambda a: force(obs, a))(act)

    return {"force": jax.jit(jax.vmap(lambda obs, act: (force(obs, act),))), "jacobian": jax.jit(jax.vmap(with_jacobian))}


def _solve_here(which: str, obs: np.ndarray, act: np.ndarray):
    """_contact_model()[which] over [n, ...] numpy inputs in chunks (the last padded), each
    finished before the next starts; its tuple of outputs concatenated as numpy arrays."""
    fn = _contact_model()[which]
    n, size = obs.shape[0], 64 if jax.default_backend() == "cpu" else 1024
    pad = -n % size
    obs, act = (np.concatenate([x, np.broadcast_to(x[:1], (pad,) + x.shape[1:])]) for x in (obs, act))
    parts = [jax.device_get(fn(obs[i:i + size], act[i:i + size])) for i in range(0, n + pad, size)]
    return jax.tree.map(lambda *xs: np.concatenate(xs)[:n], *parts)


def _solve(which: str, obs: np.ndarray, act: np.ndarray):
    """_solve_here, on the CPU backend in a child process held to one core.

    On the 2-core CPU machines XLA's CPU runtime (jax 0.10.2) stalled for good (0% CPU, every
    worker thread waiting) within a few calls of this vmapped simulation, at random, also with
    the threads pinned after start-up; under `taskset -c 0` from the start the same calls ran
    through. So the CPU solves run in a child Python that pins itself to one core before it
    imports jax, then runs this module's `__main__` (the arrays go through npz files).
    """
    if jax.default_backend() != "cpu" or not hasattr(os, "sched_setaffinity"):
        return _solve_here(which, obs, act)
    core = min(os.sched_getaffinity(0))
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]))
    with tempfile.TemporaryDirectory() as tmp:
        np.savez(os.path.join(tmp, "in.npz"), obs=obs, act=act)
        # The child pins itself before importing jax (a preexec_fn would fork this threaded process).
        start = (f"import os, runpy; os.sched_setaffinity(0, {{{core}}}); "
                 "runpy.run_module('envs.biped_constraints', run_name='__main__')")
        subprocess.run([sys.executable, "-c", start, which, tmp], check=True, cwd=root, env=env, stdout=subprocess.DEVNULL)
        with np.load(os.path.join(tmp, "out.npz")) as out:
            return tuple(out[f"out{i}"] for i in range(len(out.files)))


def contact_force(obs, act):
    """[n, 2, 3] floor force on each foot (heading frame, N) after one control step of act [n, 10] from obs [n, 40]."""
    return _solve("force", np.asarray(obs, np.float32), np.clip(np.asarray(act, np.float32), -1.0, 1.0))[0]


def contact_linearisation(obs, act, mask) -> dict:
    """The contact force and its Jacobian in the action at every valid step of demonstrations.

    obs [N, T, 40], act [N, T, 10], mask [N, T]. Returns {"force" [N, T, 2, 3] under the
    demonstrated action (clipped to [-1, 1] as the env does), "jacobian" [N, T, 2, 3, 10] its
    d/da there, "action" [N, T, 10] that action}; zero on padded steps, which are not simulated.
    """
    obs, act, mask = np.asarray(obs, np.float32), np.clip(np.asarray(act, np.float32), -1.0, 1.0), np.asarray(mask)
    lead, flat = mask.shape, mask.reshape(-1)
    valid = np.nonzero(flat)[0]
    f, jac = _solve("jacobian", obs.reshape(-1, obs.shape[-1])[valid], act.reshape(-1, act.shape[-1])[valid])
    force = np.zeros((flat.size, 2, 3), np.float32)
    jacobian = np.zeros((flat.size, 2, 3, act.shape[-1]), np.float32)
    force[valid], jacobian[valid] = f, jac
    return {"force": jnp.asarray(force.reshape(lead + (2, 3))),
            "jacobian": jnp.asarray(jacobian.reshape(lead + jacobian.shape[1:])),
            "action": jnp.asarray(np.where(mask[..., None], act, 0.0))}


def linearised_contact_force(inputs: ConstraintInputs):
    """[B, T, K, 2, 3] contact force under every option's predicted action, by the precomputed linear model."""
    lin = inputs.features["contact"]
    delta = jnp.clip(inputs.act_mean, -1.0, 1.0) - lin["action"][:, :, None, :]
    return lin["force"][:, :, None] + jnp.einsum("btfij,btkj->btkfi", lin["jacobian"], delta)


def contact_excess(inputs: ConstraintInputs):
    f = linearised_contact_force(inputs)
    normal = jax.nn.relu(f[..., 2] - NORMAL_FORCE_MAX) / NORMAL_FORCE_MAX
    tangential = jax.nn.relu(jnp.abs(f[..., :2]) - TANGENTIAL_FORCE_MAX) / TANGENTIAL_FORCE_MAX
    per_foot = jnp.concatenate([normal[..., None], tangential], axis=-1)  # [B, T, K, 2, 3]
    return _expect(inputs, per_foot.sum(-2)) - TOL


def table1_constraints(step_size: float = 1.0, contact: bool = True) -> tuple[Constraint, ...]:
    """Torque and foot box; with `contact`, the contact forces too (a linearisation before training)."""
    out = (
        Constraint("torque", torque_excess, step_size=step_size, init_multiplier=LAMBDA_PHYS),
        Constraint("foot_box", foot_box_excess, step_size=step_size, init_multiplier=LAMBDA_PHYS),
    )
    if contact:
        out += (Constraint("contact", contact_excess, step_size=step_size, init_multiplier=LAMBDA_PHYS,
                           precompute=contact_linearisation),)
    return out


if __name__ == "__main__":  # the CPU worker of _solve (args WHICH DIR); also runs as python -m envs.biped_constraints
    _which, _dir = sys.argv[-2], sys.argv[-1]
    with np.load(os.path.join(_dir, "in.npz")) as _inp:
        _out = _solve_here(_which, _inp["obs"], _inp["act"])
    np.savez(os.path.join(_dir, "out.npz"), **{f"out{i}": x for i, x in enumerate(_out)})
